"""Vision and text encoders and the attention blocks shared by the policy modules.

``TextEncoder`` is the one token-sequence encoder of the stack: the policy's instruction
encoder, the structured-prompt encoder LMEnc (models/dta.py) and ψ_T of the frozen
image–text pair (rl/clip.py) are configurations of it.

Single-example functions (no batch axis): batch with ``jax.vmap``. ``dtype`` is the
computation dtype; parameters are always float32.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
_INIT = nn.initializers.normal(0.02)


def masked_softmax(logits: jax.Array, mask: jax.Array, axis: int = -1) -> jax.Array:
    """Softmax over ``mask``-ed entries along ``axis`` in float32; zeros elsewhere.

    A slice with no valid entry gives all zeros (no NaN).
    """
    x = jnp.where(mask, logits.astype(jnp.float32), -jnp.inf)
    m = jnp.max(x, axis=axis, keepdims=True)
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    e = jnp.where(mask, jnp.exp(x - m), 0.0)
    s = jnp.sum(e, axis=axis, keepdims=True)
    return e / jnp.where(s > 0, s, 1.0)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of rows ``x`` [L, d] where ``mask`` [L]; zeros when no row is valid."""
    m = mask.astype(x.dtype)
    return jnp.sum(x * m[:, None], axis=0) / jnp.maximum(jnp.sum(m), 1).astype(x.dtype)


class VisionEncoder(nn.Module):
    """Small CNN over the RGB image [H, W, 3] in [0, 1] -> f_base [d_h] (depth unused)."""

    d_h: int
    width: int = 16
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, rgb: jax.Array) -> jax.Array:
        x = (rgb.astype(self.dtype) - 0.5)[None]
        x = nn.relu(nn.Conv(self.width, (4, 4), strides=(4, 4), dtype=self.dtype)(x))
        x = nn.relu(nn.Conv(2 * self.width, (3, 3), strides=(2, 2), dtype=self.dtype)(x))
        x = nn.relu(nn.Conv(2 * self.width, (3, 3), strides=(2, 2), dtype=self.dtype)(x))
        return nn.Dense(self.d_h, dtype=self.dtype)(x.reshape(-1))


def sinusoid_positions(n: int, d: int) -> jax.Array:
    """Fixed positions [n, d] (Vaswani et al. 2017), d even: pe[p, 2i] = sin(p ω_i),
    pe[p, 2i + 1] = cos(p ω_i), ω_i = 10000^(−2i/d); float32, computed in numpy."""
    pos = np.arange(n)[:, None]
    freq = np.exp(-np.log(10000.0) * (np.arange(0, d, 2) / d))[None, :]
    pe = np.zeros((n, d), np.float32)
    pe[:, 0::2], pe[:, 1::2] = np.sin(pos * freq), np.cos(pos * freq)
    return jnp.asarray(pe)


def pre_ln_layer(x: jax.Array, mask: jax.Array, num_heads: int, mlp_ratio: int = 2,
                 dtype: Any = jnp.float32, names: tuple = (None,) * 5) -> jax.Array:
    """One pre-LN self-attention layer over x [L, d] with key padding mask [L] -> [L, d].

    x += MHA(LN(x)) over the valid keys (a padded query attends to the valid keys too;
    its row is masked wherever the result is read); x += W_2 gelu(W_1 LN(x)).
    Call it inside a compact method: its sublayers belong to the calling module, named
    ``names`` = (attention LN, attention, MLP LN, MLP in, MLP out), None = Flax's
    automatic name.
    """
    ln_att, att, ln_mlp, mlp_in, mlp_out = names
    d = x.shape[-1]
    y = nn.LayerNorm(dtype=dtype, name=ln_att)(x)
    attn_mask = nn.make_attention_mask(jnp.ones_like(mask), mask)
    x = x + nn.MultiHeadDotProductAttention(
        num_heads=num_heads, dtype=dtype, deterministic=True, name=att)(y, y, mask=attn_mask)
    y = nn.LayerNorm(dtype=dtype, name=ln_mlp)(x)
    # The outer Dense is built first, so with automatic names it is Dense_0 (W_2, [r d, d])
    # and the inner one Dense_1 (W_1, [d, r d]): the layout of existing checkpoints.
    out = nn.Dense(d, dtype=dtype, name=mlp_out)
    return x + out(nn.gelu(nn.Dense(mlp_ratio * d, dtype=dtype, name=mlp_in)(y)))


class TransformerLayer(nn.Module):
    """Pre-LN self-attention layer over x [L, d] with key padding mask [L] (``pre_ln_layer``)."""

    num_heads: int
    mlp_ratio: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        return pre_ln_layer(x, mask, self.num_heads, self.mlp_ratio, self.dtype)


# ψ_T's parameter names (rl/clip.py): its one layer's sublayers at the top level. A
# checkpoint's tree is made of these names and Flax derives every initialiser's key from
# the module path, so they fix the initial values too.
CLIP_TEXT_NAMES = {"embed": "embed", "layer": ("ln0", "attn", "ln1", "mlp_in", "mlp_out"),
                   "ln_out": "ln2", "proj": "proj"}
_AUTO_NAMES = {"embed": None, "ln_out": None, "proj": None}  # Embed_0, LayerNorm_0, Dense_0


class TextEncoder(nn.Module):
    """Token ids [N] with mask [N] -> (tokens [N, width], pooled [out_dim or width]).

    x = Embed(ids) + positions, then ``layers`` pre-LN self-attention layers (keys
    masked), then a readout: ``norm_pooled=False`` normalises every token and pools
    them, tokens = LN(x), pooled = masked mean; ``norm_pooled=True`` pools first,
    pooled = LN(masked mean of x), tokens = x. ``out_dim``: a Dense on the pooled vector.
    A sequence with no valid token pools to zeros (before the LN / Dense).

    Its three uses: the policy's instruction encoder (H_tok, ē; learned positions,
    embeddings N(0, 0.02²)); LMEnc over the structured prompt (the same, ``out_dim=d_h``:
    m_t = W ē_prompt); ψ_T of the CLIP pair (sinusoid positions, unit-variance
    embeddings, ``norm_pooled``, ``out_dim=E``, ``clip_names``; rl/clip.py L2-normalises
    the result). ``clip_names`` gives ψ_T's parameter names (``CLIP_TEXT_NAMES``, one
    layer only) instead of Flax's automatic ones (Embed_0, pos, TransformerLayer_i,
    LayerNorm_0, Dense_0).
    """

    vocab_size: int
    width: int
    num_heads: int
    layers: int = 1
    out_dim: int | None = None
    embed_std: float = 0.02
    positions: str = "learned"  # "learned" (a parameter [N, width]) | "sinusoid"
    norm_pooled: bool = False
    clip_names: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.positions not in ("learned", "sinusoid"):
            raise ValueError(f"TextEncoder.positions must be 'learned' or 'sinusoid', got "
                             f"{self.positions!r}")
        if self.clip_names and self.layers != 1:
            raise ValueError(f"TextEncoder.clip_names names one layer, got layers={self.layers}")
        names = CLIP_TEXT_NAMES if self.clip_names else _AUTO_NAMES
        n, dt = tokens.shape[0], self.dtype
        x = nn.Embed(self.vocab_size, self.width, dtype=dt, name=names["embed"],
                     embedding_init=nn.initializers.normal(self.embed_std))(tokens)
        if self.positions == "learned":
            x = x + self.param("pos", _INIT, (n, self.width)).astype(dt)
        else:
            x = x + sinusoid_positions(n, self.width).astype(dt)
        if self.clip_names:
            x = pre_ln_layer(x, mask, self.num_heads, dtype=dt, names=names["layer"])
        else:
            for _ in range(self.layers):
                x = TransformerLayer(self.num_heads, dtype=dt)(x, mask)
        ln = nn.LayerNorm(dtype=dt, name=names["ln_out"])
        if self.norm_pooled:
            pooled = ln(masked_mean(x, mask))
        else:
            x = ln(x)
            pooled = masked_mean(x, mask)
        if self.out_dim is not None:
            pooled = nn.Dense(self.out_dim, dtype=dt, name=names["proj"])(pooled)
        return x, pooled


class FewQueryAttention(nn.Module):
    """Multi-head attention of a few queries q [Q, d] over kv [L, d] with mask [L].

    Mathematically standard MHA (projections W_q, W_k, W_v, W_o, softmax(q·k/√d_k)),
    evaluated in the associative order that suits Q << L: the per-head query is pulled
    back through W_k (q̃ = W_k q, score = q̃·kv) and the value projection is applied after
    the weighted sum (Σ a kv) W_v, so the cost is O(Q·heads·L·d) instead of O(L·d²).
    The key bias cancels in the softmax and is omitted. With no valid key the output
    is exactly zero.
    """

    num_heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, q: jax.Array, kv: jax.Array, mask: jax.Array) -> jax.Array:
        d = q.shape[-1]
        h = self.num_heads
        dk = d // h
        dt = self.dtype
        init = nn.initializers.lecun_normal(in_axis=0, out_axis=(1, 2))
        wq = self.param("wq", init, (d, h, dk)).astype(dt)
        wk = self.param("wk", init, (d, h, dk)).astype(dt)
        wv = self.param("wv", init, (d, h, dk)).astype(dt)
        wo = self.param("wo", nn.initializers.lecun_normal(in_axis=(0, 1), out_axis=2),
                        (h, dk, d)).astype(dt)
        bq = self.param("bq", nn.initializers.zeros, (h, dk)).astype(dt)
        bv = self.param("bv", nn.initializers.zeros, (h, dk)).astype(dt)
        bo = self.param("bo", nn.initializers.zeros, (d,)).astype(dt)
        q, kv = q.astype(dt), kv.astype(dt)
        qh = jnp.einsum("qd,dhk->qhk", q, wq) + bq
        q_back = jnp.einsum("qhk,dhk->qhd", qh, wk) / math.sqrt(dk)
        scores = jnp.einsum("qhd,ld->qhl", q_back, kv)
        a = masked_softmax(scores, mask[None, None, :]).astype(dt)  # [Q, h, L]
        ctx = jnp.einsum("qhl,ld->qhd", a, kv)
        any_key = jnp.any(mask).astype(dt)
        oh = jnp.einsum("qhd,dhk->qhk", ctx, wv) + bv * any_key
        return (jnp.einsum("qhk,hkd->qd", oh, wo) + bo) * any_key
