"""Ray-cast RGB-D + instance-id camera over a scene of boxes (DESIGN.md §3).

Conventions. World z up; the body frame is x forward, y left, z up at yaw ψ.
The camera is a pinhole with square pixels, the principal point at the image
centre and horizontal field of view ``fov_deg``: f = (W/2) / tan(fov/2) px.
Its optical axis is the body x axis pitched down by ``pitch_deg``. Pixel
(u, v) covers [u, u+1) × [v, v+1); u grows to the right, v downwards; a ray
goes through the pixel centre (u + ½, v + ½). Depth is planar (along the
optical axis) in metres; 0 means no return (sky, or a hit at ≥ d_sens). RGB
shows hits at every range (beyond d_sens too); inst holds the box index of
the hit, −1 for ground and sky.

Algorithm. Per pixel the ray r = a + x·l + y·c is kept unnormalised with
r·a = 1 (a optical axis, l left, c camera up), so the slab-test parameter t
*is* the planar depth. Per-ray inverse directions are computed once; the
ground plane z = 0 initialises the running nearest hit; then a ``lax.scan``
walks the boxes ``object_chunk`` at a time carrying only (t_best, id_best) per
pixel - memory O(pixels), never a [rays, objects] array. The face normal and
the colour are recovered after the loop from the winning box alone (one
gather per pixel). A camera inside a box sees that box at depth 0 (no return).

Cost per frame, P = H·W pixels, S boxes, chunk c (64×64, S = 64, c = 8):
per (ray, box) 6 mul + 6 min/max (slabs) + 4 min/max (entry/exit) + 1 max
+ 2 cmp + 1 and + 2 select ≈ 22 flops -> 22·P·S ≈ 5.8 MFLOP; set-up and
shading ≈ 120 flops/pixel ≈ 0.5 MFLOP (+ 3 normals/pixel when noise is on).
Bytes, if each chunk is one fused pass: per chunk read inverse directions
(12 B) and read + write (t, id) (16 B) per pixel -> 28·P·S/c ≈ 0.9 MB, plus
≈ 40 B/pixel of outputs ≈ 0.16 MB. Arithmetic intensity ≈ 6 flop/B.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax.configs import CameraConfig
from s2d_jax.envs import semantics
from s2d_jax.envs.types import Scene

# Lambert shading: ambient + a sun + a weaker fill light, so every face
# orientation gets its own brightness while the hue stays recognisable.
_LIGHTS = ((0.55, (0.45, 0.25, 0.86)), (0.30, (-0.5, 0.8, 0.3)))  # (strength, direction)
_AMBIENT = 0.40


def _face_shade() -> np.ndarray:
    """Shade ``[6]`` of the faces, index 2·axis + (1 for the + face, 0 for the − face)."""
    out = np.full(6, _AMBIENT)
    for k, direction in _LIGHTS:
        light = np.asarray(direction) / np.linalg.norm(direction)
        for ax in range(3):
            out[2 * ax] += k * max(0.0, -light[ax])
            out[2 * ax + 1] += k * max(0.0, light[ax])
    return out.astype(np.float32)


_FACE_SHADE = _face_shade()  # -x .55, +x .65, -y .40, +y .78, -z .40, +z .96
_GROUND_RGB = np.array([0.40, 0.43, 0.36], np.float32)  # grey-green street/grass tone
_GROUND_TILE = 10.0  # m, checker period of the ground texture (a parallax cue)
_SKY_HORIZON = np.array([0.78, 0.85, 0.93], np.float32)
_SKY_ZENITH = np.array([0.32, 0.52, 0.88], np.float32)
_TINY = 1e-9
_FAR_BELOW = 1.0e7  # invalid boxes move this far below the ground: no ray reaches them


def focal_px(cam: CameraConfig) -> float:
    """Focal length in pixels, f = (W/2) / tan(fov/2)."""
    return (cam.width / 2.0) / math.tan(math.radians(cam.fov_deg) / 2.0)


def _camera_axes(cam: CameraConfig) -> np.ndarray:
    """Rows: optical axis a, left l, camera-up c, in the body frame ``[3, 3]``."""
    p = math.radians(cam.pitch_deg)
    return np.array([[math.cos(p), 0.0, -math.sin(p)], [0.0, 1.0, 0.0],
                     [math.sin(p), 0.0, math.cos(p)]])


def _planar_rays(cam: CameraConfig) -> np.ndarray:
    """Body-frame pixel rays ``[H·W, 3]`` (row-major over v, u), scaled so r·a = 1."""
    f = focal_px(cam)
    v, u = np.meshgrid(np.arange(cam.height) + 0.5, np.arange(cam.width) + 0.5, indexing="ij")
    x_left = -(u - cam.width / 2.0) / f
    y_up = -(v - cam.height / 2.0) / f
    a, l, c = _camera_axes(cam)
    r = a + x_left[..., None] * l + y_up[..., None] * c
    return r.reshape(-1, 3).astype(np.float32)


def camera_rays(cam: CameraConfig) -> jnp.ndarray:
    """Unit pixel-ray directions in the body frame ``[H, W, 3]``."""
    r = _planar_rays(cam)
    r = r / np.linalg.norm(r, axis=-1, keepdims=True)
    return jnp.asarray(r.reshape(cam.height, cam.width, 3))


def project_point(p_body: jnp.ndarray, cam: CameraConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Continuous pixel coordinates (u, v) of a body-frame point ``[3]``.

    Pixel centres are at integer + ½; the point lies in pixel (floor u, floor v).
    Only meaningful for points in front of the camera (planar depth > 0).
    """
    a, l, c = (jnp.asarray(x, jnp.float32) for x in _camera_axes(cam))
    f = focal_px(cam)
    z = jnp.dot(p_body, a)
    u = cam.width / 2.0 - f * jnp.dot(p_body, l) / z
    v = cam.height / 2.0 - f * jnp.dot(p_body, c) / z
    return u, v


def _safe_inv(d: jnp.ndarray) -> jnp.ndarray:
    return 1.0 / jnp.where(d >= 0.0, jnp.maximum(d, _TINY), jnp.minimum(d, -_TINY))


def _cast(inv: jnp.ndarray, lo: jnp.ndarray, hi: jnp.ndarray, t0: jnp.ndarray, chunk: int):
    """Nearest box hit per ray: inv ``[P, 3]``, lo/hi ``[S, 3]`` relative to the origin.

    Returns (t [P], id [P] int32; id −1 where the initial t0 [P] is not beaten).
    """
    s = lo.shape[0]
    n = -(-s // chunk)
    pad = n * chunk - s
    far = jnp.array([0.0, 0.0, -_FAR_BELOW])
    lo = jnp.concatenate([lo, jnp.broadcast_to(far, (pad, 3))]).reshape(n, chunk, 3)
    hi = jnp.concatenate([hi, jnp.broadcast_to(far, (pad, 3))]).reshape(n, chunk, 3)
    ix, iy, iz = inv[:, 0], inv[:, 1], inv[:, 2]

    def body(carry, xs):
        t_best, id_best = carry
        lo_c, hi_c, base = xs
        for k in range(chunk):  # unrolled: one fused pass over the pixels per chunk
            x1, x2 = lo_c[k, 0] * ix, hi_c[k, 0] * ix
            y1, y2 = lo_c[k, 1] * iy, hi_c[k, 1] * iy
            z1, z2 = lo_c[k, 2] * iz, hi_c[k, 2] * iz
            t_in = jnp.maximum(jnp.maximum(jnp.minimum(x1, x2), jnp.minimum(y1, y2)),
                               jnp.maximum(jnp.minimum(z1, z2), 0.0))
            t_out = jnp.minimum(jnp.minimum(jnp.maximum(x1, x2), jnp.maximum(y1, y2)),
                                jnp.maximum(z1, z2))
            hit = (t_in <= t_out) & (t_in < t_best)
            t_best = jnp.where(hit, t_in, t_best)
            id_best = jnp.where(hit, base + k, id_best)
        return (t_best, id_best), None

    bases = jnp.arange(n, dtype=jnp.int32) * chunk
    id0 = jnp.full(t0.shape, -1, jnp.int32)
    (t, ids), _ = jax.lax.scan(body, (t0, id0), (lo, hi, bases))
    return t, ids


def render(scene: Scene, pose: jnp.ndarray, cam: CameraConfig, key: jax.Array,
           image_sigma=0.0) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Render one view from ``pose`` [4] = (x, y, z, yaw) in the world frame.

    Returns rgb ``[H, W, 3]`` float32 in [0, 1], planar depth ``[H, W]`` float32
    (0 = no return within d_sens) and inst ``[H, W]`` int32 (box index, −1 for
    ground/sky). ``image_sigma`` (traced) scales Gaussian RGB noise drawn from
    ``key``; sigma 0 gives the noiseless image exactly.
    """
    chex.assert_shape(pose, (4,))
    chex.assert_rank(scene.center, 2)
    r = jnp.asarray(_planar_rays(cam))  # [P, 3] body frame
    hw = (cam.height, cam.width)
    origin = pose[:3]
    cy, sy = jnp.cos(pose[3]), jnp.sin(pose[3])
    d = jnp.stack([cy * r[:, 0] - sy * r[:, 1], sy * r[:, 0] + cy * r[:, 1], r[:, 2]], -1)
    inv = _safe_inv(d)
    # Ground plane z = 0 starts the running nearest hit; rays going up start at +inf.
    t0 = jnp.where(d[:, 2] < 0.0, jnp.maximum(-origin[2] * inv[:, 2], 0.0), jnp.inf)
    valid = scene.valid[:, None]
    far = jnp.array([0.0, 0.0, -_FAR_BELOW])
    lo = jnp.where(valid, scene.center - scene.half - origin, far)
    hi = jnp.where(valid, scene.center + scene.half - origin, far)
    t, ids = _cast(inv, lo, hi, t0, min(cam.object_chunk, lo.shape[0]))

    # Shading from the winning box alone: the entry face is the axis of the latest slab entry.
    hit_box = ids >= 0
    idc = jnp.maximum(ids, 0)
    t1, t2 = lo[idc] * inv, hi[idc] * inv  # [P, 3]
    axis = jnp.argmax(jnp.minimum(t1, t2), axis=-1)
    d_axis = jnp.take_along_axis(d, axis[:, None], axis=-1)[:, 0]
    shade = jnp.asarray(_FACE_SHADE)[2 * axis + (d_axis < 0.0)]
    box_rgb = jnp.asarray(semantics.COLOR_RGB)[scene.color[idc]] * shade[:, None]
    hit_ground = (~hit_box) & jnp.isfinite(t)
    gx, gy = origin[0] + t * d[:, 0], origin[1] + t * d[:, 1]
    checker = (jnp.floor(gx / _GROUND_TILE) + jnp.floor(gy / _GROUND_TILE)) % 2.0
    ground_rgb = jnp.asarray(_GROUND_RGB) * (0.9 + 0.1 * checker)[:, None]
    elev = jnp.clip(d[:, 2] / jnp.linalg.norm(d, axis=-1), 0.0, 1.0)[:, None]
    sky_rgb = (1.0 - elev) * jnp.asarray(_SKY_HORIZON) + elev * jnp.asarray(_SKY_ZENITH)
    rgb = jnp.where(hit_box[:, None], box_rgb, jnp.where(hit_ground[:, None], ground_rgb, sky_rgb))
    rgb = rgb.reshape(*hw, 3)
    if not (isinstance(image_sigma, (int, float)) and image_sigma == 0.0):  # static skip
        key_noise = key
        rgb = rgb + image_sigma * jax.random.normal(key_noise, rgb.shape, rgb.dtype)
    rgb = jnp.clip(rgb, 0.0, 1.0)
    depth = jnp.where(jnp.isfinite(t) & (t < cam.d_sens), t, 0.0).reshape(hw)
    return rgb, depth.astype(jnp.float32), ids.reshape(hw)
