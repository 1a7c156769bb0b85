"""Run the BC and GRPO steps on one device and sharded over a 4-device CPU mesh; print JSON
with both steps' losses, metrics and parameter updates side by side.

Executed by ``tests/test_sharding.py`` in a fresh process, because the host-platform
device count must be set before JAX starts.
"""

import json
import os
import sys

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
os.environ["JAX_PLATFORMS"] = "cpu"
if len(sys.argv) > 1:
    from s2d_jax.compile_options import use_compile_cache

    use_compile_cache(sys.argv[1])

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh  # noqa: E402

from s2d_jax.configs import apply_overrides, preset  # noqa: E402
from s2d_jax.rl.tracing import count_compiles  # noqa: E402
from s2d_jax.rl.train import make_train  # noqa: E402


def main():
    # Oracle perception: sharding is about the batch axis, and the trainer is the same.
    cfg = apply_overrides(preset("smoke"), {"bc.batch": 8, "perception": "oracle"})
    mesh = Mesh(np.array(jax.devices()), ("data",))
    single, sharded = make_train(cfg), make_train(cfg, mesh=mesh)
    params = single.init_params(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    s1, m1 = single.bc_step(single.bc_init(params, key), key)
    with count_compiles() as compiles:
        s4, m4 = sharded.bc_step(sharded.bc_init(params, key), key)
        # A second call on the step's own output must reuse the first compilation. It gets
        # a copy: the step donates its state, and s4 is compared with s1 below.
        jax.block_until_ready(sharded.bc_step(jax.tree.map(jax.numpy.copy, s4), key))
    # The rollout batch really is split over the mesh: 2 of the 8 episodes per device.
    episodes = jax.jit(lambda k: sharded_episodes(sharded, cfg, k))(key)
    shards = {tuple(s.data.shape) for s in episodes.addressable_shards}
    diffs = [float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
             for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s4.params))]
    scale = max(float(np.max(np.abs(np.asarray(a)))) for a in jax.tree.leaves(s1.params))
    out = {"devices": len(jax.devices()), "loss_single": float(m1["bc/loss"]),
           "loss_sharded": float(m4["bc/loss"]), "max_param_diff": max(diffs),
           "param_scale": scale, "shard_shapes": sorted(shards),
           "num_shards": len(episodes.addressable_shards),
           "bc_step_compiles": compiles["jit(bc_step)"],
           "bc_step_traces": sharded.traces["bc_step"]}
    out.update(grpo_comparison(cfg, single, sharded, s1.params))
    print(json.dumps(out))


def grpo_comparison(cfg, single, sharded, params):
    """One GRPO step (2 groups × 2 trajectories: one per device) from the same state and
    key on one device and over the mesh: its metrics, and the update Δθ it applies."""
    from s2d_jax.envs import language
    from s2d_jax.rl import clip

    cam = cfg.env.camera
    clip_params = clip.init_clip(jax.random.PRNGKey(9), cfg.clip,
                                 language.default_vocabulary().size, (cam.height, cam.width),
                                 cfg.env.task.max_tokens)
    key, key_init = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
    knobs = single.grpo_knobs
    g1, n1 = single.grpo_step(single.grpo_init(params, clip_params, key_init), key, knobs)
    with count_compiles() as compiles:
        g4, n4 = sharded.grpo_step(sharded.grpo_init(params, clip_params, key_init), key, knobs)
        # again on the step's own output: no second compilation
        jax.block_until_ready(sharded.grpo_step(jax.tree.map(jax.numpy.copy, g4), key, knobs))
    theta0 = [np.asarray(a, np.float64) for a in jax.tree.leaves(params)]
    d1 = [np.asarray(a, np.float64) - b for a, b in zip(jax.tree.leaves(g1.params), theta0)]
    d4 = [np.asarray(a, np.float64) - b for a, b in zip(jax.tree.leaves(g4.params), theta0)]
    norm = lambda xs: float(np.sqrt(sum(np.sum(x * x) for x in xs)))
    names = ("train/return", "train/loss", "train/grad_norm", "grpo/objective", "grpo/kl",
             "grpo/entropy", "reward/progress", "reward/path", "reward/semantic")
    return {"grpo_metrics_single": {k: float(n1[k]) for k in names},
            "grpo_metrics_sharded": {k: float(n4[k]) for k in names},
            "grpo_update_norm": norm(d1),
            "grpo_update_diff_norm": norm([a - b for a, b in zip(d1, d4)]),
            "grpo_skipped": [int(g1.skipped), int(g4.skipped)],
            "grpo_step_compiles": compiles["jit(grpo_step)"],
            "grpo_step_traces": sharded.traces["grpo_step"]}


def sharded_episodes(trainer, cfg, key):
    """Start positions of a reset batch as the sharded trainer lays it out."""
    from s2d_jax.envs import splits

    eps = splits.sample_split_episodes(key, "train", cfg.bc.batch, cfg.env)[0]
    return trainer.reset_batch(key, eps).info.pose


if __name__ == "__main__":
    main()
