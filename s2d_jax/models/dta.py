"""Relevance-aware dynamic temporal aggregation with sparse key-frame grounding (paper §3.3).

* α_{t,τ} = softmax_τ((W_q^hist ē)ᵀ W_h h_τ / √d_h) over the valid history B_t;
* h̃_t = LN(h_t + Σ_τ α_{t,τ} W_v h_τ) (ablation ``dta=False``: ``history_agg="mean"``, the
  uniform mean instead of α, or ``"none"``, no history term);
* B_t, the retained history: the paper weights the full history buffer; this buffer holds H
  frames, either the last H (``retention="recent"``, a ring) or, once full, the H frames of
  the whole episode with the highest relevance logit (``retention="relevance"``: a new frame
  replaces the lowest-scoring one if it scores at least as high), optionally beside the
  newest R frames (``recent=R``: the last R, and the H − R older frames of highest logit).
  The query W_q ē depends on the instruction only, so a frame's logit is fixed for the
  episode, and "relevance" keeps exactly the top-H frames of the full history: its key
  frames I_t are those of the full buffer, and its α is the full softmax without the tail
  ranked below H (a simplification documented in ModelConfig.history_retention);
* I_t = TopK(α, min(K_r, |B_t|)), near-ties going to the newer frame; the cached grounding
  tuples Z_τ of those frames are serialised by ``build_prompt`` (its own structured
  vocabulary below) and m_t = LMEnc(p^rag): a small transformer over the prompt tokens,
  pooled and projected to d_h (``encoders.TextEncoder`` with ``out_dim=d_h``, module name
  ``lmenc``).

The grounding model is deterministic, so Γ(I_τ, L) and φ(b, D_τ) are evaluated when
frame τ is observed and cached in the history buffer (``push_history``); applying them to
the selected key frames later gives the same tuples without storing H images.
"""

from __future__ import annotations

import json
import math
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from s2d_jax.interface import CATEGORIES, COLORS
from s2d_jax.models.encoders import TextEncoder, masked_softmax
from s2d_jax.models.topology import relative_body

# ----------------------------------------------------------------------------- prompt vocabulary
# Structured vocabulary of the prompt (its own, independent of the instruction tokenizer).
PAD, BOS, EOS, FRAME = 0, 1, 2, 3
MAX_AGE = 64  # ages t − τ ≥ MAX_AGE share the last token
POS_EDGES = (-40.0, -20.0, -10.0, -4.0, 4.0, 10.0, 20.0, 40.0)  # m, dx / dy bins (9)
POS_REP = (-50.0, -30.0, -15.0, -7.0, 0.0, 7.0, 15.0, 30.0, 50.0)  # rendered values
DZ_EDGES = (-10.0, -3.0, 3.0, 10.0)  # m, dz bins (5)
DZ_REP = (-15.0, -6.5, 0.0, 6.5, 15.0)
N_YAW = 8  # 45° sectors centred on 0
BEARINGS = ("far right", "right", "ahead", "left", "far left")
BEARING_EDGES = (-30.0, -10.0, 10.0, 30.0)  # deg, positive = left
RANGES, RANGE_EDGES = ("near", "mid", "far"), (15.0, 40.0)  # m
HEIGHTS, HEIGHT_EDGES = ("below", "level", "above"), (-3.0, 3.0)  # m
AGE0 = 4
DX0 = AGE0 + MAX_AGE
DY0 = DX0 + len(POS_REP)
DZ0 = DY0 + len(POS_REP)
YAW0 = DZ0 + len(DZ_REP)
CAT0 = YAW0 + N_YAW
COL0 = CAT0 + len(CATEGORIES)
SP0 = COL0 + len(COLORS)
N_CELLS = len(BEARINGS) * len(RANGES) * len(HEIGHTS)
SP_UNKNOWN = SP0 + N_CELLS
VOCAB_SIZE = SP_UNKNOWN + 1


def prompt_length(key_frames: int, m: int) -> int:
    """Tokens needed by the fixed layout: BOS, K_r × (6 + 3M), EOS."""
    return 2 + key_frames * (6 + 3 * m)


def _bin(x, edges):
    return jnp.sum(x[..., None] >= jnp.asarray(edges, jnp.float32), axis=-1)


def _spatial_token(phi, phi_valid, d_sens):
    bearing = jnp.degrees(jnp.arctan2(phi[..., 0], phi[..., 1]))
    cell = (_bin(bearing, BEARING_EDGES) * 9 + _bin(phi[..., 2] * d_sens, RANGE_EDGES) * 3
            + _bin(phi[..., 3] * d_sens, HEIGHT_EDGES))
    return jnp.where(phi_valid, SP0 + cell, SP_UNKNOWN)


def _yaw_bin(dyaw):
    return jnp.mod(jnp.round(dyaw / (2 * jnp.pi / N_YAW)).astype(jnp.int32), N_YAW)


@struct.dataclass
class HistoryBuffer:
    """Ring buffer of the last H frames (slot τ mod H).

    h [H, d]; pose [H, 4]; step [H] int32 (τ); valid [H]; cached grounding of frame τ:
    g_cat, g_col [H, M] int32, g_phi [H, M, 5], g_phi_valid [H, M], g_valid [H, M].
    """

    h: jax.Array
    pose: jax.Array
    step: jax.Array
    valid: jax.Array
    g_cat: jax.Array
    g_col: jax.Array
    g_phi: jax.Array
    g_phi_valid: jax.Array
    g_valid: jax.Array


def init_history(history: int, d: int, m: int, dtype=jnp.float32) -> HistoryBuffer:
    z = lambda *s, t=jnp.float32: jnp.zeros(s, t)  # noqa: E731
    return HistoryBuffer(h=z(history, d, t=dtype), pose=z(history, 4),
                         step=z(history, t=jnp.int32), valid=z(history, t=bool),
                         g_cat=z(history, m, t=jnp.int32), g_col=z(history, m, t=jnp.int32),
                         g_phi=z(history, m, 5), g_phi_valid=z(history, m, t=bool),
                         g_valid=z(history, m, t=bool))


def push_history(buf: HistoryBuffer, t, h, pose, cat, col, phi, phi_valid, g_valid,
                 query=None, recent: int = 0):
    """Write frame t into the buffer.

    ``query`` None (retention "recent"): slot t mod H, replacing the oldest when full.
    ``query`` [d] (retention "relevance", the pulled-back, √d-scaled query DTAModule returns):
    while a slot is free, the first free one. When full, the slot of the frame with the
    lowest logit query·h_τ among those older than the newest ``recent`` frames (t − R + 1
    … t − 1 stay), so the buffer holds the last R frames and the H − R older frames of
    highest logit. With R = 0 the new frame competes too: it is kept only if its logit is
    at least the lowest (ties go to the new frame); with R ≥ 1 it always enters. Frames are
    pushed at every step from t = 0, so the buffer is full exactly from t = H on."""
    slots = jnp.arange(buf.valid.shape[0])
    if query is None:
        sel = slots == (t % buf.valid.shape[0])
    else:
        chex.assert_shape(query, (buf.h.shape[1],))
        q = query.astype(jnp.float32)
        evictable = buf.valid & (buf.step <= t - recent)  # R = 0: every valid frame
        old = jnp.where(evictable, buf.h.astype(jnp.float32) @ q, jnp.inf)
        worst = jnp.argmin(old)  # the lowest-scoring evictable frame (read when full)
        free = jnp.argmin(buf.valid)  # the first free slot (False < True)
        full = jnp.all(buf.valid)
        keep_new = (recent > 0) | (jnp.asarray(h, jnp.float32) @ q >= old[worst])
        sel = jnp.where(full, (slots == worst) & keep_new, slots == free)

    def put(old, new):
        new = jnp.asarray(new).astype(old.dtype)
        return jnp.where(sel.reshape((-1,) + (1,) * new.ndim), new[None], old)

    return HistoryBuffer(h=put(buf.h, h), pose=put(buf.pose, pose), step=put(buf.step, t),
                         valid=put(buf.valid, True), g_cat=put(buf.g_cat, cat),
                         g_col=put(buf.g_col, col), g_phi=put(buf.g_phi, phi),
                         g_phi_valid=put(buf.g_phi_valid, phi_valid),
                         g_valid=put(buf.g_valid, g_valid))


def relevance_weights(query: jax.Array, keys: jax.Array, mask: jax.Array) -> jax.Array:
    """α [H] = softmax over valid entries of query [d] · keys [H, d] / √d; zeros elsewhere."""
    chex.assert_rank(query, 1)
    chex.assert_shape(keys, (mask.shape[0], query.shape[0]))
    logits = keys.astype(jnp.float32) @ query.astype(jnp.float32) / math.sqrt(query.shape[0])
    return masked_softmax(logits, mask)


# α differences this small are ties: the newer frame wins. Float32 rounding moves a softmax
# weight by ~1e-8 (seen: 0.25 ± 3e-8 over four near-uniform frames), so without the bonus a
# near-uniform α picked its key frames by rounding, and the same policy chose other frames
# (other ages in the prompt) when the evaluation was batched differently (tests/test_sweep.py).
# ε·H ≤ 3.2e-5 at H = 32: far below any α difference the relevance scores mean.
RECENCY_EPS = 2.0 ** -20


def select_key_frames(alpha: jax.Array, mask: jax.Array, k: int = 2, step=None):
    """TopK(α, min(k, |B|)): idx [k] int32 (descending α), valid [k] (slot < |B|).

    ``step`` [H] int32, the frame times τ of the slots: α within about ``RECENCY_EPS`` of
    each other count as tied and the more recent frame ranks first (score α + ε·(τ − max τ)),
    so rounding noise cannot pick the frames. None: ties go to the lower slot."""
    score = jnp.where(mask, alpha.astype(jnp.float32), -jnp.inf)
    if step is not None:
        newest = jnp.max(jnp.where(mask, step, jnp.iinfo(jnp.int32).min))
        score = score + RECENCY_EPS * jnp.where(mask, step - newest, 0).astype(jnp.float32)
    _, idx = jax.lax.top_k(score, k)
    valid = jnp.arange(k) < jnp.sum(mask)
    return jnp.where(valid, idx, 0).astype(jnp.int32), valid


def build_prompt(buf: HistoryBuffer, idx: jax.Array, valid: jax.Array, pose: jax.Array, t,
                 d_sens: float, prompt_len: int) -> jax.Array:
    """Prompt({Z_τ}_{τ∈I_t}) -> tokens [prompt_len] int32 (PAD = 0 after the content).

    Layout: BOS, then per key frame FRAME age dx dy dz dyaw and one (category, colour,
    spatial cell) triple per valid grounding tuple, then EOS; compacted to the front.
    """
    k, m = idx.shape[0], buf.g_cat.shape[1]
    rel = relative_body(buf.pose[idx, :3], pose)  # [k, 3] in the current body frame
    dyaw = buf.pose[idx, 3] - pose[3]
    age = jnp.clip(t - buf.step[idx], 1, MAX_AGE)
    frame = jnp.stack([
        jnp.full((k,), FRAME), AGE0 + age - 1, DX0 + _bin(rel[:, 0], POS_EDGES),
        DY0 + _bin(rel[:, 1], POS_EDGES), DZ0 + _bin(rel[:, 2], DZ_EDGES),
        YAW0 + _yaw_bin(dyaw)], axis=-1)
    lm = jnp.stack([CAT0 + jnp.clip(buf.g_cat[idx], 0, len(CATEGORIES) - 1),
                    COL0 + jnp.clip(buf.g_col[idx], 0, len(COLORS) - 1),
                    _spatial_token(buf.g_phi[idx], buf.g_phi_valid[idx], d_sens)], axis=-1)
    lm = jnp.where((buf.g_valid[idx] & valid[:, None])[..., None], lm, PAD)  # [k, m, 3]
    frame = jnp.where(valid[:, None], frame, PAD)
    body = jnp.concatenate([frame, lm.reshape(k, 3 * m)], axis=-1).reshape(-1)
    full = jnp.concatenate([jnp.array([BOS]), body, jnp.array([EOS])]).astype(jnp.int32)
    keep = full != PAD
    pos = jnp.where(keep, jnp.cumsum(keep) - 1, prompt_len)
    return jnp.zeros((prompt_len,), jnp.int32).at[pos].set(full, mode="drop")


def prompt_to_text(prompt_tokens) -> str:
    """Host-side rendering of a prompt [prompt_len] as landmark JSON, one object a frame:
    ``{"frame": -age, "pose": [dx, dy, dz, dyaw°], "landmarks": [{"category", "color",
    "bearing", "range", "height"}]}``; pose values are the bins' representative values."""
    toks = [int(x) for x in np.asarray(prompt_tokens).reshape(-1)]
    frames, i = [], 0
    while i < len(toks):
        tok = toks[i]
        if tok == FRAME and i + 5 < len(toks):
            a, dx, dy, dz, yw = toks[i + 1:i + 6]
            frames.append({"frame": -(a - AGE0 + 1), "pose": [
                POS_REP[dx - DX0], POS_REP[dy - DY0], DZ_REP[dz - DZ0],
                (yw - YAW0) * 360 // N_YAW if yw - YAW0 <= N_YAW // 2
                else (yw - YAW0 - N_YAW) * 360 // N_YAW], "landmarks": []})
            i += 6
        elif CAT0 <= tok < COL0 and frames and i + 2 < len(toks):
            lm = {"category": CATEGORIES[tok - CAT0], "color": COLORS[toks[i + 1] - COL0]}
            cell = toks[i + 2] - SP0
            if cell == N_CELLS:
                lm.update(bearing="unknown", range="unknown", height="unknown")
            else:
                lm.update(bearing=BEARINGS[cell // 9], range=RANGES[(cell // 3) % 3],
                          height=HEIGHTS[cell % 3])
            frames[-1]["landmarks"].append(lm)
            i += 3
        else:
            i += 1
    return json.dumps(frames)


class DTAModule(nn.Module):
    """h_t [d], ē [d], history -> (h̃ [d], m_t [d], α [H], key idx [K_r], key valid, prompt,
    query [d]): query·h_τ is frame τ's relevance logit (α = softmax over the valid slots)."""

    d_h: int
    key_frames: int
    prompt_len: int
    lm_dim: int
    lm_layers: int
    num_heads: int
    d_sens: float
    dta: bool = True
    sparse_grounding: bool = True
    dtype: Any = jnp.float32
    history_agg: str = "mean"  # with dta=False: "mean" | "none" (ModelConfig.history_agg)

    @nn.compact
    def __call__(self, h_t, e_bar, buf: HistoryBuffer, pose, t):
        dt = self.dtype
        q = nn.Dense(self.d_h, use_bias=False, dtype=dt, name="w_q_hist")(e_bar)
        w_h = self.param("w_h", nn.initializers.lecun_normal(), (self.d_h, self.d_h))
        # (W_q ē)ᵀ W_h h_τ = (W_hᵀ W_q ē)ᵀ h_τ: pull the query back instead of projecting H keys.
        pulled = w_h.astype(dt) @ q
        alpha = relevance_weights(pulled, buf.h, buf.valid)
        n_valid = jnp.sum(buf.valid)
        if self.dta:
            w = alpha
        elif self.history_agg == "mean":
            w = buf.valid / jnp.maximum(n_valid, 1)
        else:
            w = jnp.zeros_like(alpha)
        summary = w.astype(dt) @ buf.h.astype(dt)  # Σ_τ w_τ h_τ; W_v is linear (no bias)
        hist = nn.Dense(self.d_h, use_bias=False, dtype=dt, name="w_v")(summary)
        h_tilde = nn.LayerNorm(dtype=dt, name="ln")(h_t.astype(dt) + hist)
        idx, valid = select_key_frames(alpha, buf.valid, self.key_frames, buf.step)
        prompt = build_prompt(buf, idx, valid, pose, t, self.d_sens, self.prompt_len)
        # the logit's query, for push_history's relevance retention (float32: a slot's rank)
        query = pulled.astype(jnp.float32) / math.sqrt(self.d_h)
        if self.sparse_grounding or self.is_initializing():
            lmenc = TextEncoder(VOCAB_SIZE, self.lm_dim, self.num_heads, self.lm_layers,
                                out_dim=self.d_h, dtype=dt, name="lmenc")
            m_t = lmenc(prompt, prompt != PAD)[1] * jnp.any(valid).astype(dt)
        if not self.sparse_grounding:
            m_t = jnp.zeros((self.d_h,), dt)
        return h_tilde, m_t, alpha, idx, valid, prompt, query
