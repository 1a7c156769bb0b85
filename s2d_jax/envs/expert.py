"""The route-following expert and the scripted baselines (pure JAX, vmappable).

The expert reads the true pose and the episode's reference polyline (privileged, as a
simulator-side oracle may) and flies the reference leg by leg with the preset's own
actions: it is the behaviour-cloning teacher and the "expert" baseline row. The scripted
baselines ('random', 'stop', 'forward') ignore everything but a key. ``rl.rollout`` wraps
both as batched agents; this module is their only definition.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from s2d_jax.envs import actions
from s2d_jax.envs.types import Episode

SCRIPTED_BASELINES = ("random", "stop", "forward")


@struct.dataclass
class ExpertCarry:
    """The expert's progress along the reference."""

    idx: jnp.ndarray  # [] int32 reference row of the corner being flown to
    prev: jnp.ndarray  # [] int32 reference row of the corner left behind


def _corners(ref, ref_len):
    """[R] bool: rows where the polyline changes direction, plus the last valid row."""
    r = jnp.arange(ref.shape[0])
    d_in = ref - jnp.roll(ref, 1, 0)
    d_out = jnp.roll(ref, -1, 0) - ref
    unit = lambda d: d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-6)
    bend = jnp.sum(unit(d_in) * unit(d_out), -1) < 0.999
    return ((r >= 1) & (r < ref_len - 1) & bend) | (r == ref_len - 1)


def _next_corner(corner, idx, ref_len):
    later = corner & (jnp.arange(corner.shape[0]) > idx)
    return jnp.where(jnp.any(later), jnp.argmax(later), ref_len - 1).astype(jnp.int32)


def expert_init(episode: Episode) -> ExpertCarry:
    """Carry at the start pose: heading for the first corner of the reference."""
    corner = _corners(episode.reference, episode.reference_len)
    return ExpertCarry(_next_corner(corner, 0, episode.reference_len), jnp.zeros((), jnp.int32))


def _leg(pose, ref, idx, prev, mo):
    """Along-leg remaining distance, leg heading, vertical error and arrival of leg prev→idx."""
    tgt, src = ref[idx], ref[prev]
    leg = tgt[:2] - src[:2]
    lh = jnp.linalg.norm(leg)
    unit = leg / jnp.maximum(lh, 1e-6)
    along = jnp.sum((tgt[:2] - pose[:2]) * unit)
    offset = actions.cross2(unit, pose[:2] - tgt[:2])  # > 0: left of the leg line
    dz = tgt[2] - pose[2]
    flat = lh < 1e-3  # vertical leg
    arrived = (jnp.abs(dz) <= 0.5 * mo["vstep"] + 1e-3) & (
        flat | (along <= 0.5 * mo["fwd"][-1][0] + 1e-3))
    return along, jnp.arctan2(unit[1], unit[0]), dz, flat, arrived, offset


def expert_step(carry: ExpertCarry, pose: jnp.ndarray, episode: Episode,
                preset: str) -> tuple[ExpertCarry, jnp.ndarray]:
    """Next expert action from the TRUE pose [4] (x, y, z, yaw).

    Legs of the reference (between direction changes) are flown one at a time:
    match the target altitude (up/down) first, then turn toward the leg heading
    when the yaw error exceeds half a turn increment, side-step back onto the leg
    line if off it by more than half a side step + 0.5 m, else fly the largest
    forward step that does not pass the corner by more than half the smallest
    step; STOP once the final row is reached (≤ half a step along the leg and
    ≤ half a vertical step in z).
    """
    mo = actions.motion(preset)
    ref, n = episode.reference, episode.reference_len
    corner = _corners(ref, n)

    def cond(c):
        return (c.idx < n - 1) & _leg(pose, ref, c.idx, c.prev, mo)[4]

    carry = jax.lax.while_loop(cond, lambda c: ExpertCarry(_next_corner(corner, c.idx, n), c.idx),
                               carry)
    along, heading, dz, flat, arrived, offset = _leg(pose, ref, carry.idx, carry.prev, mo)
    err = actions.wrap_angle(heading - pose[3])
    fwd = jnp.asarray(mo["fwd"][-1][1], jnp.int32)
    for dist, a in reversed(mo["fwd"][:-1]):
        fwd = jnp.where(dist <= along + 0.5 * mo["fwd"][-1][0] + 1e-3, a, fwd)
    # Side-steps only re-centre a pose that drifted off the leg line (non-kinematic
    # dynamics); kinematic corners leave at most half a forward step, below this bound.
    drift = jnp.abs(offset) > 0.5 * mo["side"] + 0.5
    act = jnp.where(drift, jnp.where(offset > 0, 7, 6), fwd)
    act = jnp.where(jnp.abs(err) > 0.5 * mo["turn"] + 1e-3, jnp.where(err > 0, 2, 3), act)
    act = jnp.where(jnp.abs(dz) > 0.5 * mo["vstep"] + 1e-3, jnp.where(dz > 0, 4, 5), act)
    act = jnp.where((carry.idx >= n - 1) & arrived, actions.STOP, act)
    return carry, act.astype(jnp.int32)


def baseline_action_fn(name: str, preset: str):
    """``(key, t) -> action`` of a baseline: 'random' (uniform over all actions),
    'stop' (stops at the start) or 'forward' (the smallest forward step, never stops)."""
    n, shortest = actions.num_actions(preset), actions.motion(preset)["fwd"][-1][1]
    fns = {"random": lambda key, t: jax.random.randint(key, (), 0, n),
           "stop": lambda key, t: jnp.asarray(actions.STOP, jnp.int32),
           "forward": lambda key, t: jnp.asarray(shortest, jnp.int32)}
    if name not in fns:
        raise ValueError(f"baseline: unknown baseline {name!r}; expected one of "
                         f"{SCRIPTED_BASELINES}")
    return fns[name]

