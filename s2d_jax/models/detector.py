"""Learned landmark detector and instruction-grounding head (paper §3.1-3.2, in miniature).

Stand-ins for Oriented R-CNN and Grounding DINO, trained from scratch on the renderer's
labels (``s2d_jax.rl.detect``) and run on the pixels alone: nothing here reads instance
ids or scene labels, so the detector's misses and confusions reach the policy.

Detector (anchor-free, CenterNet style). A small CNN maps rgb [H, W, 3] to heads on the
stride-4 grid [h, w] = [H/4, W/4] (4×4, 8×8 and 16×16 cells for the smoke, quick and
full views):

* heat [h, w, 2]: logits that a cell holds the centre of an object of class c, c = 0 a
  plain building, c = 1 a landmark (per-class channels, so a landmark in front of a
  building is not suppressed by the building's peak);
* box [h, w, 2, 4]: the box edges (u0, v0, u1, v1) per class, as signed offsets from the
  cell centre in cells (FCOS-like edges; a 2-pixel object need not contain the centre);
* cat [h, w, 12]: logits of the landmark categories 1..12 (a building's is 0 by class);
* col [h, w, 2, 11]: colour logits per class; feat [h, w, F]: features for grounding.

Post-processing (:func:`decode`, jittable, fixed shapes): per-class 3×3 max-pool peaks,
top-K over the peaks, a score threshold; boxes rounded to int32 pixel bounds (inclusive
start / exclusive end, at least one pixel, inside the image). Proposals follow the
oracle's (``envs.perception.detect``) interface and meaning:

* with ``landmarks_only`` (the default) only landmark-channel peaks enter the K_max
  proposals: the paper's detector extracts *landmark* proposals (§3.1) and the oracle
  gives landmarks only, so the policy's φ and η see the same kind of rows; buildings are
  still a trained class — the building channel absorbs building evidence that a
  landmark-only detector would turn into false landmark peaks. Without it, both classes
  compete for the K_max rows and the descriptor's category 0 says "plain building";
* desc = one-hot(argmax category) ‖ one-hot(argmax colour), not the probabilities: the
  same support as the oracle's descriptor (the policy trained with the oracle sees
  in-distribution rows), and a detector confusion then acts exactly as the oracle's
  traced label noise does.

Grounding head (Grounding DINO in miniature). Instruction tokens are embedded and a
width-3 convolution turns each position into a phrase feature (a category word sees its
colour word); each proposal's query — its cell feature and its category and colour
probabilities — cross-attends over the phrase features, and its grounding logit is the
largest query–phrase similarity (Grounding DINO's region–token alignment score). Γ is
the top M_max landmark proposals by that score above ``grounding_threshold``.
"""

from __future__ import annotations

import math
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from s2d_jax import interface
from s2d_jax.configs import DetectConfig, PerceptionConfig
from s2d_jax.interface import Grounding, Proposals
from s2d_jax.models.encoders import FewQueryAttention

STRIDE = 4  # output stride of the heads
NUM_CLASSES = 2  # heat channels: 0 plain building, 1 landmark
BUILDING, LANDMARK = 0, 1
NUM_LM = interface.NUM_CATEGORIES - 1  # landmark categories 1..12
GROUND_HEADS = 4
_PRIOR = -math.log((1 - 0.1) / 0.1)  # heat bias: p = 0.1 at init (CenterNet)


@struct.dataclass
class DetectorOutput:
    """Raw heads of one view on the [h, w] = [H/4, W/4] grid (see the module docstring).

    heat [h, w, 2] logits; box [h, w, 2, 4] edge offsets in cells; cat [h, w, 12] logits;
    col [h, w, 2, 11] logits; feat [h, w, F].
    """

    heat: jnp.ndarray
    box: jnp.ndarray
    cat: jnp.ndarray
    col: jnp.ndarray
    feat: jnp.ndarray


@struct.dataclass
class Detections:
    """Decoded detections of one view: the K proposals and what the grounding head needs.

    proposals (box [K, 4] int32, desc [K, DESC_DIM], valid [K]); score [K] heat score;
    cls [K] int32 heat channel; category, color [K] int32 (argmax); query [K, Q] the
    grounding head's proposal input (cell feature ‖ category probs ‖ colour probs).
    """

    proposals: Proposals
    score: jnp.ndarray
    cls: jnp.ndarray
    category: jnp.ndarray
    color: jnp.ndarray
    query: jnp.ndarray


class DetectorNet(nn.Module):
    """rgb [..., H, W, 3] in [0, 1] (H, W multiples of 4) -> DetectorOutput on [H/4, W/4]."""

    width: int

    @nn.compact
    def __call__(self, rgb) -> DetectorOutput:
        w = self.width
        x = rgb * 2.0 - 1.0
        c0 = nn.relu(nn.Conv(w, (3, 3), name="conv0")(x))
        c1 = nn.relu(nn.Conv(2 * w, (3, 3), strides=2, name="conv1")(c0))
        c2 = nn.relu(nn.Conv(4 * w, (3, 3), strides=2, name="conv2")(c1))
        # Each cell also sees its own 4×4 full-resolution pixels: the edges of objects a
        # few pixels wide are lost after two stride-2 layers.
        fine = nn.relu(nn.Conv(2 * w, (STRIDE, STRIDE), strides=STRIDE, padding="VALID",
                               name="fine")(c0))
        # Cell coordinates (CoordConv): the row says how far below the horizon a cell is,
        # a distance cue that tells a near small object from a far large one.
        gh, gw = c2.shape[-3:-1]
        yy, xx = jnp.meshgrid(jnp.linspace(-1, 1, gh), jnp.linspace(-1, 1, gw), indexing="ij")
        coords = jnp.broadcast_to(jnp.stack([yy, xx], -1), (*c2.shape[:-1], 2))
        f = nn.relu(nn.Conv(4 * w, (1, 1), name="fuse")(jnp.concatenate([c2, fine, coords], -1)))
        f = f + nn.relu(nn.Conv(4 * w, (3, 3), kernel_dilation=2, name="neck1")(f))  # context
        lead = f.shape[:-1]
        heat = nn.Conv(NUM_CLASSES, (1, 1), bias_init=nn.initializers.constant(_PRIOR),
                       name="heat")(f)
        box = nn.Conv(NUM_CLASSES * 4, (1, 1), name="box")(f).reshape(*lead, NUM_CLASSES, 4)
        # A landmark's category is mostly its 3-D shape: the head also reads the landmark
        # box it predicts at the cell (aspect and size), without steering the box head.
        shape = jnp.concatenate([f, jax.lax.stop_gradient(box[..., LANDMARK, :]), coords], -1)
        cat = nn.Conv(NUM_LM, (1, 1), name="cat")(
            nn.relu(nn.Conv(4 * w, (1, 1), name="cat_hidden")(shape)))
        col = nn.Conv(NUM_CLASSES * interface.NUM_COLORS, (1, 1), name="col")(f)
        return DetectorOutput(heat=heat, box=box, cat=cat,
                              col=col.reshape(*lead, NUM_CLASSES, interface.NUM_COLORS),
                              feat=f)


class GroundingHead(nn.Module):
    """Grounding logits [K] of proposals query [K, Q] against tokens [N], mask [N]."""

    vocab_size: int
    d: int

    @nn.compact
    def __call__(self, query, tokens, token_mask):
        m = token_mask.astype(jnp.float32)[:, None]
        e = nn.Embed(self.vocab_size, self.d, name="embed")(tokens) * m
        t = nn.LayerNorm(name="ln_t")(nn.gelu(nn.Conv(self.d, (3,), name="phrase")(e)))
        z = nn.LayerNorm(name="ln_q")(nn.Dense(self.d, name="query")(query))
        h = nn.LayerNorm(name="ln_h")(z + FewQueryAttention(GROUND_HEADS, name="cross")(
            z, t, token_mask))
        sim = (nn.Dense(self.d, name="w_a")(h) @ nn.Dense(self.d, name="w_b")(t).T
               / math.sqrt(self.d))  # [K, N] region-phrase alignment
        best = jnp.max(jnp.where(token_mask[None, :], sim, -jnp.inf), axis=-1)
        bias = self.param("bias", nn.initializers.constant(-2.0), ())
        return jnp.where(jnp.any(token_mask), best, -1e4) + bias


@struct.dataclass
class DetectorParams:
    """Detector (``det``) and grounding-head (``ground``) parameters; sizes static."""

    det: Any
    ground: Any
    width: int = struct.field(pytree_node=False)
    d_ground: int = struct.field(pytree_node=False)
    vocab_size: int = struct.field(pytree_node=False)


def query_dim(width: int) -> int:
    """Length Q of a proposal's grounding query: feature (4·width) ‖ 12 cat ‖ 11 colour."""
    return 4 * width + NUM_LM + interface.NUM_COLORS


def check_image_hw(image_hw: tuple[int, int]) -> None:
    h, w = image_hw
    if h < STRIDE or w < STRIDE or h % STRIDE or w % STRIDE:
        raise ValueError(f"detector: image size {h}x{w} must be positive multiples of the "
                         f"head stride {STRIDE} (camera.width/height)")


def init_detector(key, cfg: DetectConfig, vocab_size: int, image_hw: tuple[int, int],
                  num_tokens: int) -> DetectorParams:
    """Fresh parameters for views [H, W, 3] and instructions of ``num_tokens`` tokens."""
    check_image_hw(image_hw)
    if vocab_size < 2:
        raise ValueError(f"detector: vocab_size must be >= 2, got {vocab_size}")
    shell = DetectorParams(None, None, cfg.width, cfg.d_ground, vocab_size)
    # flax draws each parameter from fold_in(key, its name); under the threefry PRNG every
    # draw is a hash circuit of its own for XLA to compile (about 10 s on 2 CPU cores here),
    # an RngBitGenerator ("rbg") key is one instruction. The draw stays a function of key.
    seed = jax.random.randint(key, (), 0, jnp.iinfo(jnp.int32).max)
    k_d, k_g = jax.random.split(jax.random.key(seed, impl="rbg"))
    det = jax.jit(DetectorNet(cfg.width).init)(k_d, jnp.zeros((*image_hw, 3)))
    ground = jax.jit(GroundingHead(vocab_size, cfg.d_ground).init)(
        k_g, jnp.zeros((2, query_dim(cfg.width))), jnp.zeros((num_tokens,), jnp.int32),
        jnp.ones((num_tokens,), bool))
    return shell.replace(det=det, ground=ground)


def apply_detector(params: DetectorParams, rgb) -> DetectorOutput:
    """Heads of rgb [..., H, W, 3] (a batch runs as one convolution)."""
    return DetectorNet(params.width).apply(params.det, rgb)


def ground_logits(params: DetectorParams, query, tokens, token_mask) -> jnp.ndarray:
    """Grounding logits [K] of queries [K, Q] for one instruction tokens/mask [N]."""
    chex.assert_rank([query, tokens, token_mask], [2, 1, 1])
    return GroundingHead(params.vocab_size, params.d_ground).apply(
        params.ground, query, tokens, token_mask)


def cell_query(out: DetectorOutput, cell, cls) -> jnp.ndarray:
    """Grounding queries [K, Q] at flat cells [K] (row-major over [h, w]) of classes [K]."""
    flat = lambda x: x.reshape(-1, *x.shape[2:])[cell]
    col = jnp.take_along_axis(flat(out.col), cls[:, None, None], axis=1)[:, 0]
    return jnp.concatenate([flat(out.feat), jax.nn.softmax(flat(out.cat)),
                            jax.nn.softmax(col)], -1)


def _pixel_box(edges, cell, grid_w: int, image_hw: tuple[int, int]) -> jnp.ndarray:
    """int32 (u0, v0, u1, v1) [K, 4] from edge offsets [K, 4] (cells) at flat cells [K]."""
    h, w = image_hw
    cx = (cell % grid_w + 0.5) * STRIDE
    cy = (cell // grid_w + 0.5) * STRIDE
    e = edges * STRIDE + jnp.stack([cx, cy, cx, cy], -1)
    r = jnp.round(e).astype(jnp.int32)
    u0, v0 = jnp.clip(r[:, 0], 0, w - 1), jnp.clip(r[:, 1], 0, h - 1)
    u1, v1 = jnp.clip(r[:, 2], u0 + 1, w), jnp.clip(r[:, 3], v0 + 1, h)
    return jnp.stack([u0, v0, u1, v1], -1)


def decode(out: DetectorOutput, image_hw: tuple[int, int], k: int, score_threshold,
           landmarks_only: bool = True) -> Detections:
    """Top-k detections of one view's heads (pure, jittable; ``score_threshold`` may be traced).

    A peak is a cell whose heat score σ(heat) equals the 3×3 max of its class channel
    (max-pool NMS); the k best peaks over the channels in use (landmark only, or both)
    are kept, valid where their score ≥ ``score_threshold``. Rows come in descending
    score; invalid rows are all zero (box, desc), as the oracle's are.
    """
    gh, gw = out.heat.shape[:2]
    chex.assert_shape(out.box, (gh, gw, NUM_CLASSES, 4))
    p = jax.nn.sigmoid(out.heat)
    pooled = jax.lax.reduce_window(p, -jnp.inf, jax.lax.max, (3, 3, 1), (1, 1, 1), "SAME")
    peak = jnp.where(p >= pooled, p, 0.0)
    if landmarks_only:
        peak = peak.at[..., BUILDING].set(0.0)
    flat = peak.reshape(-1)  # index = cell · 2 + class
    if k > flat.shape[0]:
        flat = jnp.concatenate([flat, jnp.zeros((k - flat.shape[0],), flat.dtype)])
    score, idx = jax.lax.top_k(flat, k)
    valid = (score >= score_threshold) & (score > 0.0)
    cell = jnp.minimum(idx // NUM_CLASSES, gh * gw - 1)
    cls = (idx % NUM_CLASSES).astype(jnp.int32)
    edges = jnp.take_along_axis(out.box.reshape(gh * gw, NUM_CLASSES, 4)[cell],
                                cls[:, None, None], axis=1)[:, 0]
    box = _pixel_box(edges, cell, gw, image_hw)
    query = cell_query(out, cell, cls)
    lm_cat = 1 + jnp.argmax(out.cat.reshape(gh * gw, NUM_LM)[cell], -1)
    category = jnp.where(cls == LANDMARK, lm_cat, interface.BUILDING)
    color = jnp.argmax(query[:, -interface.NUM_COLORS:], -1)
    category, color = (jnp.where(valid, x, 0).astype(jnp.int32) for x in (category, color))
    desc = jnp.concatenate([jax.nn.one_hot(category, interface.NUM_CATEGORIES),
                            jax.nn.one_hot(color, interface.NUM_COLORS)], -1)
    props = Proposals(box=jnp.where(valid[:, None], box, 0), desc=desc * valid[:, None],
                      valid=valid)
    return Detections(proposals=props, score=jnp.where(valid, score, 0.0), cls=cls,
                      category=category, color=color, query=query)


def select_grounding(det: Detections, logits, m: int, grounding_threshold) -> Grounding:
    """Γ: the top m landmark detections by grounding probability σ(logits [K]) ≥ threshold.

    Rows in descending grounding score; invalid rows all zero (as the oracle's).
    """
    prob = jax.nn.sigmoid(logits)
    ok = det.proposals.valid & (det.cls == LANDMARK) & (prob >= grounding_threshold)
    score = jnp.where(ok, prob, -1.0)
    if m > score.shape[0]:
        score = jnp.concatenate([score, jnp.full((m - score.shape[0],), -1.0)])
    top, idx = jax.lax.top_k(score, m)
    valid = top >= 0.0
    idx = jnp.minimum(idx, det.cls.shape[0] - 1)
    pick = lambda x: jnp.where(valid.reshape((m,) + (1,) * (x.ndim - 1)), x[idx], 0)
    return Grounding(category=pick(det.category), color=pick(det.color),
                     box=pick(det.proposals.box), valid=valid)


def detect_view(params: DetectorParams, rgb, cfg: DetectConfig, k: int) -> Detections:
    """The detector half of :func:`perceive`: the k decoded detections of rgb [H, W, 3]."""
    chex.assert_rank(rgb, 3)
    out = apply_detector(params, rgb)
    return decode(out, rgb.shape[:2], k, cfg.score_threshold, cfg.landmarks_only)


def ground_view(params: DetectorParams, det: Detections, tokens, token_mask,
                cfg: DetectConfig, m: int) -> Grounding:
    """The grounding half of :func:`perceive`: Γ [m] of ``det`` for tokens/mask [N]."""
    logits = ground_logits(params, det.query, tokens, token_mask)
    return select_grounding(det, logits, m, cfg.grounding_threshold)


def perceive(params: DetectorParams, rgb, tokens, token_mask, cfg: DetectConfig,
             pcfg: PerceptionConfig) -> tuple[Proposals, Grounding]:
    """Learned perception of one view: (Proposals [K_max], Grounding [M_max]).

    rgb [H, W, 3] in [0, 1]; tokens [N] int32 and token_mask [N] the instruction. Same
    pytrees, shapes and dtypes as ``envs.perception.detect`` / ``ground``; pure, jittable
    and vmappable; reads pixels and tokens only.
    """
    chex.assert_rank([rgb, tokens, token_mask], [3, 1, 1])
    det = detect_view(params, rgb, cfg, pcfg.k_max)
    return det.proposals, ground_view(params, det, tokens, token_mask, cfg, pcfg.m_max)
