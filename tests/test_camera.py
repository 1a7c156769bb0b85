import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.configs import CameraConfig, SceneConfig
from s2d_jax.envs import camera as cm
from s2d_jax.envs import scene as sc
from s2d_jax.envs import semantics
from s2d_jax.envs.types import Scene

# 9 × 7 pixels, fov 90: f = 4.5 / tan 45° = 4.5 px; pixel (4, 3) is centred on the axis.
CAM = CameraConfig(width=9, height=7, fov_deg=90.0, d_sens=100.0)
KEY = jax.random.key(0)
_generate = jax.jit(sc.generate_scene, static_argnums=1)


def _scene(centers, halves, colors=None, n=4):
    """Hand-made scene padded with invalid boxes to n rows (one compile for all tests)."""
    k = len(centers)
    c = np.zeros((n, 3), np.float32)
    h = np.zeros((n, 3), np.float32)
    if k:
        c[:k], h[:k] = centers, halves
    col = np.zeros(n, np.int32)
    col[:k] = colors if colors is not None else np.arange(k)
    return Scene(center=jnp.asarray(c), half=jnp.asarray(h),
                 category=jnp.asarray(np.r_[np.ones(k), np.zeros(n - k)].astype(np.int32)),
                 color=jnp.asarray(col), valid=jnp.asarray(np.arange(n) < k))


@pytest.fixture(scope="module")
def render():
    return jax.jit(cm.render, static_argnums=2)


# A wall whose near face is the plane x = 10: x in [10, 14], y in [-20, 20], z in [0, 40].
WALL = _scene([[12.0, 0.0, 20.0]], [[2.0, 20.0, 20.0]], colors=[2])  # blue


def test_planar_depth_of_a_fronto_parallel_wall(render):
    # Camera at height 20 facing +x. Vertically the image spans ±3.5/4.5·10 = ±7.8 m and
    # horizontally ±10 m at x = 10, all inside the wall: every pixel sees it at planar depth 10.
    rgb, depth, inst = render(WALL, jnp.array([0.0, 0.0, 20.0, 0.0]), CAM, KEY, 0.0)
    assert inst.shape == (7, 9) and np.all(np.asarray(inst) == 0)
    assert float(depth[3, 4]) == pytest.approx(10.0, abs=1e-4)  # centre pixel
    # Corner pixel (0, 0): ray (1, 4/4.5, 3/4.5) -> Euclidean 10·√(1 + 0.79 + 0.44) = 14.9,
    # but planar depth stays 10.
    assert float(depth[0, 0]) == pytest.approx(10.0, abs=1e-4)
    np.testing.assert_allclose(np.asarray(depth), 10.0, atol=1e-4)
    # The ray travels +x, so it enters through the -x face: shade _FACE_SHADE[0] (index 2·0 + 0).
    np.testing.assert_allclose(np.asarray(rgb[3, 4]),
                               semantics.COLOR_RGB[2] * cm._FACE_SHADE[0], atol=1e-6)


def test_yaw_and_occlusion(render):
    # Facing +y (yaw 90°): box 1 at y in [8, 9] occludes box 0 at y in [20, 22] on the axis.
    s = _scene([[0.0, 21.0, 20.0], [0.0, 8.5, 20.0]], [[30.0, 1.0, 30.0], [1.0, 0.5, 1.0]])
    _, depth, inst = render(s, jnp.array([0.0, 0.0, 20.0, math.pi / 2]), CAM, KEY, 0.0)
    assert int(inst[3, 4]) == 1 and float(depth[3, 4]) == pytest.approx(8.0, abs=1e-4)
    # Pixel (0, 4) (left edge) looks at bearing atan(4/4.5) to the left, away from box 1.
    assert int(inst[3, 0]) == 0 and float(depth[3, 0]) == pytest.approx(20.0, abs=1e-4)


def test_ground_from_above_with_pitch_90(render):
    cam = dataclasses.replace(CAM, pitch_deg=90.0)
    rgb, depth, inst = render(_scene([], []), jnp.array([5.0, 3.0, 12.0, 0.3]), cam, KEY, 0.0)
    # The ground plane is fronto-parallel to the image plane at distance h = 12 m.
    np.testing.assert_allclose(np.asarray(depth), 12.0, atol=1e-4)
    assert np.all(np.asarray(inst) == -1)
    assert np.all(np.asarray(rgb[..., 1]) > np.asarray(rgb[..., 2]))  # green-grey, not sky


def test_sky_and_range_limit(render):
    up = dataclasses.replace(CAM, pitch_deg=-60.0)  # lowest ray is 60° - 37.9° above horizon
    rgb, depth, inst = render(_scene([], []), jnp.array([0.0, 0.0, 5.0, 0.0]), up, KEY, 0.0)
    assert np.all(np.asarray(depth) == 0.0) and np.all(np.asarray(inst) == -1)
    assert np.all(np.asarray(rgb[..., 2]) > np.asarray(rgb[..., 0]))  # blue sky
    # The wall moved to x in [150, 154]: rows 0-3 (slope >= 0) still see it (inst 0) but
    # beyond d_sens -> depth 0. Rows 4, 5, 6 fall 1, 2, 3 px / 4.5 px per metre and meet the
    # ground from height 20 at planar depth 20·4.5/1 = 90, 45, 30 (< d_sens: returns).
    far = _scene([[152.0, 0.0, 20.0]], [[2.0, 200.0, 200.0]])
    _, depth, inst = render(far, jnp.array([0.0, 0.0, 20.0, 0.0]), CAM, KEY, 0.0)
    assert np.all(np.asarray(inst[:4]) == 0) and np.all(np.asarray(depth[:4]) == 0.0)
    assert np.all(np.asarray(inst[4:]) == -1)
    np.testing.assert_allclose(np.asarray(depth[4:]),
                               np.broadcast_to([[90.0], [45.0], [30.0]], (3, 9)), rtol=1e-5)


def test_chunking_does_not_change_the_image(render):
    cfg = SceneConfig()
    s = _generate(jax.random.key(3), cfg)
    pose = jnp.array([0.0, 0.0, 15.0, 0.8])
    out8 = render(s, pose, CAM, KEY, 0.0)
    out5 = render(s, pose, dataclasses.replace(CAM, object_chunk=5), KEY, 0.0)  # 64 = 12·5 + 4
    for a, b in zip(out8, out5, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(np.unique(np.asarray(out8[2]))) > 3  # the street view shows several boxes


def test_shapes_no_nan_noise_and_single_compile():
    cfg = SceneConfig()
    s = _generate(jax.random.key(1), cfg)
    cam = CameraConfig(width=12, height=5, pitch_deg=15.0)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batch(scene, poses, keys, sigma):
        return jax.vmap(lambda p, k: cm.render(scene, p, cam, k, sigma))(poses, keys)

    poses = jax.random.uniform(jax.random.key(2), (6, 4), minval=jnp.array([-10, -10, 2, -4.0]),
                               maxval=jnp.array([250, 250, 70, 4.0]))
    keys = jax.random.split(KEY, 6)
    rgb, depth, inst = batch(s, poses, keys, jnp.float32(0.0))
    assert rgb.shape == (6, 5, 12, 3) and rgb.dtype == jnp.float32
    assert depth.shape == (6, 5, 12) and depth.dtype == jnp.float32
    assert inst.shape == (6, 5, 12) and inst.dtype == jnp.int32
    assert np.all(np.isfinite(np.asarray(rgb))) and np.all(np.isfinite(np.asarray(depth)))
    assert np.all((np.asarray(depth) >= 0) & (np.asarray(depth) < cam.d_sens))
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0
    rgb0b, _, _ = batch(s, poses, jax.random.split(jax.random.key(9), 6), jnp.float32(0.0))
    np.testing.assert_array_equal(np.asarray(rgb), np.asarray(rgb0b))  # sigma 0: key unused
    rgb1, depth1, _ = batch(s, poses, keys, jnp.float32(0.1))  # same trace, traced sigma
    assert float(jnp.abs(rgb1 - rgb).mean()) > 0.02
    np.testing.assert_array_equal(np.asarray(depth1), np.asarray(depth))


def test_rays_and_projection():
    rays = np.asarray(cm.camera_rays(CAM))
    assert rays.shape == (7, 9, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(rays[3, 4], [1.0, 0.0, 0.0], atol=1e-6)
    assert rays[3, 0, 1] > 0 and rays[0, 4, 2] > 0  # left column looks left, top row up
    pitched = np.asarray(cm.camera_rays(dataclasses.replace(CAM, pitch_deg=30.0)))
    np.testing.assert_allclose(pitched[3, 4], [math.cos(math.pi / 6), 0, -0.5], atol=1e-6)
    # (10, 5, -2) in the body frame: u = 4.5 - 4.5·5/10 = 2.25, v = 3.5 + 4.5·2/10 = 4.4.
    u, v = cm.project_point(jnp.array([10.0, 5.0, -2.0]), CAM)
    assert float(u) == pytest.approx(2.25) and float(v) == pytest.approx(4.4)
    # A ray through a pixel centre projects back to that centre.
    u, v = cm.project_point(jnp.asarray(rays[1, 7] * 30.0), CAM)
    assert float(u) == pytest.approx(7.5, abs=1e-4) and float(v) == pytest.approx(1.5, abs=1e-4)


def test_bad_camera_config():
    with pytest.raises(ValueError, match="pitch_deg"):
        cm.camera_rays(dataclasses.replace(CAM, pitch_deg=120.0))
    with pytest.raises(ValueError, match="object_chunk"):
        cm.camera_rays(dataclasses.replace(CAM, object_chunk=0))
