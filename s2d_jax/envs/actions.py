"""Discrete action tables of the benchmarks (DESIGN.md §3, FORMATS.md).

Each preset is a static table of body-frame moves ``[A, 4]`` =
(forward m, left m, up m, yaw change rad); action 0 is STOP in both.
The body frame is x forward, y left, z up; yaw is about world z.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

STOP = 0

_D30 = math.radians(30.0)
_D15 = math.radians(15.0)

# id: (forward, left, up, dyaw)
_OPENFLY = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],  # 0 stop
        [3.0, 0.0, 0.0, 0.0],  # 1 forward 3 m
        [0.0, 0.0, 0.0, _D30],  # 2 turn left 30°
        [0.0, 0.0, 0.0, -_D30],  # 3 turn right 30°
        [0.0, 0.0, 3.0, 0.0],  # 4 up 3 m
        [0.0, 0.0, -3.0, 0.0],  # 5 down 3 m
        [0.0, 3.0, 0.0, 0.0],  # 6 left 3 m
        [0.0, -3.0, 0.0, 0.0],  # 7 right 3 m
        [6.0, 0.0, 0.0, 0.0],  # 8 forward 6 m
        [9.0, 0.0, 0.0, 0.0],  # 9 forward 9 m
    ],
    dtype=np.float32,
)

_AERIALVLN = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],  # 0 stop
        [5.0, 0.0, 0.0, 0.0],  # 1 forward 5 m
        [0.0, 0.0, 0.0, _D15],  # 2 turn left 15°
        [0.0, 0.0, 0.0, -_D15],  # 3 turn right 15°
        [0.0, 0.0, 2.0, 0.0],  # 4 up 2 m
        [0.0, 0.0, -2.0, 0.0],  # 5 down 2 m
        [0.0, 5.0, 0.0, 0.0],  # 6 left 5 m
        [0.0, -5.0, 0.0, 0.0],  # 7 right 5 m
    ],
    dtype=np.float32,
)

ACTION_NAMES = {
    "openfly": ("stop", "forward_3", "turn_left_30", "turn_right_30", "up_3", "down_3",
                "left_3", "right_3", "forward_6", "forward_9"),
    "aerialvln": ("stop", "forward_5", "turn_left_15", "turn_right_15", "up_2", "down_2",
                  "left_5", "right_5"),
}

MAX_STEPS = {"openfly": 100, "aerialvln": 500}

_TABLES = {"openfly": _OPENFLY, "aerialvln": _AERIALVLN}


def action_table(preset: str) -> np.ndarray:
    """Static ``[A, 4]`` numpy table of (forward, left, up, dyaw) for a preset."""
    if preset not in _TABLES:
        raise ValueError(f"unknown action preset {preset!r}; expected one of {tuple(_TABLES)}")
    return _TABLES[preset]


def num_actions(preset: str) -> int:
    return int(action_table(preset).shape[0])


def check_action_id(action: int, preset: str) -> int:
    """Validate a concrete (Python) action id; raises a clear ValueError."""
    n = num_actions(preset)
    if not 0 <= int(action) < n:
        raise ValueError(f"action id {int(action)} is outside the {preset!r} preset "
                         f"(valid ids 0..{n - 1})")
    return int(action)


def motion(preset: str) -> dict:
    """Static motion constants of a preset, read off its table: ``turn`` (yaw increment,
    rad), ``vstep`` (vertical step, m), ``side`` (side step, m) and ``fwd``, the pure
    forward moves as ((distance m, action id), ...) longest first."""
    tab = action_table(preset)
    fwd = [(float(tab[a, 0]), a) for a in range(len(tab)) if tab[a, 0] > 0 and tab[a, 1] == 0]
    return dict(turn=float(abs(tab[2, 3])), vstep=float(tab[4, 2]), side=float(tab[6, 1]),
                fwd=tuple(sorted(fwd, reverse=True)))


def target_pose(pose: jnp.ndarray, action: jnp.ndarray, preset: str) -> jnp.ndarray:
    """Set-point pose ``[4]`` (x, y, z, yaw) after ``action`` from ``pose`` [4].

    Translations are expressed in the body frame at the current yaw
    (forward = (cos ψ, sin ψ), left = (−sin ψ, cos ψ)); turns change yaw only.
    Yaw is wrapped to (−π, π].
    """
    table = jnp.asarray(action_table(preset))
    move = table[action]
    yaw = pose[3]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    dx = move[0] * c - move[1] * s
    dy = move[0] * s + move[1] * c
    new_yaw = wrap_angle(yaw + move[3])
    return jnp.stack([pose[0] + dx, pose[1] + dy, pose[2] + move[2], new_yaw])


def wrap_angle(a: jnp.ndarray) -> jnp.ndarray:
    """Wrap radians to (−π, π]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


def cross2(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """z of the 2-D cross product a × b over the last axis [..., 2]: > 0 when b points to
    the left of a (world z up)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
