"""Score recorded trajectories on an OpenFly or AerialVLN annotation file, overall and per scene.

    python -m experiments.evaluate PREDICTIONS ANNOTATIONS --protocol openfly|aerialvln
        [--json OUT] [--success-radius 20]

PREDICTIONS is a JSON object mapping each episode's key (OpenFly: its ``image_path``;
AerialVLN: its ``episode_id``) to ``{"positions": [[x, y, z], ...]}``: the start, then
the position after each action, in the readers' z-up frame (AirSim NED (x, y, z) is
(x, −y, −z) here). ANNOTATIONS is the benchmark's own file: an OpenFly annotation list,
or an AerialVLN ``{split}.json``. Scenes are the first component of ``image_path``
(``env_airsim_16``) for OpenFly and the ``scene_id`` for AerialVLN.

The metrics follow each benchmark's evaluation code (``s2d_jax.envs.metrics``): NE (m),
SR, OSR, SPL, SPLc, and for AerialVLN nDTW and SDTW (percent). SPL is OpenFly's:
straight-line start–goal distance over the summed step lengths, unclipped, so it can
exceed 100 when an agent stops inside the success radius before reaching the goal;
SPLc is the standard SPL of Anderson et al. (2018), ℓ / max(path, ℓ), at most 100.
Annotated episodes with no prediction are counted as missing, not scored.

The table goes to stdout. ``--json OUT`` also writes::

    {"protocol": "openfly", "success_radius": 20.0,
     "predictions": PATH, "annotations": PATH,
     "overall":   {"ne", "sr", "osr", "spl", "spl_clipped"[, "ndtw", "sdtw"],
                   "episodes", "missing"},
     "per_scene": {scene: {the same keys}},
     "episodes":  {key: {"scene", "num_steps", "ne", "success", "oracle_success",
                         "spl", "spl_clipped"[, "ndtw", "sdtw"]}}}

"overall" and "per_scene" hold NE in metres and the rest in percent; "episodes" holds
each episode's values (success 0/1, SPL, nDTW as fractions). A scene with no prediction
holds only its two counts. Exit status 0, or 2 with one ``error: ...`` line on stderr
(naming the file and the episode) when an input is bad; nothing is scored then.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from s2d_jax.data.evaluate import MAX_ACTIONS, evaluate_file, format_table

_NAMES = {"openfly": "OpenFly", "aerialvln": "AerialVLN"}


def _radius(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of metres, got {text!r}")
    return value


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate", description=__doc__.splitlines()[0],
        epilog="See the module docstring (python -m pydoc experiments.evaluate) for the "
               "prediction format and the JSON layout.")
    p.add_argument("predictions", metavar="PREDICTIONS",
                   help='JSON file: {"<episode key>": {"positions": [[x, y, z], ...]}, ...}')
    p.add_argument("annotations", metavar="ANNOTATIONS",
                   help="the benchmark's annotation file (OpenFly list, AerialVLN {split}.json)")
    p.add_argument("--protocol", required=True, choices=tuple(MAX_ACTIONS),
                   help="whose metric rules and file format to use")
    p.add_argument("--json", metavar="OUT", default=None,
                   help="also write overall, per-scene and per-episode results to OUT")
    p.add_argument("--success-radius", type=_radius, default=20.0, metavar="M",
                   help="success radius in metres (default: 20, both benchmarks)")
    return p.parse_args(argv)


def _check_output(path: str) -> None:
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise ValueError(f"--json {path}: is a directory")
    if not os.path.isdir(parent):
        raise ValueError(f"--json {path}: no such directory {parent}")


def _write_json(path: str, payload: dict) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(payload, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        if args.json is not None:
            _check_output(args.json)
        result = evaluate_file(args.predictions, args.annotations, args.protocol,
                               args.success_radius)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    agg = result["aggregate"]
    scored, missing = agg["episodes"], agg["missing"]
    print(f"{_NAMES[args.protocol]} protocol, success radius {args.success_radius:g} m: "
          f"{scored} of {scored + missing} annotated episodes scored, {missing} missing "
          f"(annotated, not predicted)")
    print(format_table(result, args.protocol))
    print("NE in metres, the rest in percent. SPL: OpenFly's (unclipped, may exceed 100); "
          "SPLc: clipped, Anderson et al. (2018).")
    if args.json is not None:
        _write_json(args.json, {
            "protocol": args.protocol, "success_radius": args.success_radius,
            "predictions": os.fspath(args.predictions), "annotations": os.fspath(args.annotations),
            "overall": agg, "per_scene": result["per_scene"], "episodes": result["episodes"]})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
