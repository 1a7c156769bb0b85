"""Throughput benchmark (DESIGN.md §8).

    python -m experiments.bench --json FILE [--batch B] [--image 64] [--objects 64]
        [--only render,env,mjx,policy,rollout,grpo,unfused] [--devices N]

Measures on whatever backend JAX runs (compilation excluded, each figure the
best of ``--repeats`` timed runs after a warm-up):

* ``render_frames_per_s``       ray-cast RGB-D + instance frames
* ``env_steps_per_s``           kinematic env steps (rendering, detector, grounding included;
  with ``--perception learned``, every preset's default, the learned detector and
  grounding head on each view, as the policy sees it; ``oracle``: the simulator's labels)
* ``env_steps_per_s_mjx``       MJX quadrotor env steps
* ``policy_steps_per_s``        S2D policy steps (vmapped ``step``)
* ``rollout_agent_steps_per_s`` policy + env steps inside one ``lax.scan`` rollout
* ``grpo_agent_steps_per_s``    the fused GRPO iteration (rollout and update), agent steps/s
* ``unfused_agent_steps_per_s`` the same work as a Python loop of per-step jitted calls
  (a diagnostic: at card-filling batches per-step dispatch is a small share)
* ``grpo_collect_s`` / ``grpo_update_s`` the GRPO iteration's two phases timed apart
  (the rollout with π_old, π_ref and the reward; the E × minibatch update)

``--roofline`` adds, per phase (env step, policy step, reward, rollout step, update, and
with learned perception the detector and grounding head alone), the
FLOPs and bytes that XLA's cost analysis of the compiled program reports, per agent step,
and the fraction of the card's memory bandwidth and bf16 rate the measured time reaches
(``roofline`` in the JSON; ``roofline_peaks`` names the peaks used: the H100's or the
H200's by the device kind, the H100's on any other device). XLA's cost analysis counts a
loop body once, so each phase is analysed as one un-looped step: the env, policy and
reward phases as one vmapped call; the update as its minibatch body (counted once by XLA)
times epochs × minibatches.

Absolute numbers mean something only on a GPU; on CPU quote ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax.configs import GRPO_REPLAYS, PERCEPTION_MODES, CameraConfig, SceneConfig, preset
from s2d_jax.envs import actions, camera, scene, splits
from s2d_jax.envs.nav_env import NavEnv
from s2d_jax.models.encoders import DTYPES

ALL = ("render", "env", "mjx", "policy", "rollout", "grpo", "unfused")

# Card peaks (NVIDIA datasheets, SXM): HBM bandwidth and dense bf16 tensor-core rate. The
# roofline fractions are of the card the bench runs on; any other device (a CPU, another
# card) is measured against the H100's, the issue targets' card, and says so.
CARD_PEAKS = {"H100": (3.35e12, 989e12), "H200": (4.8e12, 989e12)}


def card_peaks(device_kind: str) -> dict:
    """``{"card", "bytes_per_s", "bf16_flops", "assumed"}`` for a ``device_kind`` such as
    "NVIDIA H200"; ``assumed`` True where the kind is none of CARD_PEAKS (H100 figures)."""
    card = next((c for c in CARD_PEAKS if c in device_kind), None)
    bw, fl = CARD_PEAKS[card or "H100"]
    return {"card": card or "H100", "bytes_per_s": bw, "bf16_flops": fl,
            "assumed": card is None}


def cost(fn, *args) -> dict:
    """FLOPs and bytes accessed of ``jit(fn)(*args)`` as XLA's cost analysis counts them
    (loop bodies once)."""
    c = jax.jit(fn).lower(*args).compile().cost_analysis()
    c = c[0] if isinstance(c, (list, tuple)) else c
    return {"flops": float(c.get("flops", 0.0)), "bytes": float(c.get("bytes accessed", 0.0))}


def roofline_row(c: dict, per: int, steps_per_s: float | None, peak: dict | None = None
                 ) -> dict:
    """Per-agent-step FLOPs/bytes of a program over ``per`` agent steps, and, given the
    measured rate, the fraction of the peak bandwidth and bf16 rate it reaches (``peak``:
    :func:`card_peaks`; default: of the device the bench runs on)."""
    peak = peak or card_peaks(jax.devices()[0].device_kind)
    row = {"flops_per_step": c["flops"] / per, "bytes_per_step": c["bytes"] / per}
    if steps_per_s:
        row["steps_per_s"] = steps_per_s
        row["frac_bandwidth"] = row["bytes_per_step"] * steps_per_s / peak["bytes_per_s"]
        row["frac_bf16"] = row["flops_per_step"] * steps_per_s / peak["bf16_flops"]
    return row


def _time(fn, *args, repeats: int = 3) -> float:
    """Best wall time of ``fn(*args)`` (after one warm-up call), seconds."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _config(args):
    cfg = preset(args.preset)
    env = dataclasses.replace(
        cfg.env, camera=CameraConfig(width=args.image, height=args.image),
        scene=dataclasses.replace(cfg.env.scene, num_objects=args.objects))
    model = dataclasses.replace(cfg.model, history=args.history, d_h=args.d_h,
                                compute_dtype=args.dtype)
    clip_cfg = dataclasses.replace(cfg.clip, compute_dtype=args.clip_dtype or args.dtype)
    return dataclasses.replace(cfg, env=env, model=model, clip=clip_cfg,
                               perception=args.perception or cfg.perception)


# Jitted: run eagerly, vmapped route sampling dispatches (and compiles) primitive by
# primitive, which costs tens of seconds before anything is timed.
_sample_episodes = jax.jit(splits.sample_split_episodes, static_argnums=(1, 2, 3))


def _batch_states(env: NavEnv, b: int, key):
    episodes = _sample_episodes(key, "train", b, env.config)[0]
    return jax.jit(jax.vmap(env.reset))(jax.random.split(key, b), episodes)


def bench_render(cfg, b, steps, repeats):
    sc_cfg: SceneConfig = cfg.env.scene
    cam = cfg.env.camera
    keys = jax.random.split(jax.random.PRNGKey(0), b)
    scenes = jax.jit(jax.vmap(lambda k: scene.generate_scene(k, sc_cfg)))(keys)
    poses = jax.vmap(lambda k: jnp.concatenate([
        jax.random.uniform(k, (2,), maxval=sc_cfg.grid * sc_cfg.pitch),
        jnp.array([15.0]), jax.random.uniform(k, (1,), maxval=6.28)]))(keys)

    @jax.jit
    def run(scenes, poses):
        def body(acc, i):
            rgb, depth, _ = jax.vmap(lambda s, p, k: camera.render(s, p, cam, k, 0.0))(
                scenes, poses + i * 0.1, keys)
            return acc + depth.mean() + rgb.mean(), None
        return jax.lax.scan(body, 0.0, jnp.arange(steps, dtype=jnp.float32))[0]

    return b * steps / _time(run, scenes, poses, repeats=repeats)


def bench_env(cfg, b, steps, repeats, dynamics="kinematic", roof: dict | None = None):
    from s2d_jax.rl import detect
    from s2d_jax.rl.perception import PerceptionEnv, learned_observation

    env = NavEnv(dataclasses.replace(cfg.env, dynamics=dynamics, max_steps=10**6))
    det = None
    if cfg.perception == "learned":  # the env step the policy sees: detector included
        det = detect.init_params(jax.random.PRNGKey(2), cfg.env, cfg.detect)
        env = PerceptionEnv(env, det, cfg.detect, cfg.env.perception)
    state = _batch_states(env, b, jax.random.PRNGKey(1))
    n = actions.num_actions(cfg.env.preset)

    @jax.jit
    def run(state, key):
        def body(s, k):
            a = jax.random.randint(k, (b,), 1, n)
            s = jax.vmap(env.step)(s, a)
            # Reduce every observation field: otherwise XLA drops the unused camera and
            # detector work and the figure times the pose update alone.
            used = sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(s.obs))
            return s, used
        s, used = jax.lax.scan(body, state, jax.random.split(key, steps))
        return s.info.pose, used

    per_s = b * steps / _time(run, state, jax.random.PRNGKey(2), repeats=repeats)
    if roof is not None:
        a = jnp.ones((b,), jnp.int32)
        roof[f"env_step_{dynamics}"] = roofline_row(cost(jax.vmap(env.step), state, a), b, per_s)
        if det is not None:  # the detector and grounding head alone, one view each
            see = jax.vmap(lambda o, k: learned_observation(det, o, k, 0.0, 0.0, cfg.detect,
                                                            cfg.env.perception))
            keys = jax.random.split(jax.random.PRNGKey(3), b)
            roof["perception"] = roofline_row(cost(see, state.obs, keys), b, None)
    return per_s


def bench_policy(cfg, b, steps, repeats, profile: str | None = None, roof: dict | None = None):
    from s2d_jax.envs import spec_from_config
    from s2d_jax.models.policy import make_policy

    env = NavEnv(cfg.env)
    state = _batch_states(env, b, jax.random.PRNGKey(3))
    policy = make_policy(cfg.model, spec_from_config(cfg.env))
    params = policy.init(jax.random.PRNGKey(4), jax.tree.map(lambda x: x[0], state.obs))
    carry = jax.jit(jax.vmap(policy.initial_carry, in_axes=(None, 0)))(params, state.obs)
    step = jax.vmap(policy.step, in_axes=(None, 0, 0))

    def vary(x, i):  # scale every float field a little: each step sees a new view
        return x * (1.0 + 1e-3 * i).astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    @jax.jit
    def run(params, carry, obs):
        def body(c, i):
            # Without a per-step change XLA hoists the view's work (the CNN, the depth sort
            # of the spatial encoding) out of the loop and the figure would not pay for it.
            o = jax.tree.map(lambda x: vary(x, i), obs)
            o = o.replace(pose_est=o.pose_est + i, step=obs.step + i.astype(jnp.int32))
            c, logits, _ = step(params, c, o)
            return c, logits.sum()
        return jax.lax.scan(body, carry, jnp.arange(steps, dtype=jnp.float32))[1]

    per_s = b * steps / _time(run, params, carry, state.obs, repeats=repeats)
    if roof is not None:
        roof["policy_step"] = roofline_row(cost(step, params, carry, state.obs), b, per_s)
    if profile:
        from experiments.profile import profile_breakdown
        profile_breakdown("policy", run, lambda: (params, carry, state.obs), profile)
    return per_s


def _reward_cost(cfg, clip_params, b: int) -> dict:
    """Cost of one step of the composite reward for ``b`` trajectories: ψ_I of the new
    view and ``rewards.composite_reward`` (the GRPO rollout's step hook)."""
    import functools

    from s2d_jax.rl import clip, rewards
    from s2d_jax.rl.grpo_step import step_reward

    cam = cfg.env.camera
    rgb = jnp.full((b, cam.height, cam.width, 3), 0.5, jnp.float32)
    enc = jax.vmap(functools.partial(clip.encode_image, compute_dtype=cfg.clip.compute_dtype),
                   in_axes=(None, 0))
    emb0 = enc(clip_params, rgb)
    pos = jnp.zeros((b, 3))
    rstate = jax.vmap(rewards.init_reward_state, in_axes=(None, None, 0, 0, 0))(
        cfg.reward_window, emb0.shape[-1], pos, emb0, emb0)
    step = jax.vmap(step_reward(cfg), in_axes=(0,) * 9 + (None,))
    t = jnp.full((b,), 2, jnp.int32)
    d = jnp.full((b,), 50.0)

    def fn(clip_params, rgb, rstate, d, pos, txt):
        emb = enc(clip_params, rgb)
        return step(rstate, t, t < 0, d, d - 1.0, d, pos, emb, txt, cfg.reward)

    return cost(fn, clip_params, rgb, rstate, d, pos, emb0)


def bench_training(cfg, which, repeats, devices: int | None = None, profile: str | None = None,
                   roof: dict | None = None):
    """Fused rollout, fused GRPO step and the unfused per-step loop, agent steps/s.

    With ``devices`` the GRPO step is sharded over a mesh of that many devices (batch
    axis split, parameters replicated)."""
    from jax.sharding import Mesh

    from s2d_jax.rl import clip, detect, rollout
    from s2d_jax.rl.train import make_train

    mesh = None
    if devices:
        if devices > len(jax.devices()):
            raise SystemExit(f"--devices {devices}: only {len(jax.devices())} device(s) present")
        mesh = Mesh(np.array(jax.devices()[:devices]), ("data",))
    trainer = make_train(cfg, mesh=mesh)
    g, m = cfg.grpo.episodes_per_iter, cfg.grpo.group_size
    t = cfg.grpo.horizon or cfg.env.max_steps
    key = jax.random.PRNGKey(5)
    params = trainer.init_params(key)
    clip_params = clip.init_for(key, cfg.env, cfg.clip)
    # Learned perception runs the detector inside the rollout; its weights do not change the
    # work (fixed K, fixed shapes), so a fresh initialisation times it.
    det = (detect.init_params(key, cfg.env, cfg.detect) if cfg.perception == "learned"
           else None)
    env = trainer.env_for(det)[0]
    out = {"perception": cfg.perception}
    agent_steps = g * m * t
    if "rollout" in which:
        episodes = rollout.repeat_episodes(
            _sample_episodes(key, "train", g, cfg.env)[0], m)

        @jax.jit
        def fused_rollout(params, key):
            state0 = jax.vmap(env.reset)(jax.random.split(key, g * m), episodes)
            agent = rollout.policy_agent(trainer.policy, params, "sample")
            return rollout.unroll(env, agent, state0, key, t).transitions.action
        out["rollout_agent_steps_per_s"] = agent_steps / _time(fused_rollout, params, key,
                                                               repeats=repeats)
    knobs = trainer.grpo_knobs  # traced arguments of the GRPO step: reward weights, ε_c, β
    if "grpo" in which:
        best = _chained(lambda st, k: trainer.grpo_step(st, k, knobs),
                        trainer.grpo_init(params, clip_params, key, det), key, repeats)
        out["grpo_agent_steps_per_s"] = agent_steps / best
        out["grpo_iteration_s"] = best
        # The two phases apart (same sizes): the update's cost as a multiple of the rollout's.
        st = trainer.grpo_init(params, clip_params, key, det)
        collect = jax.jit(trainer.grpo_collect)
        t_collect = _time(collect, st, key, knobs, repeats=repeats)
        roll = collect(st, key, knobs)
        t_update = _time(trainer.grpo_update, st, roll, key, knobs, repeats=repeats)
        out.update(grpo_collect_s=t_collect, grpo_update_s=t_update,
                   grpo_update_over_collect=t_update / t_collect)
        if roof is not None:
            n_updates = cfg.grpo.epochs * cfg.grpo.minibatches
            c = cost(trainer.grpo_update, st, roll, key, knobs)
            c = {k: v * n_updates for k, v in c.items()}
            roof["update"] = roofline_row(c, agent_steps, agent_steps / t_update)
            roof["reward"] = roofline_row(_reward_cost(cfg, clip_params, g * m), g * m, None)
            # One rollout step is π_θ and π_ref (two policy steps), the env step and the
            # reward. XLA's figure for the whole collect program counts the scanned step once
            # but adds the episode sampling and reset before the scan, so where the parts were
            # measured the row is their sum; else the collect program's figure over G·M.
            parts = ("policy_step", "env_step_kinematic", "reward")
            if all(k in roof for k in parts):
                w = {"policy_step": 2, "env_step_kinematic": 1, "reward": 1}
                c = {f: sum(w[k] * roof[k][f + "_per_step"] for k in parts)
                     for f in ("flops", "bytes")}
                roof["rollout_step"] = dict(roofline_row(c, 1, agent_steps / t_collect),
                                            source="sum of 2 policy steps, env step, reward")
            else:
                roof["rollout_step"] = dict(
                    roofline_row(cost(trainer.grpo_collect, st, key, knobs), g * m,
                                 agent_steps / t_collect),
                    source="collect program (one scanned step plus the reset before it)")
        if profile:  # grpo_step donates its state: a fresh copy for each traced call
            from experiments.profile import profile_breakdown
            profile_breakdown("grpo", trainer.grpo_step,
                              lambda: (trainer.grpo_init(params, clip_params, key, det), key,
                                       knobs), profile)
    if "unfused" in which:
        def unfused(st, k):  # PyTorch-style: one jitted call per time step, then the update
            return trainer.grpo_update(st, trainer.grpo_collect_loop(st, k, knobs), k, knobs)
        best = _chained(unfused, trainer.grpo_init(params, clip_params, key, det), key, repeats)
        out["unfused_agent_steps_per_s"] = agent_steps / best
        out["unfused_iteration_s"] = best
    return out


def _chained(step, state, key, repeats: int) -> float:
    """Seconds per training iteration, chaining state as a training loop does (best of
    ``repeats`` after a warm-up iteration that compiles)."""
    state, m = step(state, key)
    jax.block_until_ready(m)
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        state, m = step(state, jax.random.fold_in(key, i + 1))
        jax.block_until_ready((state, m))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--preset", default="quick")
    p.add_argument("--perception", default=None, choices=PERCEPTION_MODES,
                   help="learned (detector in the rollout) or oracle (default: the preset's)")
    p.add_argument("--batch", type=int, default=1024, help="envs for render/env/policy")
    p.add_argument("--mjx-batch", type=int, default=None)
    p.add_argument("--steps", type=int, default=10, help="scan length of the timed loops")
    p.add_argument("--image", type=int, default=32)
    p.add_argument("--objects", type=int, default=64)
    p.add_argument("--history", type=int, default=8)
    p.add_argument("--d-h", type=int, default=64)
    p.add_argument("--dtype", default="float32", choices=tuple(DTYPES),
                   help="policy compute dtype (parameters stay float32)")
    p.add_argument("--clip-dtype", default=None, choices=tuple(DTYPES),
                   help="compute dtype of the reward's frozen image encoder (default: --dtype)")
    p.add_argument("--groups", type=int, default=None, help="GRPO episodes per iteration G")
    p.add_argument("--group-size", type=int, default=None, help="GRPO trajectories per group M")
    p.add_argument("--horizon", type=int, default=None, help="env max_steps for training benches")
    p.add_argument("--epochs", type=int, default=None, help="GRPO epochs per iteration")
    p.add_argument("--minibatches", type=int, default=None, help="GRPO minibatches per epoch")
    p.add_argument("--replay", default=None, choices=GRPO_REPLAYS,
                   help="how the GRPO update re-evaluates the policy (GRPOConfig.replay)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", default=",".join(ALL))
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="after timing policy/grpo, trace one more call into DIR and write "
                        "the device time per named scope (experiments/profile.py)")
    p.add_argument("--roofline", action="store_true",
                   help="add XLA's FLOPs/bytes per agent step of each phase and the fraction "
                        "of the card's peak bandwidth and bf16 rate reached (H100 or H200 by "
                        "the device kind; H100 elsewhere)")
    p.add_argument("--devices", type=int, default=None,
                   help="shard the GRPO step over this many devices (data parallel)")
    args = p.parse_args(argv)
    if args.profile:  # before the backend starts: per-kernel events, see experiments/profile.py
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + " --xla_gpu_enable_command_buffer=")
    which = tuple(w for w in args.only.split(",") if w)
    bad = [w for w in which if w not in ALL]
    if bad:
        p.error(f"--only: unknown benchmark(s) {bad}; expected some of {ALL}")
    cfg = _config(args)
    grpo_over = {"episodes_per_iter": args.groups, "group_size": args.group_size,
                 "horizon": args.horizon, "epochs": args.epochs,
                 "minibatches": args.minibatches, "replay": args.replay}
    grpo_over = {k: v for k, v in grpo_over.items() if v}
    if grpo_over:
        env = dataclasses.replace(cfg.env, max_steps=args.horizon or cfg.env.max_steps)
        bc_cfg = dataclasses.replace(cfg.bc, horizon=min(cfg.bc.horizon, env.max_steps))
        cfg = dataclasses.replace(cfg, grpo=dataclasses.replace(cfg.grpo, **grpo_over), env=env,
                                  bc=bc_cfg)
    res = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
           "batch": args.batch, "image": args.image, "objects": args.objects,
           "history": args.history, "d_h": args.d_h, "dtype": args.dtype,
           "clip_dtype": cfg.clip.compute_dtype,
           "groups": cfg.grpo.episodes_per_iter, "group_size": cfg.grpo.group_size,
           "horizon": cfg.grpo.horizon or cfg.env.max_steps,
           "epochs": cfg.grpo.epochs, "minibatches": cfg.grpo.minibatches,
           "replay": cfg.grpo.replay,
           "devices": args.devices or 1}
    b, s, r = args.batch, args.steps, args.repeats
    roof = {} if args.roofline else None
    if roof is not None:
        res["roofline"] = roof
        res["roofline_peaks"] = card_peaks(res["device"])  # what the fractions divide by
    runners = {
        "render": lambda: {"render_frames_per_s": bench_render(cfg, b, s, r)},
        "env": lambda: {"env_steps_per_s": bench_env(cfg, b, s, r, roof=roof)},
        "mjx": lambda: {"env_steps_per_s_mjx": bench_env(cfg, args.mjx_batch or b, s, r,
                                                         "mjx", roof=roof)},
        "policy": lambda: {"policy_steps_per_s": bench_policy(cfg, b, s, r, args.profile,
                                                              roof=roof)},
    }
    for name in ("rollout", "grpo", "unfused"):
        runners[name] = lambda name=name: bench_training(cfg, [name], r, args.devices,
                                                         args.profile, roof=roof)
    def save():  # after every section, so a run stopped at its time limit keeps the rest
        if args.json:
            with open(args.json, "w") as f:
                json.dump(res, f, indent=2)

    for name in which:
        t0 = time.perf_counter()
        new = runners[name]()
        res.update(new)
        print(f"[{name}] done in {time.perf_counter() - t0:.1f} s: {new}", flush=True)
        save()
    if "grpo_agent_steps_per_s" in res and "unfused_agent_steps_per_s" in res:
        res["fused_over_unfused"] = res["grpo_agent_steps_per_s"] / res["unfused_agent_steps_per_s"]
    res.update({k: (float(np.round(v, 3)) if isinstance(v, float) else v)
                for k, v in res.items()})
    print(json.dumps(res, indent=2))
    save()
    return res


if __name__ == "__main__":
    main()
