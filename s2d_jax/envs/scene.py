"""Procedural city scenes as padded arrays of axis-aligned boxes (DESIGN.md §3).

A city is a ``grid × grid`` array of square blocks between streets. Street
centre lines run at x = i·pitch and y = j·pitch (i, j ∈ [0, grid], pitch =
block_size + street_width); intersections are their (grid+1)² crossings.
Block (i, j) spans [i·pitch + w/2, (i+1)·pitch − w/2] in x and likewise in y
(w = street_width). Each block is cut into four quadrant lots, one beside each
of its corners; a lot holds either one landmark (anchored at the block corner,
next to the intersection) or one building (or stays empty). Every box keeps
``setback`` metres to its lot's edges, so streets are free at all altitudes
and boxes never overlap.

Object layout of a :class:`~s2d_jax.envs.types.Scene` (S = num_objects):
rows [0, L) are landmarks (category 1..12, colour 0..7), rows [L, L + B) are
buildings (category 0, colour ≥ NUM_LANDMARK_COLORS, some invalid = empty
lots), the rest is padding. Invalid rows (empty lots, padding) have half 0 and a
finite centre far below the ground, so no ray or segment ever reaches them.
Distractors: a fraction of the landmarks copy the category of another landmark
in another colour or its colour in another category. With ``duplicates`` = k > 0
(``TaskConfig.duplicate_landmarks``, off by default) the last k distractors copy both the
category and the colour of their source landmark instead: the city then holds the same
"<colour> <category>" more than once, and an instruction has to say which one is meant
(``envs/routes.py``: "the next <colour> <category>", the first one reached after the
previous clause).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax import interface
from s2d_jax.configs import SceneConfig
from s2d_jax.envs import semantics
from s2d_jax.envs.types import Scene

NUM_LANDMARK_CATEGORIES = interface.NUM_CATEGORIES - 1
PAD_CENTER = (-1.0e4, -1.0e4, -1.0e4)  # finite, far from every camera

# Per landmark category (1..12): half-extent of the short side, of the long side
# (ranges, m) and height range (m). Row 0 (building) is unused.
_LANDMARK_SHAPES = np.array(
    [
        # short_lo short_hi long_lo long_hi h_lo h_hi
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # building (unused)
        [4.0, 6.0, 4.0, 6.0, 1.5, 3.0],  # fountain: low and wide
        [2.0, 3.0, 2.0, 3.0, 25.0, 40.0],  # clock tower: tall and thin
        [0.5, 1.0, 4.0, 7.0, 10.0, 16.0],  # billboard: tall and flat
        [7.5, 9.0, 8.0, 9.0, 6.0, 10.0],  # stadium: big and low
        [2.5, 3.5, 2.5, 3.5, 20.0, 30.0],  # water tower: tall and thin
        [1.5, 2.5, 7.0, 9.0, 4.0, 7.0],  # bridge: long and low
        [7.0, 9.0, 7.0, 9.0, 0.3, 1.0],  # park: flat and low
        [1.0, 2.0, 1.0, 2.0, 4.0, 8.0],  # statue: small
        [1.0, 1.5, 1.0, 1.5, 35.0, 55.0],  # radio tower: very tall and thin
        [4.0, 6.0, 5.0, 7.0, 12.0, 20.0],  # church
        [3.5, 5.0, 3.5, 5.0, 15.0, 25.0],  # pagoda
        [1.0, 1.5, 6.0, 8.0, 18.0, 26.0],  # ferris wheel: tall, wide and thin
    ],
    dtype=np.float32,
)


def intersections(cfg: SceneConfig) -> np.ndarray:
    """Intersection coordinates ``[(grid+1)², 2]``; row i·(grid+1) + j is (i·pitch, j·pitch)."""
    n = cfg.grid + 1
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    return (np.stack([i.ravel(), j.ravel()], -1) * cfg.pitch).astype(np.float32)


def city_bounds(cfg: SceneConfig) -> np.ndarray:
    """``[2, 2]`` = [[x_min, y_min], [x_max, y_max]] of the city incl. the outer streets."""
    half_w = cfg.street_width / 2.0
    hi = cfg.grid * cfg.pitch + half_w
    return np.array([[-half_w, -half_w], [hi, hi]], dtype=np.float32)


def _lot_geometry(cfg: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lot lo corners ``[4g², 2]`` and corner bits ``[4g², 2]``.

    Lots are ordered lot = (bi·grid + bj)·4 + cx·2 + cy; cx = 0 puts the lot
    (and its block corner) on the low-x side of the block.
    """
    g, q = cfg.grid, cfg.block_size / 2.0
    bi, bj, cx, cy = (a.ravel() for a in np.meshgrid(np.arange(g), np.arange(g), [0, 1], [0, 1],
                                                     indexing="ij"))
    block_lo = np.stack([bi, bj], -1) * cfg.pitch + cfg.street_width / 2.0
    bits = np.stack([cx, cy], -1)
    return (block_lo + bits * q).astype(np.float32), bits.astype(np.float32)


def max_duplicates(cfg: SceneConfig) -> int:
    """How many distractors a city has, the most that can be exact duplicates."""
    return min(int(round(cfg.landmark_distractor_frac * cfg.num_landmarks)),
               cfg.num_landmarks - 1)


def _landmark_semantics(key: jax.Array, cfg: SceneConfig,
                        duplicates: int = 0) -> tuple[jax.Array, jax.Array]:
    """Categories and colours ``[L]``: base landmarks then distractor copies; the last
    ``duplicates`` distractors are exact (category and colour) copies of their source."""
    num_l = cfg.num_landmarks
    n_dist = max_duplicates(cfg)
    n_base = num_l - n_dist
    k_cat, k_col, k_src, k_mode, k_shift_c, k_shift_k = jax.random.split(key, 6)
    # Base landmarks cycle through permutations, so a scene shows many categories/colours.
    cat_perm = jax.random.permutation(k_cat, NUM_LANDMARK_CATEGORIES) + 1
    col_perm = jax.random.permutation(k_col, semantics.NUM_LANDMARK_COLORS)
    base = jnp.arange(n_base)
    base_cat = cat_perm[base % NUM_LANDMARK_CATEGORIES]
    base_col = col_perm[base % semantics.NUM_LANDMARK_COLORS]
    # Distractor d copies base landmark src[d]: recolour (same category, other colour)
    # or recategorise (same colour, other category); d = 0 / 1 force one of each.
    src = jax.random.randint(k_src, (n_dist,), 0, n_base)
    recolour = jax.random.bernoulli(k_mode, 0.5, (n_dist,))
    recolour = jnp.where(jnp.arange(n_dist) == 0, True, recolour)
    recolour = jnp.where(jnp.arange(n_dist) == 1, False, recolour)
    col_shift = jax.random.randint(k_shift_c, (n_dist,), 1, semantics.NUM_LANDMARK_COLORS)
    cat_shift = jax.random.randint(k_shift_k, (n_dist,), 1, NUM_LANDMARK_CATEGORIES)
    src_cat, src_col = base_cat[src], base_col[src]
    d_col = jnp.where(recolour, (src_col + col_shift) % semantics.NUM_LANDMARK_COLORS, src_col)
    d_cat = jnp.where(recolour, src_cat, (src_cat - 1 + cat_shift) % NUM_LANDMARK_CATEGORIES + 1)
    if duplicates:  # static: the default draws exactly the arrays it always drew
        exact = jnp.arange(n_dist) >= n_dist - duplicates
        d_col = jnp.where(exact, src_col, d_col)
        d_cat = jnp.where(exact, src_cat, d_cat)
    return (jnp.concatenate([base_cat, d_cat]).astype(jnp.int32),
            jnp.concatenate([base_col, d_col]).astype(jnp.int32))


def generate_scene(key: jax.Array, cfg: SceneConfig, duplicates: int = 0) -> Scene:
    """A procedural city from ``key`` (pure, jittable, vmappable over keys); ``duplicates``
    (static, ≤ :func:`max_duplicates`) landmarks repeat another's category and colour.

    Returns a Scene with center/half ``[S, 3]``, category/color ``[S]`` int32,
    valid ``[S]`` bool, S = cfg.num_objects; layout in the module docstring.
    """
    num_l, lots = cfg.num_landmarks, 4 * cfg.grid**2
    num_b = min(cfg.num_objects - num_l, lots - num_l)
    num_pad = cfg.num_objects - num_l - num_b
    q, sb = cfg.block_size / 2.0, cfg.setback
    half_max = q / 2.0 - sb  # the largest half-extent that fits a lot
    lot_lo, lot_bits = (jnp.asarray(a) for a in _lot_geometry(cfg))
    k_lot, k_sem, k_lsize, k_lswap, k_bsize, k_bpos, k_bh, k_bcol, k_empty = (
        jax.random.split(key, 9))

    lot = jax.random.permutation(k_lot, lots)  # landmarks get the first L lots
    # --- landmarks: category-dependent size, anchored at the block corner of their lot
    cat, col = _landmark_semantics(k_sem, cfg, duplicates)
    shape = jnp.asarray(_LANDMARK_SHAPES)[cat]  # [L, 6]
    u = jax.random.uniform(k_lsize, (num_l, 3))
    short = shape[:, 0] + u[:, 0] * (shape[:, 1] - shape[:, 0])
    long_ = shape[:, 2] + u[:, 1] * (shape[:, 3] - shape[:, 2])
    height = shape[:, 4] + u[:, 2] * (shape[:, 5] - shape[:, 4])
    height = jnp.minimum(height, max(cfg.max_building_height, 1.0))
    swap = jax.random.bernoulli(k_lswap, 0.5, (num_l,))
    hxy = jnp.where(swap[:, None], jnp.stack([long_, short], -1), jnp.stack([short, long_], -1))
    hxy = jnp.minimum(hxy, half_max)
    l_lo, l_bits = lot_lo[lot[:num_l]], lot_bits[lot[:num_l]]
    # cx = 0: the block corner is the lot's low edge; cx = 1: its high edge.
    l_xy = jnp.where(l_bits > 0.5, l_lo + q - sb - hxy, l_lo + sb + hxy)
    l_center = jnp.concatenate([l_xy, height[:, None] / 2.0], -1)
    l_half = jnp.concatenate([hxy, height[:, None] / 2.0], -1)

    # --- buildings: one per remaining lot, random footprint and position inside it
    b_lo = lot_lo[lot[num_l:num_l + num_b]]
    b_hxy = jax.random.uniform(k_bsize, (num_b, 2), minval=0.5 * half_max, maxval=half_max)
    slack = q - 2.0 * (sb + b_hxy)  # free room of the footprint inside the lot
    b_xy = b_lo + sb + b_hxy + jax.random.uniform(k_bpos, (num_b, 2)) * slack
    b_h = jax.random.uniform(k_bh, (num_b,), minval=cfg.min_building_height,
                             maxval=cfg.max_building_height)
    b_center = jnp.concatenate([b_xy, b_h[:, None] / 2.0], -1)
    b_half = jnp.concatenate([b_hxy, b_h[:, None] / 2.0], -1)
    b_col = jax.random.randint(k_bcol, (num_b,), semantics.NUM_LANDMARK_COLORS,
                               interface.NUM_COLORS)
    b_valid = ~jax.random.bernoulli(k_empty, cfg.empty_lot_frac, (num_b,))
    # Empty lots become padding rows: zero size, far below the ground.
    b_center = jnp.where(b_valid[:, None], b_center, jnp.asarray(PAD_CENTER))
    b_half = jnp.where(b_valid[:, None], b_half, 0.0)

    return Scene(
        center=jnp.concatenate([l_center, b_center,
                                jnp.broadcast_to(jnp.asarray(PAD_CENTER), (num_pad, 3))]),
        half=jnp.concatenate([l_half, b_half, jnp.zeros((num_pad, 3))]),
        category=jnp.concatenate([cat, jnp.zeros((num_b + num_pad,), jnp.int32)]),
        color=jnp.concatenate([col, b_col.astype(jnp.int32), jnp.zeros((num_pad,), jnp.int32)]),
        valid=jnp.concatenate([jnp.ones((num_l,), bool), b_valid, jnp.zeros((num_pad,), bool)]),
    )


def landmark_corner(scene: Scene, cfg: SceneConfig) -> jnp.ndarray:
    """Grid indices (i, j) ``[S, 2]`` int32 of the intersection each landmark is beside.

    A landmark lies in the lot of its block corner, i.e. strictly on the
    intersection's side of the block centre lines, so rounding centre/pitch
    recovers the intersection. −1 for buildings and padding.
    """
    ij = jnp.round(scene.center[:, :2] / cfg.pitch).astype(jnp.int32)
    ij = jnp.clip(ij, 0, cfg.grid)
    is_lm = scene.valid & (scene.category > 0)
    return jnp.where(is_lm[:, None], ij, -1)


def same_pair(scene: Scene) -> jnp.ndarray:
    """``[S, S]`` bool: both rows are valid landmarks of the same (category, colour)."""
    is_lm = scene.valid & (scene.category > 0)
    return ((scene.category[:, None] == scene.category[None, :])
            & (scene.color[:, None] == scene.color[None, :]) & is_lm[None, :] & is_lm[:, None])


def unique_landmark_mask(scene: Scene) -> jnp.ndarray:
    """``[S]`` bool: valid landmarks whose (category, colour) pair no other landmark shares."""
    is_lm = scene.valid & (scene.category > 0)
    same = ((scene.category[:, None] == scene.category[None, :])
            & (scene.color[:, None] == scene.color[None, :]) & is_lm[None, :])
    return is_lm & (jnp.sum(same, axis=1) == 1)


def _box_bounds(scene: Scene, margin) -> tuple[jnp.ndarray, jnp.ndarray]:
    return scene.center - scene.half - margin, scene.center + scene.half + margin


def segment_blocked(scene: Scene, p0: jnp.ndarray, p1: jnp.ndarray, margin=0.0) -> jnp.ndarray:
    """Does the segment p0 → p1 (``[3]`` each) cross a valid box inflated by ``margin``?

    Slab method over all S boxes, O(S); touching an inflated face counts as
    blocked. The ground plane is not a box. Returns a bool scalar.
    """
    lo, hi = _box_bounds(scene, margin)  # [S, 3]
    d = p1 - p0
    flat = jnp.abs(d) < 1e-9
    safe = jnp.where(flat, 1.0, d)
    t1, t2 = (lo - p0) / safe, (hi - p0) / safe
    inside = (p0 >= lo) & (p0 <= hi)
    t_near = jnp.where(flat, -jnp.inf, jnp.minimum(t1, t2))
    t_far = jnp.where(flat, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    t_in = jnp.maximum(jnp.max(t_near, axis=-1), 0.0)
    t_out = jnp.minimum(jnp.min(t_far, axis=-1), 1.0)
    return jnp.any(scene.valid & (t_in <= t_out))


def point_in_boxes(scene: Scene, p: jnp.ndarray, margin=0.0) -> jnp.ndarray:
    """Is the point ``p`` [3] inside (or on) any valid box inflated by ``margin``? bool scalar."""
    lo, hi = _box_bounds(scene, margin)
    return jnp.any(scene.valid & jnp.all((p >= lo) & (p <= hi), axis=-1))
