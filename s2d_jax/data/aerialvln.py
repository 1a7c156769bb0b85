"""Reader for AerialVLN annotation files (FORMATS.md, "AerialVLN").

``{split}.json`` holds ``{"episodes": [...]}``; each episode has ``episode_id``,
``trajectory_id``, ``scene_id``, ``start_position``, ``start_rotation``
[w, x, y, z], ``goals[0]["position"]``, ``reference_path`` (rows whose first
three values are x, y, z), ``actions`` and ``instruction.instruction_text``.

Frames: the files use AirSim NED (x north, y east, z down). Records are in
this project's z-up frame by the map (x, y, z) → (x, −y, −z), a 180° rotation
about x (right-handed, x north, y west, z up). A quaternion q = (w, x, y, z)
becomes (w, x, −y, −z), so the z-up yaw is the negated NED heading:
ψ = −atan2(2(wz + xy), 1 − 2(y² + z²)); forward (cos ψ, sin ψ) is the NED
forward (cos ψ_ned, sin ψ_ned) with y flipped. :func:`ned_to_zup` converts
positions (e.g. a simulator's predictions) the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from s2d_jax.data.openfly import fail, get, load_json, tokenized_records, xyz_rows
from s2d_jax.envs.language import Vocabulary

NUM_AERIALVLN_ACTIONS = 8
_FLIP = np.array([1.0, -1.0, -1.0], np.float32)


def ned_to_zup(xyz) -> np.ndarray:
    """AirSim NED positions ``[..., 3]`` → z-up ``[..., 3]``: (x, y, z) ↦ (x, −y, −z)."""
    return np.asarray(xyz, np.float32) * _FLIP


def ned_quat_to_zup_yaw(q) -> float:
    """Yaw (rad, z-up frame, wrapped to (−π, π]) of an NED quaternion [w, x, y, z]."""
    w, x, y, z = (float(v) for v in q)
    yaw = -math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return math.pi - math.fmod(math.pi - yaw + 4.0 * math.pi, 2.0 * math.pi)


@dataclass(frozen=True)
class AerialVLNRecord:
    """One AerialVLN episode in the z-up frame. start_pose [4]; goal [3];
    reference [R, 3]; actions [T] int32; tokens/token_mask [max_tokens].
    ``key`` (= str(episode_id)) names it in predictions; ``scene`` (= scene_id) is the
    scene it is grouped by, as :class:`~s2d_jax.data.openfly.OpenFlyRecord`'s."""

    key: str
    index: int
    episode_id: str
    trajectory_id: str
    scene_id: str
    instruction: str
    start_pose: np.ndarray
    goal: np.ndarray
    reference: np.ndarray
    actions: np.ndarray
    tokens: np.ndarray
    token_mask: np.ndarray
    scene: str


def _vector(value, n: int, field: str, path, index) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        fail(path, index, field, f"expected {n} numbers, got {value!r}")
    try:
        return np.asarray([float(v) for v in value], np.float32)
    except (TypeError, ValueError):
        fail(path, index, field, f"expected {n} numbers, got {value!r}")


def _parse(ep, path, index: int):
    ids = {f: str(get(ep, f, path, index)) for f in ("episode_id", "trajectory_id", "scene_id")}
    start = _vector(get(ep, "start_position", path, index), 3, "start_position", path, index)
    quat = _vector(get(ep, "start_rotation", path, index), 4, "start_rotation", path, index)
    goals = get(ep, "goals", path, index, list)
    if not goals or not isinstance(goals[0], dict) or "position" not in goals[0]:
        fail(path, index, "goals", "expected a non-empty list whose first entry has 'position'")
    goal = _vector(goals[0]["position"], 3, "goals", path, index)
    ref = xyz_rows(get(ep, "reference_path", path, index, list), "reference_path", path, index)
    acts = get(ep, "actions", path, index, list)
    if not acts:
        fail(path, index, "actions", "empty action list")
    for t, a in enumerate(acts):
        if isinstance(a, bool) or not isinstance(a, int) or not 0 <= a < NUM_AERIALVLN_ACTIONS:
            fail(path, index, "actions", f"step {t}: unknown action id {a!r} (valid: 0..7)")
    instr = get(ep, "instruction", path, index, dict)
    if not isinstance(instr.get("instruction_text"), str):
        fail(path, index, "instruction", "missing string 'instruction_text'")
    yaw = ned_quat_to_zup_yaw(quat)
    return dict(key=ids["episode_id"], index=index, **ids, scene=ids["scene_id"],
                instruction=instr["instruction_text"],
                start_pose=np.concatenate([ned_to_zup(start), [yaw]]).astype(np.float32),
                goal=ned_to_zup(goal), reference=ned_to_zup(ref),
                actions=np.asarray(acts, np.int32))


def load_aerialvln(path, vocab: Vocabulary | None = None,
                   max_tokens: int = 256) -> list[AerialVLNRecord]:
    """Read an AerialVLN ``{split}.json`` into records (z-up frame, module docstring);
    vocabulary built from the file's instructions when ``vocab`` is None."""
    data = load_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        hint = " (an OpenFly annotation list? its protocol is openfly)" if isinstance(
            data, list) else ""
        raise ValueError(f"{path}: field 'episodes': expected {{\"episodes\": [...]}}{hint}")
    parsed = [_parse(ep, path, i) for i, ep in enumerate(data["episodes"])]
    return tokenized_records(parsed, AerialVLNRecord, vocab, max_tokens)
