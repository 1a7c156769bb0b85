"""The tiny sweeps of tests/test_sweep.py, run in one fresh process.

    python tests/scripts/sweep_runs.py OUT_DIR CACHE_DIR

``tests/conftest.py`` starts it when the session starts, so that it compiles on the second
core while the rest of the suite runs; ``tests/test_sweep.py`` waits for it and reads
``OUT_DIR``. In order, with XLA's CPU backend at optimisation level 1 and the session's
persistent compilation cache:

1. ``reward/``: the reward sweep's rows "basic" and "composite" through the CLI — the BC
   policy "bc" (2 seeds in one vmapped BC program), then both GRPO variants side by side
   (2 variants × 2 seeds in one vmapped GRPO program), learned perception through the
   sweep's own detector; with ``--workers 2``, so that the job runs in a child process;
2. ``robust/``: the robustness grid on its "composite" variant (one vmapped evaluation);
3. ``reference.npz``: tests/scripts/sweep_reference.py, the seeds one by one;
4. ``diff.json`` / ``diff.md``: ``experiments.sweep_diff`` of "composite" against "bc"
   (here, so that its compilation overlaps the rest of the suite).

The smoke preset, cut to what the tests read: 2 BC steps and 2 GRPO iterations (a step's
second call reuses the first's program), 4 evaluation episodes of one split, and 2-step
CLIP and detector training on 4-view batches (their quality is not under test, their
plumbing is). ``args.json`` holds the sweep's command line, ``timings.json`` the wall
seconds of each part.
"""

import json
import os
import sys
import time

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + " --xla_backend_optimization_level=1").strip()

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.dirname(os.path.abspath(__file__))]

SEEDS = 2
ARGS = ["--preset", "smoke", "--seeds", str(SEEDS), "--no-progress"] + [
    a for kv in ("eval.splits=val_unseen", "eval.episodes=4", "bc.steps=2",
                 "grpo.iterations=2", "clip.steps=2", "detect.steps=2", "detect.batch=4",
                 "detect.episodes=4") for a in ("--set", kv)]
# --workers 2: the sweep's one job (BC "bc", then the GRPO rows that start from it) runs in
# a child process (s2d_jax.sweep.worker) after two others train the frozen encoders, so the
# tests that compare its records with the seeds run one by one check that path too.
REWARD = ["reward", "--rows", "basic,composite", "--workers", "2"]


def main(out: str, cache: str) -> None:
    import sweep_reference

    from experiments import sweep as cli

    reward, robust = os.path.join(out, "reward"), os.path.join(out, "robust")
    argv = REWARD + ["--run-dir", reward] + ARGS
    with open(os.path.join(out, "args.json"), "w") as f:
        json.dump({"reward": argv}, f)
    cc = ["--compile-cache", cache]
    wall = {}
    t0 = time.perf_counter()
    assert cli.main(argv + cc) == 0, "reward sweep failed"
    wall["reward"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    assert cli.main(["robust", "--source", reward, "--variant", "composite", "--run-dir",
                     robust, "--no-progress"] + cc) == 0, "robust sweep failed"
    wall["robust"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sweep_reference.main(reward, os.path.join(out, "reference.npz"), cache)
    wall["reference"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    from experiments import sweep_diff

    assert sweep_diff.main([reward, "bc", "composite", "--out",
                            os.path.join(out, "diff")]) == 0, "sweep_diff failed"
    wall["diff"] = time.perf_counter() - t0
    with open(os.path.join(out, "timings.json"), "w") as f:
        json.dump({k: round(v, 1) for k, v in wall.items()}, f)


if __name__ == "__main__":
    main(*sys.argv[1:3])
