"""XLA's memory analysis of the compiled BC and GRPO steps of a preset, on any backend.

    python -m experiments.memory_plan [--preset aerialvln] [--set key=value ...] [--json OUT]

Lowers and compiles ``trainer.bc_step`` and ``trainer.grpo_step`` for the preset's shapes
(abstract arguments: nothing is sampled or run) and prints, per step, XLA's
``memory_analysis()``: argument, output, temporary and generated-code bytes, and their
peak estimate (arguments + outputs + temporaries − aliased). Beside it, the recorded
rollout the plan accounts for: T × B × (policy carry + observation) bytes, the carry
being what the stored replay re-reads (docs/PERFORMANCE.md, "AerialVLN memory"). On a CPU
backend the figures are the CPU compiler's buffer assignment, not a GPU's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np


def _nbytes(tree) -> int:
    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))


def recorded_bytes(trainer) -> dict:
    """Bytes of one env step's recorded policy carry and observation (abstract shapes)."""
    from s2d_jax.rl import batch_env

    cfg, key = trainer.config, jax.random.PRNGKey(0)
    params = jax.eval_shape(trainer.init_params, key)
    state = jax.eval_shape(
        lambda k: trainer.reset_batch(k, batch_env.sample_train(k, 1, cfg.env)[0]), key)
    obs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), state.obs)
    carry = jax.eval_shape(trainer.policy.initial_carry, params, obs)
    return {"carry": _nbytes(carry), "obs": _nbytes(obs)}


def analyse(trainer, which: str) -> dict:
    """Compile one step from abstract arguments; its memory analysis in bytes."""
    from s2d_jax.rl import clip, detect

    cfg, key = trainer.config, jax.random.PRNGKey(0)
    params = jax.eval_shape(trainer.init_params, key)
    # The frozen detector the steps carry with learned perception (its shapes are what count).
    det = (detect.init_params(key, cfg.env, cfg.detect) if cfg.perception == "learned"
           else None)
    if which == "bc":
        state = jax.eval_shape(trainer.bc_init, params, key, det)
        fn, args = trainer.bc_step, (state, key)
    else:
        clip_params = jax.eval_shape(lambda k: clip.init_for(k, cfg.env, cfg.clip), key)
        state = jax.eval_shape(trainer.grpo_init, params, clip_params, key, det)
        fn, args = trainer.grpo_step, (state, key, trainer.grpo_knobs)
    t0 = time.time()
    ma = fn.lower(*args).compile().memory_analysis()
    out = {k: int(getattr(ma, f"{k}_size_in_bytes")) for k in
           ("argument", "output", "temp", "alias", "generated_code")}
    out["peak"] = out["argument"] + out["output"] + out["temp"] - out["alias"]
    out["compile_s"] = round(time.time() - t0, 1)
    return out


def main(argv=None) -> int:
    from s2d_jax.configs import apply_overrides, preset
    from s2d_jax.rl.train import make_train

    p = argparse.ArgumentParser(prog="python -m experiments.memory_plan")
    p.add_argument("--preset", default="aerialvln")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--only", default="bc,grpo")
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    cfg = apply_overrides(preset(a.preset), dict(s.split("=", 1) for s in a.overrides))
    trainer = make_train(cfg)
    rec = recorded_bytes(trainer)
    res = {"preset": a.preset, "overrides": a.overrides, "backend": jax.default_backend(),
           "per_env_step": rec}
    for which in a.only.split(","):
        sec = cfg.bc if which == "bc" else cfg.grpo
        # a BC step rolls out its horizon, or one chunk of the streamed episodes
        t = (cfg.bc.chunk if which == "bc" else 0) or sec.horizon or cfg.env.max_steps
        b = cfg.bc.batch if which == "bc" else cfg.grpo.episodes_per_iter * cfg.grpo.group_size
        res[which] = dict(analyse(trainer, which), horizon=t, batch=b,
                          recorded=t * b * (rec["carry"] + rec["obs"]))
        gib = {k: round(v / 2**30, 2) for k, v in res[which].items()
               if k in ("argument", "temp", "peak", "recorded")}
        print(which, f"T={t} B={b}", gib, f"compile {res[which]['compile_s']} s", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
