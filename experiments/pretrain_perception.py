"""Train frozen perception once: ψ_I, ψ_T and the detector + grounding head, to files.

    python -m experiments.pretrain_perception NAME [--preset quick] [--seed N]
        [--set key=value ...] [--out-dir s2d_jax/assets] [--commit SHA]

Trains the image-text encoder (``rl/clip.py``) and the detector with its grounding head
(``rl/detect.py``) exactly as a run's ``clip`` and ``detect`` stages do, from the stage
keys of ``--seed``, under the preset and overrides given (``--set detect.steps=20000``:
the budget a run cannot spend), measures them on held-out views and writes
``OUT_DIR/NAME_clip.msgpack``, ``OUT_DIR/NAME_detect.msgpack`` and ``OUT_DIR/NAME.json``
(``s2d_jax/rl/pretrained.py``). A run then loads them with ``--set clip.pretrained=NAME
--set detect.pretrained=NAME`` (a NAME in ``s2d_jax/assets``; else the file's path).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time


def _commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=os.path.dirname(os.path.abspath(__file__)), timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _host() -> dict:
    """The host's CPU model and core count (the record's machine beside the device kind)."""
    model = None
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f
                          if line.startswith("model name")), None)
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.pretrain_perception",
                                description=__doc__.splitlines()[0])
    p.add_argument("name", help="the files' stem: NAME_clip.msgpack, NAME_detect.msgpack, "
                                "NAME.json")
    p.add_argument("--preset", default="quick")
    p.add_argument("--seed", type=int, default=None, help="stage keys' seed (default 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override one config field (repeatable)")
    p.add_argument("--out-dir", default=None, help="default: s2d_jax/assets")
    p.add_argument("--commit", default=None, help="the code's commit (default: git's HEAD)")
    p.add_argument("--no-clip", action="store_true", help="train the detector only")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from experiments.grpo_openfly import build_config
    from s2d_jax.configs import apply_overrides

    try:
        if "/" in args.name or not args.name or args.name.endswith(".msgpack"):
            raise ValueError(f"NAME {args.name!r}: a bare file stem, e.g. quick")
        # The stages train here whatever the preset loads.
        config = apply_overrides(build_config(args), {"clip.pretrained": "",
                                                      "detect.pretrained": ""})
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    import jax
    from tqdm.auto import tqdm

    from s2d_jax.configs import to_dict
    from s2d_jax.experiment import stage_keys
    from s2d_jax.rl import clip, detect, detect_eval, pretrained

    out_dir = args.out_dir or pretrained.ASSETS
    os.makedirs(out_dir, exist_ok=True)
    k_clip, _, _, _, _, k_det = stage_keys(config.seed)
    metrics, wall = {}, {}
    if not args.no_clip:
        t0 = time.perf_counter()
        params, cm = clip.train_clip(k_clip, config.env, config.clip)
        cm["clip/retrieval_top1_test"] = float(clip.retrieval_accuracy(
            params, k_clip, config.env, 16, "test"))
        wall["clip_s"] = time.perf_counter() - t0
        path = os.path.join(out_dir, f"{args.name}_clip{pretrained.SUFFIX}")
        clip.save_clip(path, params)
        metrics.update(cm)
        print(f"clip: loss {cm['clip/loss']:.3f}, held-out retrieval top-1 "
              f"{cm['clip/retrieval_top1_test']:.2f} (chance 0.062); {wall['clip_s']:.0f} s "
              f"-> {path}", flush=True)
    d_cfg = config.detect
    bar = tqdm(total=d_cfg.steps, desc="detect", disable=args.no_progress)

    def show(step, m):
        bar.update(step - bar.n)
        bar.set_postfix(loss=f"{m['detect/loss']:.3f}")

    t0 = time.perf_counter()
    params, dm = detect_eval.train_and_assess(k_det, config.env, d_cfg, config.eval.episodes,
                                              show)
    bar.close()
    wall["detect_s"] = time.perf_counter() - t0
    print(detect_eval.summary_line(dm), flush=True)
    # A larger held-out measure for the record (the run re-measures on its own views).
    for split in ("val_seen", "val_unseen"):
        q = detect_eval.evaluate_detector(params, jax.random.fold_in(k_det, 7), config.env,
                                          d_cfg, episodes=128, views=4, split=split)
        dm.update({f"{split}/{k}": v for k, v in q.items()})
    path = os.path.join(out_dir, f"{args.name}_detect{pretrained.SUFFIX}")
    detect.save_detector(path, params)
    metrics.update(dm)
    cfg = to_dict(config)
    record = {"name": args.name, "command": [os.path.basename(sys.executable), "-m",
                                             "experiments.pretrain_perception",
                                             *(argv if argv is not None else sys.argv[1:])],
              "commit": args.commit or _commit(), "device": jax.devices()[0].device_kind,
              "host": _host(),
              "jax": jax.__version__, "created": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
              "preset": args.preset, "seed": config.seed,
              "trained_for": pretrained.trained_for(config),
              "clip": None if args.no_clip else cfg["clip"], "detect": cfg["detect"],
              "metrics": metrics, "wall_s": wall}
    info = pretrained.write_info(path, record)
    print(f"wrote {path} and {info}")
    return 0


if __name__ == "__main__":
    from experiments.entry import prepare_process

    prepare_process()  # huge pages, XLA:CPU's LLVM level (experiments/entry.py)
    raise SystemExit(main())
