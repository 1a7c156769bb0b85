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
goal; for AerialVLN the annotation's reference path feeds nDTW / SDTW.
"""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

from s2d_jax.data.aerialvln import load_aerialvln
from s2d_jax.data.openfly import load_json, load_openfly, xyz_rows
from s2d_jax.envs import metrics

MAX_ACTIONS = {"openfly": 100, "aerialvln": 500}
_PER_EPISODE = ("ne", "success", "oracle_success", "spl", "ndtw", "sdtw")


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


def _load_annotations(annotations, protocol: str):
    if isinstance(annotations, (str, os.PathLike)):
        loader = load_openfly if protocol == "openfly" else load_aerialvln
        return os.fspath(annotations), loader(annotations)
    return "<annotations>", list(annotations)


def evaluate_file(predictions, annotations, protocol: str = "openfly",
                  success_radius: float = 20.0) -> dict:
    """Per-episode and aggregate metrics of ``predictions`` (module docstring).

    predictions: path or dict; annotations: path or list of records of the
    protocol's reader. Returns ``{"episodes": {key: {...}}, "aggregate": {...}}``;
    the aggregate holds "ne" (m), "sr", "osr", "spl" (and "ndtw", "sdtw" for
    aerialvln) in percent, "episodes" scored and "missing" (annotated, unpredicted).
    """
    if protocol not in MAX_ACTIONS:
        raise ValueError(f"protocol: unknown protocol {protocol!r}; expected one of "
                         f"{tuple(MAX_ACTIONS)}")
    ann_name, records = _load_annotations(annotations, protocol)
    by_key = {}
    for r in records:
        if r.key in by_key:
            raise ValueError(f"{ann_name}: episode {r.index}: field 'key': duplicate episode "
                             f"key {r.key!r}")
        by_key[r.key] = r
    pred_name = os.fspath(predictions) if isinstance(predictions, (str, os.PathLike)) else (
        "<predictions>")
    preds = load_json(predictions) if pred_name != "<predictions>" else predictions
    if not isinstance(preds, dict):
        raise ValueError(f"{pred_name}: expected a JSON object mapping episode keys to "
                         "{'positions': [...]}")
    with_ref = protocol == "aerialvln"
    fn = _metric_fn(protocol, with_ref)
    per, rows = {}, []
    for key, entry in preds.items():
        key = str(key)  # JSON object keys are strings; accept int episode ids in dicts
        if key not in by_key:
            raise ValueError(f"{pred_name}: episode {key!r}: field 'key': not in the "
                             f"annotations {ann_name}")
        if not isinstance(entry, dict) or "positions" not in entry:
            raise ValueError(f"{pred_name}: episode {key!r}: field 'positions': missing")
        pos = xyz_rows(entry["positions"], "positions", pred_name, repr(key))
        pos = pos[: MAX_ACTIONS[protocol] + 1]
        rec = by_key[key]
        p = _pad(pos, _bucket(len(pos)))
        if with_ref:
            ref = _pad(rec.reference, _bucket(len(rec.reference)))
            m = fn(p, len(pos) - 1, rec.goal, ref, len(rec.reference), success_radius)
        else:
            m = fn(p, len(pos) - 1, rec.goal, success_radius)
        m = {k: float(v) for k, v in jax.device_get(m).items() if k in _PER_EPISODE}
        m["num_steps"] = len(pos) - 1
        per[key] = m
        rows.append(m)
    agg = {"episodes": len(rows), "missing": len(set(by_key) - set(per))}
    if rows:
        batch = {k: np.asarray([r[k] for r in rows]) for k in rows[0] if k in _PER_EPISODE}
        agg.update({k: float(v) for k, v in metrics.aggregate(batch).items()})
    return {"episodes": per, "aggregate": agg}
