"""Main job: image–text encoder → behaviour cloning → GRPO → evaluation (OpenFly protocol).

    python -m experiments.grpo_openfly [--preset quick|full] [--run-dir DIR] [--seed N]
        [--set key=value ...] [--resume] [--stages clip,detect,bc,grpo,eval]
        [--compile-cache DIR]

With no options it runs the ``quick`` preset (sized for 10 minutes on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
import time

# What each preset is sized for; the sizes themselves are read from the presets.
SIZED_FOR = {"quick": "a 2-core CPU (10 minutes planned; seeds 0-2 took 9 min 10 s to "
                       "9 min 46 s on a 2-core EPYC and gave val_unseen SR 18.8-26.6 %, "
                       "BC alone 21.9-28.1 %; docs/RESULTS.md)",
             "full": "one GPU (shipped perception: seed 0 alone took 4 min 34 s and 4 min "
                     "55 s on an H200, val_unseen SR 51.2 and 48.0 %; seeds 0-2 side by "
                     "side on an H100: 53.5-56.6 %; docs/RESULTS.md)",
             "smoke": "the tests",
             "aerialvln": "one GPU (aerialvln-synth, long horizons; experiments.grpo_aerialvln)",
             "aerialvln_smoke": "a 2-core CPU smoke of the aerialvln pipeline (under 3 "
                                "minutes; a test)"}


def preset_help(default: str = "quick") -> str:
    """The epilog's preset lines, generated from ``s2d_jax.configs`` so they cannot drift."""
    from s2d_jax.configs import PRESET_NAMES, preset

    lines = ["presets:"]
    for name in PRESET_NAMES:
        c = preset(name)
        cam, g = c.env.camera, c.grpo
        bc = (f"BC {c.bc.steps} x {c.bc.batch} expert episodes" if not c.bc.chunk else
              f"BC {c.bc.steps} steps of {c.bc.batch} streamed expert episodes "
              f"({c.bc.chunk} actions a step)")
        det = (f"detect {c.detect.steps} x {c.detect.batch} views, "
               if c.perception == "learned" else "")
        enc = f"CLIP {c.clip.steps} x {c.clip.batch} views, "
        if c.clip.pretrained:
            enc = f"CLIP pretrained ({c.clip.pretrained}), "
        if c.detect.pretrained and det:
            det = f"detector pretrained ({c.detect.pretrained}), "
        text = (f"{'(default) ' if name == default else ''}{cam.width}x{cam.height} RGB-D, "
                f"d_h={c.model.d_h}, H={c.model.history}; {enc}{det}{bc}, GRPO "
                f"{g.iterations} x ({g.episodes_per_iter} episodes x {g.group_size} "
                f"trajectories); {c.eval.episodes} eval episodes a split. Sized for "
                f"{SIZED_FOR.get(name, 'no stated machine')}.")
        lines += textwrap.wrap(text, 88, initial_indent=f"  {name:<6} ",
                               subsequent_indent=" " * 9)
    return "\n".join(lines) + "\n\n" + SET_HELP


SET_HELP = """--set takes dotted keys of the typed config, e.g.
  --set bc.steps=50 --set model.d_h=32 --set env.camera.width=64 --set grpo.beta=0.05
  --set reward.lam_s=0.1 --set env.dynamics=mjx --set eval.splits=val_unseen,test
"""


def parse_args(argv=None, default_preset: str = "quick",
               prog: str = "python -m experiments.grpo_openfly", description: str | None = None):
    """The main job's options; another entry point (experiments.grpo_aerialvln) passes its
    default preset, program name and description."""
    from s2d_jax.configs import PRESET_NAMES

    p = argparse.ArgumentParser(
        prog=prog, description=description or __doc__.splitlines()[0],
        epilog=preset_help(default_preset), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default=default_preset, choices=PRESET_NAMES,
                   help=f"named configuration (default: {default_preset})")
    p.add_argument("--run-dir", default=None,
                   help="output directory (default: runs/<preset>-seed<N>)")
    p.add_argument("--seed", type=int, default=None,
                   help="root PRNG seed, the same as --set seed=N (default: the preset's, 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config field (repeatable)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --run-dir from its last checkpoints")
    p.add_argument("--stages", default="clip,detect,bc,grpo,eval",
                   help="comma-separated subset of clip,detect,bc,grpo,eval (default: all)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.add_argument("--precompile", default="on", choices=("on", "off"),
                   help="compile the BC and GRPO steps and the evaluation rollouts in a "
                        "background thread while the earlier stages run (default: on, on a "
                        "CPU too, where XLA leaves part of the second core idle)")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent XLA compilation cache: a --resume, or another run of "
                        "the same configuration, loads what this run compiled (default: none)")
    p.add_argument("--overlap", default="auto", choices=("auto", "on", "off"),
                   help="train the image-text encoder beside the detector, and compile in "
                        "several background threads (default auto: on a host of 8 or more "
                        "cores, off below)")
    return p.parse_args(argv)


def build_config(args):
    from s2d_jax.configs import apply_overrides, preset

    overrides = {}
    for item in args.overrides:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        overrides[key.strip()] = value.strip()
    if args.seed is not None:
        if "seed" in overrides and str(args.seed) != overrides["seed"]:
            raise ValueError(f"--seed {args.seed} and --set seed={overrides['seed']} disagree; "
                             "give the seed once")
        overrides["seed"] = str(args.seed)
    return apply_overrides(preset(args.preset), overrides)


def main(argv=None, **parser_kwargs) -> int:
    """Run the job; ``parser_kwargs`` go to :func:`parse_args`."""
    args = parse_args(argv, **parser_kwargs)
    try:
        config = build_config(args)
        stages = tuple(s for s in args.stages.split(",") if s)
        from s2d_jax.experiment import STAGES

        bad = [s for s in stages if s not in STAGES]
        if bad:
            raise ValueError(f"--stages: unknown stage(s) {bad}; expected some of {STAGES}")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run_dir = args.run_dir or os.path.join("runs", f"{args.preset}-seed{config.seed}")
    if args.compile_cache:
        from s2d_jax.compile_options import use_compile_cache

        use_compile_cache(args.compile_cache)
    from s2d_jax.experiment import run

    t0 = time.time()
    try:
        precompile = args.precompile == "on"
        results = run(config, run_dir, stages, resume=args.resume,
                      progress=not args.no_progress, precompile=precompile,
                      overlap={"auto": None, "on": True, "off": False}[args.overlap])
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"finished in {time.time() - t0:.0f} s; outputs in {run_dir}")
    table = os.path.join(run_dir, "results.md")
    if any(split in results for split in config.eval.splits) and os.path.exists(table):
        with open(table) as f:  # the policy beside every baseline, bc included
            print(f.read())
    return 0


if __name__ == "__main__":
    from experiments.entry import prepare_process

    prepare_process()  # huge pages, XLA:CPU's LLVM level (experiments/entry.py)
    sys.exit(main())
