"""Simulated detector and open-vocabulary grounding from the instance buffer (DESIGN.md §3).

``detect`` stands in for Oriented R-CNN: it turns the camera's instance buffer
into up to K_max landmark proposals (b_t^k, v_t^k) of paper §3.1 — a pixel box
and a semantic descriptor v = one-hot(category) ‖ one-hot(colour) of length
``interface.DESC_DIM`` — with per-object misses and label noise (traced
``NoiseParams.miss_rate`` / ``label_noise``). ``ground`` stands in for the
frozen grounding model Γ(I, L) of paper §3.2: the category–region pairs of the
visible objects that the instruction mentions, deterministic and noise-free.

Per-object statistics use segment reductions over the S object ids
(O(pixels + S) memory, no [pixels, S] array). Boxes are int32 pixel bounds
(u0, v0, u1, v1), inclusive start / exclusive end; invalid rows are all zero.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from s2d_jax import interface
from s2d_jax.configs import NoiseParams, PerceptionConfig
from s2d_jax.envs.types import Scene
from s2d_jax.interface import Grounding, Proposals

NUM_LANDMARK_CATEGORIES = interface.NUM_CATEGORIES - 1


def instance_stats(inst: jnp.ndarray, num_objects: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Pixel count ``[S]`` int32 and pixel bounding box ``[S, 4]`` int32 of every object.

    inst ``[H, W]`` int32 (−1 = ground/sky). Objects that cover no pixel get
    count 0 and box (0, 0, 0, 0).
    """
    h, w = inst.shape
    flat = inst.reshape(-1)
    seg = jnp.where((flat >= 0) & (flat < num_objects), flat, num_objects)  # S = background
    n = num_objects + 1
    pix = jnp.arange(h * w, dtype=jnp.int32)
    u, v = pix % w, pix // w
    count = jax.ops.segment_sum(jnp.ones_like(flat), seg, num_segments=n)[:num_objects]
    u0 = jax.ops.segment_min(u, seg, num_segments=n)[:num_objects]
    v0 = jax.ops.segment_min(v, seg, num_segments=n)[:num_objects]
    u1 = jax.ops.segment_max(u, seg, num_segments=n)[:num_objects] + 1
    v1 = jax.ops.segment_max(v, seg, num_segments=n)[:num_objects] + 1
    box = jnp.stack([u0, v0, u1, v1], -1)
    return count.astype(jnp.int32), jnp.where((count > 0)[:, None], box, 0).astype(jnp.int32)


def _top_by_area(eligible: jnp.ndarray, count: jnp.ndarray, k: int):
    """Indices ``[k]`` of the k largest eligible objects (ties: lower id first) and validity."""
    s = count.shape[0]
    score = jnp.where(eligible, count, -1)
    if k > s:  # fewer objects than slots: pad with never-valid entries
        score = jnp.concatenate([score, jnp.full((k - s,), -1, score.dtype)])
    _, idx = jax.lax.top_k(score, k)
    valid = jnp.take(score, idx) >= 0
    return jnp.where(valid, idx, 0).astype(jnp.int32), valid


def descriptor(category: jnp.ndarray, color: jnp.ndarray) -> jnp.ndarray:
    """Semantic descriptor ``[..., DESC_DIM]``: one-hot(category) ‖ one-hot(colour)."""
    return jnp.concatenate([jax.nn.one_hot(category, interface.NUM_CATEGORIES),
                            jax.nn.one_hot(color, interface.NUM_COLORS)], -1)


def detect_with_ids(inst: jnp.ndarray, depth: jnp.ndarray, scene: Scene, key: jax.Array,
                    noise: NoiseParams, pcfg: PerceptionConfig
                    ) -> tuple[Proposals, jnp.ndarray]:
    """Simulated landmark detector; also returns the object id ``[K]`` of each proposal.

    inst, depth ``[H, W]``; scene with S objects. Keeps landmarks (category > 0)
    with ≥ min_pixels pixels that survive a miss with probability
    ``noise.miss_rate`` each, the K_max largest first. With probability
    ``noise.label_noise`` a kept object's category is replaced by a uniformly
    drawn *other* landmark category. Ids are −1 for invalid rows (privileged:
    never give them to the policy).
    """
    chex.assert_equal_shape([inst, depth])
    del depth  # the detector is image-only; φ reads the depth inside the box later
    num_s = scene.category.shape[0]
    key_miss, key_flip, key_new = jax.random.split(key, 3)
    count, box = instance_stats(inst, num_s)
    seen = jax.random.uniform(key_miss, (num_s,)) >= noise.miss_rate
    eligible = scene.valid & (scene.category > 0) & (count >= pcfg.min_pixels) & seen
    idx, valid = _top_by_area(eligible, count, pcfg.k_max)

    cat = scene.category[idx]
    flip = jax.random.uniform(key_flip, (pcfg.k_max,)) < noise.label_noise
    shift = jax.random.randint(key_new, (pcfg.k_max,), 1, NUM_LANDMARK_CATEGORIES)
    cat = jnp.where(flip, (cat - 1 + shift) % NUM_LANDMARK_CATEGORIES + 1, cat)
    desc = descriptor(cat, scene.color[idx]) * valid[:, None]
    props = Proposals(box=jnp.where(valid[:, None], box[idx], 0), desc=desc, valid=valid)
    return props, jnp.where(valid, idx, -1)


def detect(inst: jnp.ndarray, depth: jnp.ndarray, scene: Scene, key: jax.Array,
           noise: NoiseParams, pcfg: PerceptionConfig) -> Proposals:
    """Simulated detector proposals: box ``[K, 4]`` int32, desc ``[K, DESC_DIM]``, valid ``[K]``."""
    return detect_with_ids(inst, depth, scene, key, noise, pcfg)[0]


def ground(inst: jnp.ndarray, scene: Scene, mention_mask: jnp.ndarray,
           pcfg: PerceptionConfig) -> Grounding:
    """Simulated grounding Γ(I, L) of the objects the instruction mentions.

    inst ``[H, W]``; mention_mask ``[S]`` bool. Returns the visible (≥ min_pixels)
    mentioned objects, up to M_max, largest first: category, color ``[M]``
    int32, box ``[M, 4]`` int32, valid ``[M]``.
    """
    num_s = scene.category.shape[0]
    chex.assert_shape(mention_mask, (num_s,))
    count, box = instance_stats(inst, num_s)
    eligible = scene.valid & mention_mask.astype(bool) & (count >= pcfg.min_pixels)
    idx, valid = _top_by_area(eligible, count, pcfg.m_max)
    return Grounding(category=jnp.where(valid, scene.category[idx], 0),
                     color=jnp.where(valid, scene.color[idx], 0),
                     box=jnp.where(valid[:, None], box[idx], 0), valid=valid)
