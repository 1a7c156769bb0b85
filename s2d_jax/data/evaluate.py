"""Score predicted trajectories against an OpenFly or AerialVLN annotation file.

Prediction format (a JSON file or an equivalent dict)::

    {"<episode key>": {"positions": [[x, y, z], [x, y, z], ...]}, ...}

The key is the record's ``key``: the ``image_path`` of an OpenFly episode, the
``episode_id`` (as a string) of an AerialVLN episode. ``positions`` starts with
the start position and has one row per action taken (the stop action included,
repeating the final position), in the readers' z-up frame (convert AirSim NED
with :func:`s2d_jax.data.aerialvln.ned_to_zup`). Rows beyond the protocol's
action limit (100 OpenFly, 500 AerialVLN) are ignored: the episode ended there.

Metrics follow :func:`s2d_jax.envs.metrics.episode_metrics` with the annotation's
goal; for AerialVLN the annotation's reference path feeds nDTW / SDTW. Results are
reported overall and per scene: the record's ``scene``, the first component of
``image_path`` for OpenFly (``env_airsim_16``), the ``scene_id`` for AerialVLN.

Every prediction is checked before any metric is computed; a problem stops with one
``ValueError`` naming the file and the episode.
"""

from __future__ import annotations

import functools
import math
import os
import re

import jax
import numpy as np

from s2d_jax.data.aerialvln import load_aerialvln
from s2d_jax.data.openfly import load_json, load_openfly, xyz_rows
from s2d_jax.envs import metrics

MAX_ACTIONS = {"openfly": 100, "aerialvln": 500}
_PER_EPISODE = ("ne", "success", "oracle_success", "spl", "spl_clipped", "ndtw", "sdtw")


def _bucket(n: int) -> int:
    """Padded length (power of two, >= 16) so few shapes are compiled."""
    return max(16, 1 << (int(n) - 1).bit_length())


@functools.lru_cache(maxsize=None)
def _metric_fn(protocol: str, with_ref: bool):
    if with_ref:
        return jax.jit(lambda p, n, g, r, rl, rad: metrics.episode_metrics(
            p, n, g, r, rl, protocol=protocol, success_radius=rad))
    return jax.jit(lambda p, n, g, rad: metrics.episode_metrics(
        p, n, g, protocol=protocol, success_radius=rad))


def _pad(rows: np.ndarray, size: int) -> np.ndarray:
    return np.concatenate([rows, np.repeat(rows[-1:], size - len(rows), 0)]).astype(np.float32)


def scene_sort_key(scene: str):
    """Natural order of scene names: ``env_airsim_2`` before ``env_airsim_10``, 2 before 10."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", scene)]


def _load_annotations(annotations, protocol: str):
    if isinstance(annotations, (str, os.PathLike)):
        loader = load_openfly if protocol == "openfly" else load_aerialvln
        return os.fspath(annotations), loader(annotations)
    return "<annotations>", list(annotations)


def _index_records(records, ann_name: str) -> dict:
    by_key = {}
    for r in records:
        if r.key in by_key:
            raise ValueError(f"{ann_name}: episode {r.index}: field 'key': duplicate episode "
                             f"key {r.key!r}")
        by_key[r.key] = r
    return by_key


def _check_predictions(preds, pred_name: str, by_key: dict, ann_name: str,
                       protocol: str) -> dict:
    """{key: positions [n+1, 3] float32} of every prediction, truncated to the action
    limit; the first problem found raises a ValueError naming the file and the episode."""
    if not isinstance(preds, dict):
        raise ValueError(f"{pred_name}: expected a JSON object mapping episode keys to "
                         f"{{'positions': [...]}}, got {type(preds).__name__}")
    out = {}
    for key, entry in preds.items():
        key = str(key)  # JSON object keys are strings; accept int episode ids in dicts
        where = f"{pred_name}: episode {key!r}"
        if key in out:
            raise ValueError(f"{where}: field 'key': given twice")
        if key not in by_key:
            raise ValueError(f"{where}: field 'key': not in the annotations {ann_name}")
        if not isinstance(entry, dict) or "positions" not in entry:
            raise ValueError(f"{where}: field 'positions': missing")
        pos = xyz_rows(entry["positions"], "positions", pred_name, repr(key))
        bad = np.flatnonzero(~np.all(np.isfinite(pos), axis=1))
        if bad.size:
            raise ValueError(f"{where}: field 'positions': row {int(bad[0])} is not finite: "
                             f"{pos[bad[0]].tolist()}")
        out[key] = pos[: MAX_ACTIONS[protocol] + 1]
    return out


# Columns of the text table: (report key, header, decimals).
_COLUMNS = (("ne", "NE", 2), ("sr", "SR", 1), ("osr", "OSR", 1), ("spl", "SPL", 1),
            ("spl_clipped", "SPLc", 1), ("ndtw", "nDTW", 1), ("sdtw", "SDTW", 1))
_aggregate = jax.jit(metrics.aggregate)


def _summary(rows: list[dict], missing: int) -> dict:
    """Means of per-episode rows in the report's units (:func:`metrics.aggregate`, over a
    batch padded to a bucket so few shapes compile), with "episodes" and "missing"."""
    out = {"episodes": len(rows), "missing": missing}
    if rows:
        size = _bucket(len(rows))
        batch = {k: np.pad(np.asarray([r[k] for r in rows], np.float32), (0, size - len(rows)))
                 for k in _PER_EPISODE if k in rows[0]}
        mask = np.arange(size) < len(rows)
        agg = _aggregate(batch, mask)
        out = {k: float(agg[k]) for k, _, _ in _COLUMNS if k in agg} | out
    return out


def evaluate_file(predictions, annotations, protocol: str = "openfly",
                  success_radius: float = 20.0) -> dict:
    """Per-episode, per-scene and aggregate metrics of ``predictions`` (module docstring).

    predictions: path or dict; annotations: path or list of records of the
    protocol's reader. Returns::

        {"episodes": {key: {"scene", "num_steps", "ne", "success", "oracle_success",
                            "spl", "spl_clipped"[, "ndtw", "sdtw"]}},
         "aggregate": {...},
         "per_scene": {scene: {...}}}

    Per episode, the metrics of :func:`~s2d_jax.envs.metrics.episode_metrics` (NE in
    metres, the others fractions: "spl" is OpenFly's unclipped SPL, which may exceed 1,
    "spl_clipped" the standard one in [0, 1]). The aggregate and each per-scene entry
    hold "ne" (m), "sr", "osr", "spl", "spl_clipped" (and "ndtw", "sdtw" for aerialvln)
    in percent, "episodes" scored and "missing" (annotated, unpredicted); a scene with
    no prediction holds only the two counts. Scenes are in natural order
    (:func:`scene_sort_key`).
    """
    if protocol not in MAX_ACTIONS:
        raise ValueError(f"protocol: unknown protocol {protocol!r}; expected one of "
                         f"{tuple(MAX_ACTIONS)}")
    try:
        radius = float(success_radius)
    except (TypeError, ValueError):
        radius = math.nan
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"success_radius: expected a positive number of metres, got "
                         f"{success_radius!r}")
    ann_name, records = _load_annotations(annotations, protocol)
    by_key = _index_records(records, ann_name)
    if isinstance(predictions, (str, os.PathLike)):
        pred_name = os.fspath(predictions)
        preds = load_json(predictions, "predictions file")
    else:
        pred_name, preds = "<predictions>", predictions
    paths = _check_predictions(preds, pred_name, by_key, ann_name, protocol)

    with_ref = protocol == "aerialvln"
    fn = _metric_fn(protocol, with_ref)
    per = {}
    for key, pos in paths.items():
        rec = by_key[key]
        p = _pad(pos, _bucket(len(pos)))
        if with_ref:
            ref = _pad(rec.reference, _bucket(len(rec.reference)))
            m = fn(p, len(pos) - 1, rec.goal, ref, len(rec.reference), radius)
        else:
            m = fn(p, len(pos) - 1, rec.goal, radius)
        m = jax.device_get(m)
        per[key] = {"scene": rec.scene, "num_steps": len(pos) - 1,
                    **{k: float(m[k]) for k in _PER_EPISODE if k in m}}

    scenes = sorted({r.scene for r in by_key.values()}, key=scene_sort_key)
    per_scene = {}
    for scene in scenes:
        keys = [k for k, r in by_key.items() if r.scene == scene]
        rows = [per[k] for k in keys if k in per]
        per_scene[scene] = _summary(rows, len(keys) - len(rows))
    return {"episodes": per, "aggregate": _summary(list(per.values()), len(by_key) - len(per)),
            "per_scene": per_scene}


def format_table(result: dict, protocol: str) -> str:
    """The per-scene rows and the overall row of an :func:`evaluate_file` result as an
    aligned text table (NE in metres, the rest in percent; a scene with no prediction
    shows "-")."""
    agg = result["aggregate"]
    cols = [c for c in _COLUMNS if protocol == "aerialvln" or c[0] not in ("ndtw", "sdtw")]
    rows = list(result["per_scene"].items()) + [("overall", agg)]
    width = max(len("scene"), *(len(s) for s, _ in rows))
    header = f"{'scene':<{width}}  {'episodes':>8}  {'missing':>7}" + "".join(
        f"  {h:>6}" for _, h, _ in cols)
    lines = [header, "-" * len(header)]
    for scene, r in rows:
        if scene == "overall":
            lines.append("-" * len(header))
        vals = "".join(f"  {r[k]:>6.{d}f}" if k in r else f"  {'-':>6}" for k, _, d in cols)
        lines.append(f"{scene:<{width}}  {r['episodes']:>8d}  {r['missing']:>7d}{vals}")
    return "\n".join(lines)
