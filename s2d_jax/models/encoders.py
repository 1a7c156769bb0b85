"""Vision and text encoders and the attention blocks shared by the policy modules.

Single-example functions (no batch axis): batch with ``jax.vmap``. ``dtype`` is the
computation dtype; parameters are always float32.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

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


class TransformerLayer(nn.Module):
    """Pre-LN self-attention layer over x [L, d] with key padding mask [L]."""

    num_heads: int
    mlp_ratio: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        d = x.shape[-1]
        y = nn.LayerNorm(dtype=self.dtype)(x)
        attn_mask = nn.make_attention_mask(jnp.ones_like(mask), mask)
        x = x + nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads, dtype=self.dtype, deterministic=True)(y, y, mask=attn_mask)
        y = nn.LayerNorm(dtype=self.dtype)(x)
        y = nn.Dense(d, dtype=self.dtype)(nn.gelu(nn.Dense(self.mlp_ratio * d,
                                                           dtype=self.dtype)(y)))
        return x + y


class TextEncoder(nn.Module):
    """Instruction tokens [N] (+ mask [N]) -> (H_tok [N, d_h], ē = masked mean [d_h])."""

    vocab_size: int
    d_h: int
    num_heads: int
    layers: int = 1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        n = tokens.shape[0]
        x = nn.Embed(self.vocab_size, self.d_h, dtype=self.dtype, embedding_init=_INIT)(tokens)
        x = x + self.param("pos", _INIT, (n, self.d_h)).astype(self.dtype)
        for _ in range(self.layers):
            x = TransformerLayer(self.num_heads, dtype=self.dtype)(x, mask)
        x = nn.LayerNorm(dtype=self.dtype)(x)
        return x, masked_mean(x, mask)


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
