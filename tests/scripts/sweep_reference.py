"""Seeds one by one, for tests/test_sweep.py: the trainer's own (unvmapped) BC step and
evaluation for each seed of a finished smoke sweep, with the main job's keys and the
sweep's frozen detector (learned perception).

    python tests/scripts/sweep_reference.py SWEEP_RUN_DIR OUT.npz CACHE_DIR

Writes, per seed n: ``bc_loss_<n>`` [steps]; the leaves of that seed's BC parameters as
trained alone (``one_<n>_<i>``) and as the sweep stored them (``swept_<n>_<i>``); the
val_unseen summaries of the sweep's ``bc`` and ``composite`` policies of that seed
(``eval_bc_<n>``, ``eval_composite_<n>``) by the plain, unvmapped evaluation, as JSON. The
evaluation takes the sweep's parameters, not the alone-trained ones: those agree only to
the update scale (~2e-4), and a policy after 2 BC steps has greedy margins as small as 3e-4,
so a rerun on another CPU could flip an action for a reason that is not the vmap's.
And ``detector_max_diff``: the largest difference between the sweep's ``detect/`` and a
detector trained again here from the first seed's detect key (the main job's key).
tests/scripts/sweep_runs.py calls :func:`main` in the process that ran the sweep, so both
see the same compiler flags.
"""

import json
import os
import sys

import jax
import numpy as np


def main(run_dir: str, out: str, cache: str) -> None:
    from s2d_jax.compile_options import use_compile_cache

    use_compile_cache(cache)
    from s2d_jax.configs import from_dict
    from s2d_jax.envs import splits
    from s2d_jax.envs.metrics import summarize
    from s2d_jax.experiment import stage_keys
    from s2d_jax.rl import checkpoint, detect
    from s2d_jax.rl.train import make_train
    from s2d_jax.sweep import programs as P

    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = from_dict(json.load(f))
    with open(os.path.join(run_dir, "variants", "bc.json")) as f:
        seeds = json.load(f)["seeds"]
    assert cfg.perception == "learned", cfg.perception
    det_like = detect.init_params(jax.random.PRNGKey(0), cfg.env, cfg.detect)
    det = P.uncommitted(detect.load_detector(os.path.join(run_dir, "detect"), det_like))
    again, _ = detect.train_detector(stage_keys(seeds[0])[5], cfg.env, cfg.detect)
    res = {"detector_max_diff": np.asarray(max(
        float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
        for a, b in zip(jax.tree.leaves(det), jax.tree.leaves(again))))}
    trainer = make_train(cfg)
    like = trainer.init_params(stage_keys(seeds[0])[1])
    want = {"params": P.stack([like] * len(seeds)), "meta": {"members": np.int32(len(seeds))}}
    load = lambda name: P.uncommitted(checkpoint.load_params(
        os.path.join(run_dir, "variants", name, "params"), want, name)["params"])
    swept_bc, swept_comp = load("bc"), load("composite")
    episodes = splits.make_split("val_unseen", cfg.eval.episodes, cfg.env)
    for n, seed in enumerate(seeds):
        _, k_init, k_bc, _, k_eval, _ = stage_keys(seed)
        state = trainer.bc_init(trainer.init_params(k_init), k_bc, det)
        losses = []
        for i in range(cfg.bc.steps):
            state, m = trainer.bc_step(state, jax.random.fold_in(k_bc, i))
            losses.append(float(m["bc/loss"]))
        res[f"bc_loss_{n}"] = np.asarray(losses)
        for i, (a, b) in enumerate(zip(jax.tree.leaves(state.params),
                                       jax.tree.leaves(P.take(swept_bc, n)))):
            res[f"one_{n}_{i}"], res[f"swept_{n}_{i}"] = np.asarray(a), np.asarray(b)
        key = jax.random.fold_in(k_eval, splits.SPLITS.index("val_unseen"))
        for name, params in (("bc", P.take(swept_bc, n)), ("composite", P.take(swept_comp, n))):
            per = jax.device_get(trainer.evaluate(params, episodes, key, None, det))
            res[f"eval_{name}_{n}"] = np.asarray(json.dumps(summarize(per)))
    np.savez(out, **res)


if __name__ == "__main__":
    main(*sys.argv[1:4])
