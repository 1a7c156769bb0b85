"""Episode metrics of the OpenFly and AerialVLN protocols (DESIGN.md §3, FORMATS.md).

Single-episode, jittable functions over padded arrays; batch with ``jax.vmap``.

Conventions shared by both protocols:

* ``positions`` [T+1, 3]: row 0 is the start, row i the position after action i;
  rows past ``num_steps`` are padding and never read (they may hold anything,
  NaN included).
* The *visited* positions are rows 1..num_steps, plus the final row
  ``num_steps`` itself; with ``num_steps = 0`` the only visited position is the
  start. Oracle success is therefore never below success.
* Two SPLs, both with ℓ = ‖goal − start‖₃ and p = Σᵢ ‖pᵢ − pᵢ₋₁‖₃ for both
  protocols (AerialVLN's own code reports no SPL): ``spl`` = S · ℓ / (1e-3 + p),
  OpenFly's formula, unclipped (it can exceed 1, see :func:`episode_metrics`), and
  ``spl_clipped`` = S · ℓ / max(p, ℓ), the standard SPL of Anderson et al. (2018).

openfly:   NE = ‖p_final − goal‖₃; success NE < r (strict); oracle: any visited
           position at 3-D distance < r.
aerialvln: NE = ‖(p_final − goal)_xy‖₂; success NE ≤ r; oracle: any visited
           position at x/y distance ≤ r; nDTW = exp(−DTW(path, ref) / (|ref|·r)) with
           DTW over 3-D Euclidean costs of the path rows 0..num_steps against the
           reference rows 0..reference_len−1; SDTW = success × nDTW.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

PROTOCOLS = ("openfly", "aerialvln")
SPL_LENGTH_EPS = 1e-3  # OpenFly initialises the summed path length with 1e-3


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: unknown metric protocol {protocol!r}; "
                         f"expected one of {PROTOCOLS}")


def dtw(path: jnp.ndarray, path_len: jnp.ndarray, ref: jnp.ndarray,
        ref_len: jnp.ndarray) -> jnp.ndarray:
    """Dynamic-time-warping distance of two padded 3-D polylines.

    path [P, 3] with ``path_len`` valid rows, ref [R, 3] with ``ref_len`` valid
    rows (both clipped to at least 1). Cost = Euclidean distance; steps (1,0),
    (0,1), (1,1). Equals the plain O(P·R) recursion on the valid prefixes.

    One ``lax.scan`` over path rows. Within a row, D[i, j] = c[j] +
    min(a[j], D[i, j−1]) with a[j] = min(D[i−1, j], D[i−1, j−1]) unrolls to
    D[i, j] = S[j] + cummin_k≤j(a[k] + c[k] − S[k]) with S the prefix sum of c,
    so each row is a parallel cumulative minimum instead of a sequential loop.
    Padded path rows leave the carried row unchanged; padded reference columns
    only influence columns to their right, which are never read.
    """
    chex.assert_shape(path, (None, 3))
    chex.assert_shape(ref, (None, 3))
    num_ref = ref.shape[0]
    path_len = jnp.clip(path_len, 1, path.shape[0])
    ref_len = jnp.clip(ref_len, 1, num_ref)
    col_valid = jnp.arange(num_ref) < ref_len
    ref = jnp.where(col_valid[:, None], ref, 0.0)
    inf = jnp.asarray(jnp.inf, path.dtype)

    def row(prev, inputs):
        i, p = inputs
        p = jnp.where(i < path_len, p, 0.0)
        cost = jnp.where(col_valid, jnp.linalg.norm(ref - p[None, :], axis=-1), 0.0)
        corner = jnp.where(i == 0, 0.0, inf)  # D[-1, -1] = 0, other borders +inf
        diag = jnp.concatenate([corner[None], prev[:-1]])
        a = jnp.minimum(prev, diag)
        s = jnp.cumsum(cost)
        cur = s + jax.lax.cummin(a + cost - s)
        return jnp.where(i < path_len, cur, prev), None

    init = jnp.full((num_ref,), inf, path.dtype)
    last, _ = jax.lax.scan(row, init, (jnp.arange(path.shape[0]), path))
    return last[ref_len - 1]


def episode_metrics(positions: jnp.ndarray, num_steps: jnp.ndarray, goal: jnp.ndarray,
                    reference: jnp.ndarray | None = None,
                    reference_len: jnp.ndarray | None = None,
                    protocol: str = "openfly",
                    success_radius: jnp.ndarray | float = 20.0) -> dict:
    """Metrics of one episode (see the module docstring for the definitions).

    positions [T+1, 3]; num_steps [] int (actions taken, clipped to [0, T]);
    goal [3]; reference [R, 3] padded with ``reference_len`` [] valid rows;
    ``protocol`` static; ``success_radius`` may be traced.
    Returns scalars "ne" (m), "success", "oracle_success", "spl", "spl_clipped" and,
    with a reference, "ndtw", "sdtw" (all but "ne" and "spl" in [0, 1]).

    SPL, as OpenFly computes it (FORMATS.md): "spl" = success × straight-line
    start–goal distance / summed step lengths, the sum starting at 1e-3, no
    clipping. It can exceed 1: when the path is shorter than the straight line
    (the success radius lets the agent stop early, up to r short of the goal) and
    when the agent barely moves (start within r of the goal: ℓ / 1e-3).
    "spl_clipped" is the standard SPL of Anderson et al. (2018), success × ℓ /
    max(p, ℓ), in [0, 1] (success when p = ℓ = 0); the two agree whenever p ≥ ℓ
    up to the 1e-3.
    """
    _check_protocol(protocol)
    chex.assert_shape(positions, (None, 3))
    chex.assert_shape(goal, (3,))
    if (reference is None) != (reference_len is None):
        raise ValueError("reference and reference_len must be given together")
    positions = jnp.asarray(positions, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    num_rows = positions.shape[0]
    n = jnp.clip(jnp.asarray(num_steps, jnp.int32), 0, num_rows - 1)
    idx = jnp.arange(num_rows)
    radius = jnp.asarray(success_radius, jnp.float32)

    dims = 3 if protocol == "openfly" else 2  # AerialVLN measures NE in x/y only
    delta = positions[:, :dims] - goal[:dims]
    dist = jnp.sqrt(jnp.sum(delta * delta, axis=-1))  # [T+1]
    ne = dist[n]
    within = dist < radius if protocol == "openfly" else dist <= radius
    visited = ((idx >= 1) & (idx <= n)) | (idx == n)
    success = within[n].astype(jnp.float32)
    oracle = jnp.any(within & visited).astype(jnp.float32)

    steps = jnp.linalg.norm(positions[1:] - positions[:-1], axis=-1)  # [T]
    walked = jnp.sum(jnp.where(idx[1:] <= n, steps, 0.0))
    shortest = jnp.linalg.norm(goal - positions[0])
    longest = jnp.maximum(walked, shortest)
    clipped = jnp.where(longest > 0, shortest / jnp.where(longest > 0, longest, 1.0), 1.0)
    out = {"ne": ne, "success": success, "oracle_success": oracle,
           "spl": success * shortest / (SPL_LENGTH_EPS + walked),
           "spl_clipped": success * clipped}
    if reference is not None:
        reference = jnp.asarray(reference, jnp.float32)
        ref_len = jnp.clip(jnp.asarray(reference_len, jnp.int32), 1, reference.shape[0])
        d = dtw(positions, n + 1, reference, ref_len)
        ndtw = jnp.exp(-d / (ref_len.astype(jnp.float32) * radius))
        out["ndtw"] = ndtw
        out["sdtw"] = success * ndtw
    return out


# keys of the aggregated report: name -> (per-episode key, scale)
_REPORT = {"ne": ("ne", 1.0), "sr": ("success", 100.0), "osr": ("oracle_success", 100.0),
           "spl": ("spl", 100.0), "spl_clipped": ("spl_clipped", 100.0),
           "ndtw": ("ndtw", 100.0), "sdtw": ("sdtw", 100.0),
           # Episode statistics the evaluation adds beside the benchmark metrics.
           "steps": ("steps", 1.0), "collisions": ("collisions", 1.0),
           # Episodes ended by STOP (the rest ran to the step cap), in percent, and blocked
           # moves right after a blocked move (rl/rollout.py, episode_stats).
           "stop_rate": ("stopped", 100.0), "repeat_collisions": ("repeat_collisions", 1.0),
           # The most blocked moves in a row, and the episodes where that run reached
           # rollout.DEADLOCK_RUN (a policy stuck against a wall), in percent.
           "longest_block_run": ("longest_block_run", 1.0),
           "deadlock_rate": ("deadlocked", 100.0),
           # An S2D policy's steps with LOC acting / its stagnation test firing, per episode
           # (rl/evaluation.py, loc_activity).
           "loc_steps": ("loc_steps", 1.0), "stagnant_steps": ("stagnant_steps", 1.0),
           # ... and its LOC steps after Δ actions without a horizontal move (turning in
           # place, climbing, pushing against a wall)
           "loc_still_steps": ("loc_still_steps", 1.0)}


def aggregate(metrics_batch: dict, mask: jnp.ndarray | None = None) -> dict:
    """Batch means: "ne" in metres; "sr", "osr", "spl", "spl_clipped", "ndtw", "sdtw" in
    percent ("spl" is OpenFly's unclipped SPL and may exceed 100, see :func:`episode_metrics`).

    metrics_batch: dict of [B] arrays from a vmapped :func:`episode_metrics`;
    mask [B] optional episode weights (e.g. the valid episodes of a padded batch).
    Jittable; returns 0-d arrays. Keys absent from the batch are skipped.
    """
    first = next(iter(metrics_batch.values()))
    w = jnp.ones(first.shape, jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32)
    total = jnp.maximum(jnp.sum(w), 1e-9)
    out = {}
    for name, (key, scale) in _REPORT.items():
        if key in metrics_batch:
            out[name] = scale * jnp.sum(w * metrics_batch[key]) / total
    return out


def summarize(metrics_batch: dict, mask=None) -> dict:
    """Host-side :func:`aggregate` as Python floats (3 decimals) plus "episodes"."""
    agg = aggregate(metrics_batch, mask)
    out = {k: round(float(np.asarray(v)), 3) for k, v in agg.items()}
    first = next(iter(metrics_batch.values()))
    count = first.shape[0] if mask is None else float(np.sum(np.asarray(mask)))
    out["episodes"] = int(count)
    return out
