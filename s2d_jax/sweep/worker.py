"""One job of a training sweep in its own process (``run_sweep(..., workers=N)``).

    python -m s2d_jax.sweep.worker RUN_DIR KIND ROWS SEEDS [--chunk K] [--compile-cache DIR]
    python -m s2d_jax.sweep.worker RUN_DIR KIND "" SEEDS --encoder clip|detect

The parent (:func:`s2d_jax.sweep.runner.run_sweep`) has written the sweep's configuration
to ``RUN_DIR/config.json`` and had the frozen encoders trained into ``clip/`` and
``detect/`` (by this module with ``--encoder``, one child each). A job restores them, trains
and evaluates the variants ``ROWS`` (comma-separated: one job of :meth:`Sweep.jobs`, a BC
variant and the GRPO variants that start from it) for the seeds ``SEEDS``
(comma-separated) and writes their records as the sequential runner does. It writes no
report: the parent does, once every job has finished.

Why processes: the rows of the ladder and the leave-one-out sweep are different programs
(their switches are static) and cannot share one ``vmap``, but separate processes can share
a card where one row leaves it idle. That holds for small rows; at the `full` preset with
three seeds one BC row alone kept an H100 97 % busy and held 20-33 GB, so rows side by
side gain little there and eight at once ran out of memory (docs/PERFORMANCE.md, "Sweep
rows side by side"). The parent queues a job that ran out of memory beside others again.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m s2d_jax.sweep.worker")
    p.add_argument("run_dir")
    p.add_argument("kind")
    p.add_argument("rows")
    p.add_argument("seeds")
    p.add_argument("--chunk", type=int, default=0)
    p.add_argument("--compile-cache", default=None)
    p.add_argument("--encoder", choices=("clip", "detect"), default=None,
                   help="train this frozen encoder into RUN_DIR (ROWS is empty) and exit")
    args = p.parse_args(argv)

    from s2d_jax.compile_options import use_compile_cache
    from s2d_jax.configs import from_dict
    from s2d_jax.sweep.runner import Runner
    from s2d_jax.sweep.variants import SWEEPS

    if args.compile_cache:
        use_compile_cache(args.compile_cache)
    with open(os.path.join(args.run_dir, "config.json")) as f:
        base = from_dict(json.load(f))
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.encoder:
        runner = Runner(SWEEPS[args.kind], base, args.run_dir, seeds, resume=True,
                        progress=True)
        runner.clip_params() if args.encoder == "clip" else runner.detector()
        return 0
    sweep = SWEEPS[args.kind].select(tuple(args.rows.split(",")))
    Runner(sweep, base, args.run_dir, seeds, resume=True, progress=False,
           chunk=args.chunk).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
