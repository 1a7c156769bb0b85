"""Reader for OpenFly annotation files (FORMATS.md, "OpenFly").

The file is a JSON list of episodes with ``image_path``, ``gpt_instruction``,
``action``, ``index_list``, ``pos`` and ``yaw``; all per-step lists have the
same length. Positions come from ``pos`` (first three values of each row, z up),
never from integrating actions, because the public files do not always agree.

Action ids 0..9 are the ``openfly`` preset's ids unchanged; the take-off (−1)
and landing (−2) markers become "up 3 m" (4) and "down 3 m" (5) and are kept
as flags. Any problem stops with one ``ValueError`` naming the file, the
episode index and the field.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from s2d_jax.envs.language import Vocabulary, build_vocabulary_from_texts

TAKEOFF, LANDING = -1, -2
UP, DOWN = 4, 5
NUM_OPENFLY_ACTIONS = 10


def fail(path, index, field: str, problem: str):
    where = f"{path}: episode {index}" if index is not None else f"{path}"
    raise ValueError(f"{where}: field {field!r}: {problem}")


def load_json(path, what: str = "annotation file"):
    """Parsed JSON of ``path`` (a clear ValueError naming the file, ``what`` it should be,
    otherwise)."""
    try:
        with open(os.fspath(path), encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such {what}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not valid JSON (not UTF-8 text)") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read the {what} ({e.strerror})") from None


def get(ep, field: str, path, index, kind=None):
    if not isinstance(ep, dict):
        fail(path, index, field, "episode is not a JSON object")
    if field not in ep:
        fail(path, index, field, "missing")
    value = ep[field]
    if kind is not None and not isinstance(value, kind):
        fail(path, index, field, f"expected {getattr(kind, '__name__', kind)}, "
                                 f"got {type(value).__name__}")
    return value


def xyz_rows(rows, field: str, path, index) -> np.ndarray:
    """``[T, 3]`` float32 from rows of at least three numbers (extra values dropped)."""
    if not isinstance(rows, list) or not rows:
        fail(path, index, field, "expected a non-empty list of [x, y, z] rows")
    out = np.zeros((len(rows), 3), np.float32)
    for t, r in enumerate(rows):
        if not isinstance(r, (list, tuple)) or len(r) < 3:
            fail(path, index, field, f"row {t} must hold at least 3 numbers, got {r!r}")
        try:
            out[t] = [float(v) for v in r[:3]]
        except (TypeError, ValueError):
            fail(path, index, field, f"row {t} is not numeric: {r!r}")
    return out


@dataclass(frozen=True)
class OpenFlyRecord:
    """One OpenFly episode. T = steps; positions/reference [T, 3], yaw [T], actions [T]
    (preset ids), takeoff/landing [T] flags, start_pose [4], goal [3] = last ``pos``,
    tokens/token_mask [max_tokens]. ``key`` (= ``image_path``) names it in predictions."""

    key: str
    index: int
    scene: str
    trajectory_class: str
    instruction: str
    actions: np.ndarray
    takeoff: np.ndarray
    landing: np.ndarray
    image_stems: tuple[str, ...]
    positions: np.ndarray
    yaw: np.ndarray
    start_pose: np.ndarray
    goal: np.ndarray
    reference: np.ndarray
    tokens: np.ndarray
    token_mask: np.ndarray


def map_action(a, path, index, t) -> tuple[int, bool, bool]:
    """OpenFly id → (preset id, take-off flag, landing flag)."""
    if isinstance(a, bool) or not isinstance(a, int):
        fail(path, index, "action", f"step {t}: expected an int id, got {a!r}")
    if a == TAKEOFF:
        return UP, True, False
    if a == LANDING:
        return DOWN, False, True
    if not 0 <= a < NUM_OPENFLY_ACTIONS:
        fail(path, index, "action", f"step {t}: unknown action id {a} (valid: 0..9, -1, -2)")
    return a, False, False


def _parse(ep, path, index: int):
    image_path = get(ep, "image_path", path, index, str)
    parts = [p for p in image_path.replace("\\", "/").split("/") if p]
    if len(parts) < 3:
        fail(path, index, "image_path", f"expected scene/…/trajectory_class/…, got {image_path!r}")
    text = get(ep, "gpt_instruction", path, index, str)
    acts = get(ep, "action", path, index, list)
    stems = get(ep, "index_list", path, index, list)
    pos = xyz_rows(get(ep, "pos", path, index, list), "pos", path, index)
    yaw_raw = get(ep, "yaw", path, index, list)
    n = len(acts)
    if n == 0:
        fail(path, index, "action", "empty action list")
    for field, seq in (("index_list", stems), ("pos", pos), ("yaw", yaw_raw)):
        if len(seq) != n:
            fail(path, index, field, f"has {len(seq)} entries but 'action' has {n}")
    try:
        yaw = np.asarray([float(v) for v in yaw_raw], np.float32)
    except (TypeError, ValueError):
        fail(path, index, "yaw", "expected a list of numbers")
    mapped = [map_action(a, path, index, t) for t, a in enumerate(acts)]
    return dict(key=image_path, index=index, scene=parts[0], trajectory_class=parts[2],
                instruction=text,
                actions=np.asarray([m[0] for m in mapped], np.int32),
                takeoff=np.asarray([m[1] for m in mapped], bool),
                landing=np.asarray([m[2] for m in mapped], bool),
                image_stems=tuple(str(s) for s in stems), positions=pos, yaw=yaw,
                start_pose=np.concatenate([pos[0], yaw[:1]]).astype(np.float32),
                goal=pos[-1].copy(), reference=pos.copy())


def load_openfly(path, vocab: Vocabulary | None = None,
                 max_tokens: int = 128) -> list[OpenFlyRecord]:
    """Read an OpenFly annotation file into records (vocabulary built from the file's
    instructions when ``vocab`` is None; see :func:`build_vocabulary_from_texts`)."""
    data = load_json(path)
    if not isinstance(data, list):
        hint = " (an AerialVLN file? its protocol is aerialvln)" if (
            isinstance(data, dict) and "episodes" in data) else ""
        raise ValueError(f"{path}: expected a JSON list of episodes, got "
                         f"{type(data).__name__}{hint}")
    parsed = [_parse(ep, path, i) for i, ep in enumerate(data)]
    return tokenized_records(parsed, OpenFlyRecord, vocab, max_tokens)


def tokenized_records(parsed: list[dict], record_cls, vocab: Vocabulary | None,
                      max_tokens: int) -> list:
    """Records of ``record_cls`` from parsed fields plus the instruction's tokens and mask
    (a vocabulary built from these instructions when ``vocab`` is None)."""
    if vocab is None:
        vocab = build_vocabulary_from_texts([p["instruction"] for p in parsed])
    records = []
    for p in parsed:
        ids, mask = vocab.encode(p["instruction"], max_tokens)
        records.append(record_cls(**p, tokens=ids, token_mask=mask))
    return records
