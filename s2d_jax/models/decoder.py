"""Fuse_dec(h̃, m, e_loc, H_tok) and the action head (paper Eq. for c_t^dec).

The decoder context is a token sequence with type embeddings: [HIS] h̃_t, [OBS] h_t,
[MEM] m_t, [LOC] e_loc and the instruction tokens [NAV] H_tok (key padding mask). A small
pre-LN transformer (``decoder_layers`` layers, ``num_heads`` heads) updates the four
state tokens, which attend to the whole sequence (themselves and the instruction); the
instruction tokens are already contextualised by the text encoder and act as a fixed
per-episode memory, so they are not rewritten every step (query-only decoding: the
per-step cost is linear in N). The readout is the LN of the mean of the four state
tokens, mapped to logits over the preset's actions (float32).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from s2d_jax.models.encoders import FewQueryAttention

TYPE_HIS, TYPE_OBS, TYPE_MEM, TYPE_LOC, TYPE_NAV = range(5)


class Decoder(nn.Module):
    num_actions: int
    num_heads: int
    layers: int
    mlp_ratio: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, h_tilde, h_t, m_t, e_loc, h_tok, tok_mask) -> jax.Array:
        """h_tilde, h_t, m_t, e_loc [d]; h_tok [N, d]; tok_mask [N] -> logits [A] f32."""
        dt = self.dtype
        d = h_tilde.shape[-1]
        types = self.param("type_emb", nn.initializers.normal(0.02), (5, d)).astype(dt)
        s = jnp.stack([h_tilde, h_t, m_t, e_loc]).astype(dt) + types[:4]
        nav = h_tok.astype(dt) + types[TYPE_NAV]
        mask = jnp.concatenate([jnp.ones((4,), bool), tok_mask.astype(bool)])
        for i in range(self.layers):
            ln = nn.LayerNorm(dtype=dt, name=f"ln_att{i}")
            s_n = ln(s)
            ctx = jnp.concatenate([s_n, ln(nav)], axis=0)
            s = s + FewQueryAttention(self.num_heads, dtype=dt, name=f"att{i}")(s_n, ctx, mask)
            y = nn.LayerNorm(dtype=dt, name=f"ln_mlp{i}")(s)
            y = nn.Dense(self.mlp_ratio * d, dtype=dt, name=f"mlp_in{i}")(y)
            s = s + nn.Dense(d, dtype=dt, name=f"mlp_out{i}")(nn.gelu(y))
        pooled = nn.LayerNorm(dtype=dt, name="ln_out")(jnp.mean(s, axis=0))
        return nn.Dense(self.num_actions, dtype=dt, name="head")(pooled).astype(jnp.float32)
