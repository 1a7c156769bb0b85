"""Fine-grained semantic and spatial enhancement (paper §3.3).

* φ (Eq. spatial_encode): p = [sin ϑ, cos ϑ, ρ̄, ζ̄, ᾱ] from a box and the aligned depth;
* η_k = softmax_k((W_q ē)ᵀ W_k [v_k ‖ p_k]) over the valid proposals;
* f̂ = LN(W_g f_base + Σ_k η_k W_o [v_k ‖ p_k]); K_t = 0 gives f̂ = LN(W_g f_base).

Camera: pinhole, square pixels, principal point at the image centre (W/2, H/2) in
continuous pixel coordinates (pixel i covers [i, i+1)); camera axes x right, y down,
z forward (planar depth); pitch θ > 0 looks down; body frame x forward, y left, z up.
"""

from __future__ import annotations

import math
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from s2d_jax.models.encoders import masked_softmax

SPATIAL_DIM = 5


def focal_px(width: int, fov_deg: float) -> float:
    """Focal length in pixels for a horizontal field of view."""
    return (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)


def _box_median_depth(boxes: jax.Array, depth: jax.Array, d_sens: float):
    """Median of the valid depths (0 < d < d_sens) inside each box.

    boxes [B, 4] (u0, v0, u1, v1); depth [H, W]. Returns (median [B], count [B]).
    Exact (numpy convention: mean of the two middle values for an even count). The
    image is sorted once and shared by all boxes: in sorted order each box keeps the
    pixels it covers, and the values of ranks ⌊(n−1)/2⌋ and ⌊n/2⌋ among them are read
    off two-level counts: the sorted pixels are cut into ~√P blocks, a box's count per
    block (one fused reduction) locates the block holding a rank, and a prefix count
    inside that block alone gives its position. A prefix count over all P sorted pixels
    per box ([B, P] cumsum) cost as much as the sort on an H100.
    A sort-free bisection over the float32 bit patterns (31 masked counts per box) is exact
    too, but ran the policy step at 471 k against 772 k steps/s with this sort on an H200
    (batch 16,384, 64×64, H 32): XLA's batched sort is the faster kernel on a GPU.
    """
    hh, ww = depth.shape
    p = hh * ww
    flat = depth.reshape(-1).astype(jnp.float32)
    ok = (flat > 0.0) & (flat < d_sens)
    key, pix = jax.lax.sort((jnp.where(ok, flat, jnp.inf), jnp.arange(p, dtype=jnp.int32)),
                            num_keys=1)
    bs = math.isqrt(p - 1) + 1  # block size; nb blocks, the last padded with kept=False
    nb = -(-p // bs)
    key = jnp.pad(key, (0, nb * bs - p), constant_values=jnp.inf).reshape(nb, bs)
    pix = jnp.pad(pix, (0, nb * bs - p)).reshape(nb, bs)
    b = boxes.astype(jnp.float32)

    def kept(pix_, key_, bb):  # is a sorted pixel a valid depth inside box bb?
        u, v = pix_ % ww, pix_ // ww
        return ((u >= bb[..., 0]) & (u < bb[..., 2]) & (v >= bb[..., 1]) & (v < bb[..., 3])
                & jnp.isfinite(key_))

    cnt = jnp.sum(kept(pix[None], key[None], b[:, None, None, :]), axis=-1, dtype=jnp.int32)
    cum = jnp.cumsum(cnt, axis=1)  # [B, nb] kept pixels up to the end of each block
    n = cum[:, -1]

    def value_at(r):  # [B] 0-based rank among a box's kept pixels -> its depth
        q = jnp.minimum(jnp.sum(cum <= r[:, None], axis=1), nb - 1)  # block holding rank r
        before = jnp.take_along_axis(cum - cnt, q[:, None], axis=1)[:, 0]
        key_q, pix_q = key[q], pix[q]  # [B, bs]
        cum_q = jnp.cumsum(kept(pix_q, key_q, b[:, None, :]).astype(jnp.int32), axis=1)
        j = jnp.minimum(jnp.sum(cum_q <= (r - before)[:, None], axis=1), bs - 1)
        return jnp.take_along_axis(key_q, j[:, None], axis=1)[:, 0]

    med = 0.5 * (value_at((n - 1) // 2) + value_at(n // 2))
    return jnp.where(n > 0, med, 0.0), n


def spatial_encoding_batch(boxes: jax.Array, depth: jax.Array, fov_deg: float, d_sens: float,
                           pitch_deg: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """φ for many boxes of one view: boxes [B, 4], depth [H, W] -> (p [B, 5], valid [B])."""
    hh, ww = depth.shape
    f = focal_px(ww, fov_deg)
    th = math.radians(pitch_deg)
    d, n = _box_median_depth(boxes, depth, d_sens)
    b = boxes.astype(jnp.float32)
    uc, vc = 0.5 * (b[:, 0] + b[:, 2]), 0.5 * (b[:, 1] + b[:, 3])
    # back-project the centre pixel at planar depth d (camera frame), then rotate to body.
    xc, yc = d * (uc - ww / 2.0) / f, d * (vc - hh / 2.0) / f
    xb = d * math.cos(th) - yc * math.sin(th)
    yb = -xc
    zb = -d * math.sin(th) - yc * math.cos(th)
    bearing = jnp.arctan2(yb, xb)
    rho = jnp.clip(jnp.hypot(xb, yb) / d_sens, 0.0, 1.0)
    zeta = jnp.clip(zb / d_sens, -1.0, 1.0)
    area = jnp.maximum(b[:, 2] - b[:, 0], 0.0) * jnp.maximum(b[:, 3] - b[:, 1], 0.0)
    alpha = jnp.sqrt(area / (ww * hh))
    p = jnp.stack([jnp.sin(bearing), jnp.cos(bearing), rho, zeta, alpha], axis=-1)
    valid = n > 0
    return jnp.where(valid[:, None], p, 0.0), valid


def spatial_encoding(box: jax.Array, depth: jax.Array, fov_deg: float, d_sens: float,
                     pitch_deg: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """φ(b, D, C) (Eq. spatial_encode): box [4] (u0, v0, u1, v1), depth [H, W].

    Returns p [5] = [sin ϑ, cos ϑ, ρ̄, ζ̄, ᾱ] and valid []; p = 0 and valid False when the
    box holds no valid depth.
    """
    chex.assert_shape(box, (4,))
    chex.assert_rank(depth, 2)
    p, valid = spatial_encoding_batch(box[None], depth, fov_deg, d_sens, pitch_deg)
    return p[0], valid[0]


class GroundingModule(nn.Module):
    """Instruction-grounded current-view feature f̂ [d_h] and relevance η [K]."""

    d_h: int
    semantic_enhancement: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f_base, e_bar, desc, p, p_valid, valid):
        """f_base [d_h], e_bar [d_h], desc [K, d_o], p [K, 5], p_valid [K], valid [K]."""
        dt = self.dtype
        unknown = self.param("unknown_spatial", nn.initializers.normal(0.5), (SPATIAL_DIM,))
        p_in = jnp.where(p_valid[:, None], p, unknown[None, :])
        z = jnp.concatenate([desc.astype(jnp.float32), p_in], axis=-1).astype(dt)  # [v ‖ p]
        q = nn.Dense(self.d_h, use_bias=False, dtype=dt, name="w_q")(e_bar)
        k = nn.Dense(self.d_h, use_bias=False, dtype=dt, name="w_k")(z)
        eta = masked_softmax(k @ q, valid)  # [K]
        obj = nn.Dense(self.d_h, use_bias=False, dtype=dt, name="w_o")(z)
        g = nn.Dense(self.d_h, use_bias=False, dtype=dt, name="w_g")(f_base)
        resid = eta.astype(dt) @ obj  # zero when K_t = 0
        if not self.semantic_enhancement:
            resid = jnp.zeros_like(resid)
        return nn.LayerNorm(dtype=dt, name="ln")(g + resid), eta
