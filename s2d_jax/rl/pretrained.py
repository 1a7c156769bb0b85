"""Pretrained frozen perception: ψ_I, ψ_T and the detector + grounding head, from files.

The paper's perception is pretrained and frozen: CLIP gives ψ_I, ψ_T (the semantic reward
and the revisit test, §3.5), Oriented R-CNN and Grounding DINO give the proposals and Γ
(§3.1-3.2); the navigation run trains none of them. Ours learn from this simulator's
renders (``rl/clip.py``, ``rl/detect.py``), and a run's ``clip`` and ``detect`` stages can
train them from scratch. ``python -m experiments.pretrain_perception NAME`` trains both
once instead, at a budget a 2-core CPU run cannot spend on them, and writes

* ``NAME_clip.msgpack``: ψ_I, ψ_T (``rl/checkpoint.py``'s one-file format: the
  parameters and their static sizes);
* ``NAME_detect.msgpack``: the detector and grounding head;
* ``NAME.json``: where they come from — the command, commit, device and wall time, the
  configurations they were trained under (``trained_for``: what the views and
  instructions depend on; ``clip``, ``detect``: the stages' sections) and their held-out
  quality.

A configuration names them by ``ClipConfig.pretrained`` / ``DetectConfig.pretrained``: a
NAME shipped in ``s2d_jax/assets`` or the path of a ``.msgpack`` file beside its
``.json``. :func:`check` runs before any work: a missing file, or files trained for other
views or instructions than the run's (:func:`trained_for`), stop the run with one message
naming the file and the first field that differs. The parameter shapes are checked when
the stage loads them (``checkpoint.load_params``).
"""

from __future__ import annotations

import dataclasses
import json
import os

from s2d_jax.configs import TrainConfig
from s2d_jax.rl.checkpoint import PARAMS_FILE_SUFFIX as SUFFIX
from s2d_jax.rl.checkpoint import with_defaults

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets")
KINDS = ("clip", "detect")


def model_file(spec: str, kind: str) -> str:
    """The parameter file of ``kind`` ("clip" | "detect") that ``spec`` names: a shipped
    NAME (no path separator, no suffix) is ``s2d_jax/assets/NAME_<kind>.msgpack``; anything
    else is a path."""
    if kind not in KINDS:
        raise ValueError(f"pretrained: unknown kind {kind!r}; expected one of {KINDS}")
    if spec.endswith(SUFFIX) or "/" in spec or os.sep in spec:
        return os.path.abspath(spec)
    return os.path.join(ASSETS, f"{spec}_{kind}{SUFFIX}")


def info_file(path: str) -> str:
    """The provenance JSON beside a parameter file: NAME.json for NAME_clip.msgpack and
    NAME_detect.msgpack."""
    stem = path[:-len(SUFFIX)] if path.endswith(SUFFIX) else path
    for kind in KINDS:
        if stem.endswith("_" + kind):
            stem = stem[:-len(kind) - 1]
            break
    return stem + ".json"


def trained_for(config: TrainConfig) -> dict:
    """What frozen perception depends on besides its parameter shapes, as flat dotted keys:
    the views (the env's action preset and the scene, camera and task generators whose
    train-split routes and streets the views are rendered along) and the visibility rule
    of its targets (``env.perception.min_pixels``, ``clip.min_pixels``)."""
    env = config.env
    out = {"env.preset": env.preset, "env.perception.min_pixels": env.perception.min_pixels,
           "clip.min_pixels": config.clip.min_pixels}
    for section in ("scene", "camera", "task"):
        for k, v in dataclasses.asdict(getattr(env, section)).items():
            out[f"env.{section}.{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def read_info(path: str) -> dict:
    """The provenance record of a parameter file (:func:`info_file`); ValueError naming the
    file when it or its record is missing or unreadable (a configuration error: the run
    stops before any work, as for a bad ``--set``)."""
    info = info_file(path)
    if not os.path.isfile(path):
        shipped = sorted(f[:-len("_detect" + SUFFIX)] for f in os.listdir(ASSETS)
                         if f.endswith("_detect" + SUFFIX)) if os.path.isdir(ASSETS) else []
        raise ValueError(f"pretrained perception file {path!r} does not exist (shipped "
                         f"names: {', '.join(shipped) or 'none'})")
    if not os.path.isfile(info):
        raise ValueError(f"pretrained perception {path!r}: its record {info!r} does not "
                         "exist")
    try:
        with open(info) as f:
            record = json.load(f)
        record["trained_for"]
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"pretrained perception record {info!r} could not be read: "
                         f"{err!r}") from None
    return record


def used(config: TrainConfig) -> dict:
    """``{kind: parameter file}`` of the frozen models ``config`` loads instead of training
    (the detector only with learned perception)."""
    out = {}
    if config.clip.pretrained:
        out["clip"] = model_file(config.clip.pretrained, "clip")
    if config.detect.pretrained and config.perception == "learned":
        out["detect"] = model_file(config.detect.pretrained, "detect")
    return out


def check(config: TrainConfig) -> dict:
    """Stop before any work if a pretrained file ``config`` names is missing or was trained
    for other views or instructions (:func:`trained_for`). Returns ``{kind: record}``."""
    want = trained_for(config)
    # A key a record lacks names a field added since the files were trained: they were
    # trained under its default (the field's dataclass default), as a checkpoint is read.
    defaults = trained_for(TrainConfig())
    records = {}
    for kind, path in used(config).items():
        record = read_info(path)
        got = with_defaults(record["trained_for"], defaults)
        for key, value in want.items():
            if key not in got or got[key] != value:
                raise ValueError(
                    f"pretrained perception {path!r} was trained for {key}="
                    f"{got.get(key, '(absent)')!r}, this run has {value!r}; set "
                    f"{kind}.pretrained= (empty) to train it in the run instead")
        records[kind] = record
    return records


def load_clip(spec: str, like):
    """ψ_I, ψ_T from the file ``spec`` names, in the structure of ``like`` (ClipParams)."""
    from s2d_jax.rl import clip

    return clip.load_clip(model_file(spec, "clip"), like)


def load_detector(spec: str, like):
    """The detector and grounding head from the file ``spec`` names, in the structure of
    ``like`` (DetectorParams)."""
    from s2d_jax.rl import detect

    return detect.load_detector(model_file(spec, "detect"), like)


def write_info(path: str, record: dict) -> str:
    """Write a provenance record (atomic); returns its path."""
    info = info_file(path)
    tmp = info + ".tmp"
    with open(tmp, "w") as f:
        json.dump(record, f, indent=1, sort_keys=True, default=float)
        f.write("\n")
    os.replace(tmp, info)
    return info
