"""Which episodes one sweep row changes against another (s2d_jax.sweep.episode_diff).

    python -m experiments.sweep_diff RUN_DIR ROW_A ROW_B [--split val_unseen]
        [--episodes N] [--out PREFIX]

Both rows' saved parameters (``variants/<row>/params``, every seed) are evaluated greedily
on the same split episodes with the keys the sweep's own evaluation used, so with the
sweep's episode count the SR of each seed is the one in its record (printed beside it: a
different machine may differ in the last digits). Writes PREFIX.json and PREFIX.md
(default RUN_DIR/diff-ROW_A-ROW_B-SPLIT): SR per seed, episodes fixed and broken, the same
by route length, corners, mentioned landmarks, climb and instruction words, failure kinds,
how often each row's agent stagnated and LOC acted, how often it was stuck against a wall,
and the episodes changed most with their instructions.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def find_variant(run_dir: str, name: str, base, sweeps):
    """(sweep, variant, record) of the finished row ``name`` of ``run_dir``: the sweep
    whose variant of that name has the record's fingerprint."""
    from s2d_jax.sweep.runner import fingerprints

    path = os.path.join(run_dir, "variants", f"{name}.json")
    if not os.path.exists(path):
        raise ValueError(f"{path}: no such file (row {name!r} has not finished in {run_dir})")
    if not os.path.isdir(os.path.join(run_dir, "variants", name, "params")):
        raise ValueError(f"{os.path.join(run_dir, 'variants', name, 'params')}: no saved "
                         f"parameters for row {name!r}")
    with open(path) as f:
        rec = json.load(f)
    for sweep in sweeps.values():
        if name in {v.name for v in sweep.variants} and \
                fingerprints(sweep, base, rec["seeds"])[name] == rec.get("fingerprint"):
            return sweep, sweep.variant(name), rec
    raise ValueError(f"{path}: matches no sweep's row {name!r} under {run_dir}/config.json "
                     "(another configuration or seed list)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.sweep_diff",
                                description=__doc__.splitlines()[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir")
    p.add_argument("row_a")
    p.add_argument("row_b")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--episodes", type=int, default=None,
                   help="episodes of the split (default: the sweep's own count)")
    p.add_argument("--out", default=None, help="output prefix (PREFIX.json, PREFIX.md)")
    args = p.parse_args(argv)
    try:
        from s2d_jax.configs import from_dict
        from s2d_jax.envs import splits
        from s2d_jax.sweep.variants import SWEEPS

        cfg_path = os.path.join(args.run_dir, "config.json")
        if not os.path.exists(cfg_path):
            raise ValueError(f"{cfg_path}: no such file (is {args.run_dir} a sweep run "
                             "directory?)")
        with open(cfg_path) as f:
            base = from_dict(json.load(f))
        if args.split not in splits.SPLITS:
            raise ValueError(f"--split {args.split!r}: expected one of {splits.SPLITS}")
        found = [find_variant(args.run_dir, n, base, SWEEPS) for n in (args.row_a, args.row_b)]
        if found[0][2]["seeds"] != found[1][2]["seeds"]:
            raise ValueError(f"rows {args.row_a!r} and {args.row_b!r} have different seeds "
                             f"({found[0][2]['seeds']} and {found[1][2]['seeds']})")
        if base.perception == "learned" and not os.path.isdir(
                os.path.join(args.run_dir, "detect")):
            raise ValueError(f"{os.path.join(args.run_dir, 'detect')}: the sweep's frozen "
                             "detector is missing (learned perception)")
        n = args.episodes or base.eval.episodes
        if n < 1:
            raise ValueError(f"--episodes {n}: expected at least 1")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    import jax
    import numpy as np

    from s2d_jax.envs import routes
    from s2d_jax.sweep import episode_diff as D
    from s2d_jax.sweep import programs as P
    from s2d_jax.sweep.runner import Runner, variant_config

    seeds = found[0][2]["seeds"]
    episodes = splits.make_split(args.split, n, base.env)
    keys = P.fold(P.seed_keys(seeds, "eval"), splits.SPLITS.index(args.split))
    per, record_sr, det = [], [], None
    for sweep, v, rec in found:
        runner = Runner(sweep, base, args.run_dir, seeds, resume=True, progress=False)
        progs = runner.programs(variant_config(base, v))
        params = runner.load_params(v.name, progs)
        det = runner.detector() if det is None else det  # restored once for both rows
        out = jax.device_get(progs.evaluate(params, episodes, keys, det))
        per.append({k: np.asarray(out[k]) for k in (
            "success", "oracle_success", "steps", "ne", "loc_steps", "stagnant_steps",
            "loc_still_steps", "longest_block_run", "deadlocked")})
        record_sr.append([rec["eval"][str(s)].get(args.split, {}).get("sr") for s in seeds])
    res = D.compare(per[0], per[1], D.episode_features(episodes), base.env.max_steps)
    for c in res["changed"]:
        i = c["episode"]
        c["text"] = routes.instruction_text(episodes.tokens[i], episodes.token_mask[i])
    res.update(run_dir=args.run_dir, rows=[args.row_a, args.row_b], split=args.split,
               record_sr={"a": record_sr[0], "b": record_sr[1]},
               recomputed_sr={"a": [p["sr_a"] for p in res["per_seed"]],
                              "b": [p["sr_b"] for p in res["per_seed"]]})
    prefix = args.out or os.path.join(args.run_dir,
                                      f"diff-{args.row_a}-{args.row_b}-{args.split}")
    with open(prefix + ".json", "w") as f:
        json.dump(res, f, indent=1, default=float)
    with open(prefix + ".md", "w") as f:
        f.write(D.markdown(res, args.row_a, args.row_b, args.split))
    for tag, name in (("a", args.row_a), ("b", args.row_b)):
        print(f"{name}: SR per seed {res['recomputed_sr'][tag]} (record "
              f"{res['record_sr'][tag]})")
    print(f"{args.row_b} against {args.row_a}: {res['fixed']} fixed, {res['broken']} broken "
          f"-> {prefix}.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
