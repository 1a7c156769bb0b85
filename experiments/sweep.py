"""The paper's experiments as one-command sweeps, seeds vmapped inside one program a variant.

    python -m experiments.sweep ladder|loo|ablation|reward --preset P [--seeds 3] [--run-dir DIR]
        [--resume] [--reuse DIR ...] [--rows a,b] [--chunk K] [--workers N]
        [--stop-after SECONDS] [--set key=value ...]
    python -m experiments.sweep robust --source RUN_DIR [--variant full] [--run-dir DIR]
        [--resume]   (the source's own configuration and seeds: no --preset, --seeds, --set)

ladder: Baseline -> + semantic enhancement -> + DTA -> + sparse grounding -> + LOC (BC)
-> + GRPO (Table 4). loo: full, full - DTA, full - LOC, DTA -> mean of history (BC, then
GRPO from it, each reported). ablation: the ladder and the loo rows in one run, the loo rows
that are ladder rows trained once (7 BC and 4 GRPO rows). reward: one BC policy, then
basic GRPO (goal/stop only), + semantic, + progress, + path compliance and the full
composite, all in one compiled GRPO program.
robust: a trained run (a sweep run directory, or a main-job run directory) under image
noise, pose drift and detector miss / label noise, every level in one compiled evaluation.

The benchmark is the preset's env (openfly-synth, or aerialvln-synth for its presets).
Perception is the preset's (learned by default: one detector trained per sweep, from the
first seed's detect key, shared by every row and kept in detect/; --set perception=oracle
for the simulator's exact labels); robust evaluates with the source's own detector.
Outputs in --run-dir (default runs/sweep-<kind>-<preset>, for robust
runs/sweep-robust-<source directory's name>[-<variant>]): sweep.json, sweep.md,
plots/sr_bars.png or plots/noise.png, variants/<name>.json (one a finished variant: --resume
skips it) with its parameters beside it. --reuse DIR copies finished variants of another
sweep's run directory that are the same computation (the ladder's "+ LOC" and "full" rows
are the reward sweep's "bc" and the leave-one-out sweep's "full_bc" and "full").
"""

from __future__ import annotations

import argparse
import os
import sys
import time

KINDS = ("ladder", "loo", "ablation", "reward", "robust")


def parse_seeds(text: str) -> list[int]:
    """"3" -> [0, 1, 2]; "0,4,7" -> [0, 4, 7]."""
    try:
        if "," in text:
            seeds = [int(s) for s in text.split(",") if s]
        else:
            seeds = list(range(int(text)))
    except ValueError:
        raise ValueError(f"--seeds {text!r}: expected a count (3) or a list (0,4,7)") from None
    if not seeds and "," not in text:
        raise ValueError(f"--seeds {text!r}: a count of zero seeds; for seed 0 alone give "
                         "--seeds 1 (a count) or --seeds 0, (a list)")
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"--seeds {text!r}: need distinct non-negative seeds, at least one")
    return seeds


def default_run_dir(kind: str, preset: str | None, source: str | None = None,
                    variant: str = "full") -> str:
    """runs/sweep-<kind>-<preset>; robust: runs/sweep-robust-<source's name>[-<variant>]
    (the source's configuration, not a preset, is what it evaluates)."""
    if kind == "robust":
        name = os.path.basename(os.path.normpath(source))
        return os.path.join("runs", f"sweep-robust-{name}"
                            + ("" if variant == "full" else f"-{variant}"))
    return os.path.join("runs", f"sweep-{kind}-{preset}")


def parse_args(argv=None):
    from s2d_jax.configs import PRESET_NAMES

    p = argparse.ArgumentParser(prog="python -m experiments.sweep",
                                description=__doc__.splitlines()[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=KINDS)
    p.add_argument("--preset", default=None, choices=PRESET_NAMES,
                   help="ladder, loo, reward: the base configuration (default quick)")
    p.add_argument("--seeds", default=None,
                   help="a count (seeds 0..N-1) or a list (default 3)")
    p.add_argument("--run-dir", default=None)
    p.add_argument("--resume", action="store_true", help="skip the finished variants")
    p.add_argument("--reuse", action="append", default=[], metavar="DIR",
                   help="copy identical finished variants from another sweep's run directory")
    p.add_argument("--rows", default=None, help="comma-separated subset of the sweep's rows "
                   "(plus the rows they start from)")
    p.add_argument("--chunk", type=int, default=0, help="members (variants x seeds) per "
                   "compiled call, to bound device memory (0: all at once)")
    p.add_argument("--workers", type=int, default=1, help="ladder, loo, reward: run the "
                   "sweep's independent jobs (a BC row with the GRPO rows that start from "
                   "it) in this many processes at once, sharing the device (default 1)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--source", default=None, help="robust: the trained run directory")
    p.add_argument("--variant", default="full", help="robust: the variant of a sweep source")
    p.add_argument("--stop-after", type=float, default=None, metavar="SECONDS",
                   help="ladder, loo, reward: start no row (or job) after this much wall "
                   "time; the report covers the finished rows, the exit status is 3, and "
                   "--resume continues (for wall-time limits)")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent XLA compilation cache (a resumed sweep then skips compiles)")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        from s2d_jax.configs import apply_overrides, preset
        from s2d_jax.sweep.variants import SWEEPS

        overrides = {}
        for item in args.overrides:
            key, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"--set {item!r}: expected KEY=VALUE")
            overrides[key.strip()] = value.strip()
        if args.workers < 1:
            raise ValueError(f"--workers {args.workers}: expected at least 1")
        if args.stop_after is not None and not args.stop_after > 0:
            raise ValueError(f"--stop-after {args.stop_after}: expected seconds > 0")
        if args.kind == "robust":
            # The grid evaluates the source run as it was trained: its configuration and
            # seeds come from its directory, so these options would be silently ignored.
            given = [f for f, v in (("--preset", args.preset), ("--seeds", args.seeds),
                                    ("--set", args.overrides),
                                    ("--workers", args.workers > 1),
                                    ("--stop-after", args.stop_after is not None)) if v]
            if given:
                raise ValueError(f"robust evaluates the source run's own configuration and "
                                 f"seeds; {', '.join(given)} does not apply")
            if not args.source:
                raise ValueError("robust needs --source RUN_DIR (a trained run directory)")
            sweep = None
        else:
            args.preset = args.preset or "quick"
            base = apply_overrides(preset(args.preset), overrides)
            seeds = parse_seeds(args.seeds or "3")
            sweep = SWEEPS[args.kind]
            if args.rows:
                sweep = sweep.select(tuple(r for r in args.rows.split(",") if r))
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.compile_cache:
        from s2d_jax.compile_options import use_compile_cache

        use_compile_cache(args.compile_cache)
    run_dir = args.run_dir or default_run_dir(args.kind, args.preset, args.source, args.variant)
    meta = {"command": " ".join(["python -m experiments.sweep"] + list(argv or sys.argv[1:]))}
    if sweep is not None:
        # robust evaluates the source run's own configuration: --preset does not apply there,
        # and naming the default would mislabel a `full` run as `quick`.
        meta["preset"] = args.preset
    t0 = time.time()
    try:
        if sweep is None:
            from s2d_jax.sweep.robust import run_robust

            result = run_robust(args.source, run_dir, args.variant,
                                progress=not args.no_progress, resume=args.resume, meta=meta)
        else:
            from s2d_jax.sweep.runner import run_sweep

            result = run_sweep(sweep, base, run_dir, seeds, args.resume, args.reuse,
                               not args.no_progress, args.chunk, meta,
                               workers=args.workers, compile_cache=args.compile_cache,
                               stop_after=args.stop_after)
    except (ValueError, RuntimeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{args.kind}: {len(result['rows'])} rows x {len(result['seeds'])} seeds in "
          f"{time.time() - t0:.0f} s -> {os.path.join(run_dir, 'sweep.md')}")
    if result.get("unfinished"):
        print(f"{args.kind}: stopped by --stop-after with {', '.join(result['unfinished'])} "
              "not run; --resume continues", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    from experiments.entry import prepare_process

    prepare_process()  # huge pages, XLA:CPU's LLVM level (experiments/entry.py)
    sys.exit(main())
