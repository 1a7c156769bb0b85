import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax import interface
from s2d_jax.configs import CameraConfig, NoiseParams, PerceptionConfig, SceneConfig
from s2d_jax.envs import camera as cm
from s2d_jax.envs import perception as pc
from s2d_jax.envs import scene as sc
from s2d_jax.envs.types import Scene

# 12 × 8 pixels, fov 90: f = 6 px. Camera at (0, 0, 10) facing +x. A box face at distance x
# spanning y in [y0, y1], z in [z0, z1] projects to u = 6 - 6·y/x, v = 4 - 6·(z - 10)/x.
CAM = CameraConfig(width=12, height=8, fov_deg=90.0)
POSE = jnp.array([0.0, 0.0, 10.0, 0.0])
PCFG = PerceptionConfig(k_max=4, m_max=3, min_pixels=2)
KEY = jax.random.key(0)

SCENE = Scene(
    center=jnp.array([
        [12.0, 0.0, 7.5],  # A landmark: x [10, 14], y [-5, 5], z [0, 15]
        [21.0, -15.0, 10.0],  # B landmark: x [20, 22], y [-20, -10], z [0, 20]
        [21.0, 15.0, 10.0],  # C building: x [20, 22], y [10, 20], z [0, 20]
        [31.0, 0.0, 2.5],  # D landmark hidden behind A: x [30, 32], y [-2, 2], z [0, 5]
        [0.0, 0.0, 0.0],  # padding
    ]),
    half=jnp.array([[2.0, 5.0, 7.5], [1.0, 5.0, 10.0], [1.0, 5.0, 10.0], [1.0, 2.0, 2.5],
                    [0.0, 0.0, 0.0]]),
    category=jnp.array([3, 5, 0, 2, 0], jnp.int32),
    color=jnp.array([1, 6, 9, 0, 0], jnp.int32),
    valid=jnp.array([True, True, True, True, False]),
)
# A: u from 6 - 6·5/10 = 3 to 6 + 3 = 9 -> columns 3..8; v from 4 - 6·5/10 = 1 to
#    4 + 6 = 10 (clipped to 8) -> rows 1..7: box (3, 1, 9, 8), 6·7 = 42 pixels.
# B: u from 6 + 6·10/20 = 9 to 6 + 6 = 12 -> columns 9..11; v from 4 - 3 = 1 to 7
#    -> rows 1..6 (row 7 meets the ground at x = 10·6/3.5 = 17 < 20): box (9, 1, 12, 7), 18 px.
# C: mirror image of B (columns 0..2, 18 px), a plain building: never proposed. D: hidden.
BOX_A, BOX_B = [3, 1, 9, 8], [9, 1, 12, 7]


@pytest.fixture(scope="module")
def view():
    rgb, depth, inst = jax.jit(cm.render, static_argnums=2)(SCENE, POSE, CAM, KEY, 0.0)
    return depth, inst


@pytest.fixture(scope="module")
def detect():
    return jax.jit(pc.detect_with_ids, static_argnums=5)


def test_instance_stats(view):
    count, box = pc.instance_stats(view[1], 5)
    np.testing.assert_array_equal(np.asarray(count), [42, 18, 18, 0, 0])  # C mirrors B
    np.testing.assert_array_equal(np.asarray(box[:2]), [BOX_A, BOX_B])
    np.testing.assert_array_equal(np.asarray(box[3]), [0, 0, 0, 0])


def test_detect_boxes_descriptors_ids(view, detect):
    depth, inst = view
    props, ids = detect(inst, depth, SCENE, KEY, NoiseParams(), PCFG)
    np.testing.assert_array_equal(np.asarray(ids), [0, 1, -1, -1])  # largest first
    np.testing.assert_array_equal(np.asarray(props.valid), [True, True, False, False])
    np.testing.assert_array_equal(np.asarray(props.box), [BOX_A, BOX_B, [0] * 4, [0] * 4])
    assert props.box.dtype == jnp.int32 and props.desc.shape == (4, interface.DESC_DIM)
    d = np.asarray(props.desc)
    nc = interface.NUM_CATEGORIES
    assert d[0, 3] == 1 and d[0, nc + 1] == 1 and d[0].sum() == 2  # category 3, colour 1
    assert d[1, 5] == 1 and d[1, nc + 6] == 1 and d[1].sum() == 2  # category 5, colour 6
    assert np.all(d[2:] == 0)
    # min_pixels 20 drops B (18 px).
    props, ids = detect(inst, depth, SCENE, KEY, NoiseParams(),
                        PerceptionConfig(k_max=4, min_pixels=20))
    np.testing.assert_array_equal(np.asarray(ids), [0, -1, -1, -1])


def test_miss_rate_one_gives_nothing(view, detect):
    depth, inst = view
    props, ids = detect(inst, depth, SCENE, KEY, NoiseParams(miss_rate=1.0), PCFG)
    assert not np.any(np.asarray(props.valid)) and np.all(np.asarray(ids) == -1)


@pytest.fixture(scope="module")
def city_view():
    cfg = SceneConfig()
    s = jax.jit(sc.generate_scene, static_argnums=1)(jax.random.key(4), cfg)
    cam = CameraConfig(width=32, height=32)
    pose = jnp.array([0.0, 0.0, 12.0, np.pi / 4])  # corner of the city, looking across it
    _, depth, inst = jax.jit(cm.render, static_argnums=2)(s, pose, cam, KEY, 0.0)
    return s, depth, inst


def test_label_noise_one_changes_every_category(city_view, detect):
    s, depth, inst = city_view
    pcfg = PerceptionConfig(k_max=8)
    clean, ids = detect(inst, depth, s, KEY, NoiseParams(), pcfg)
    noisy, ids_n = detect(inst, depth, s, KEY, NoiseParams(label_noise=1.0), pcfg)
    v = np.asarray(clean.valid)
    assert v.sum() >= 3
    np.testing.assert_array_equal(np.asarray(ids), np.asarray(ids_n))
    nc = interface.NUM_CATEGORIES
    cat_c = np.asarray(clean.desc[:, :nc]).argmax(-1)[v]
    cat_n = np.asarray(noisy.desc[:, :nc]).argmax(-1)[v]
    np.testing.assert_array_equal(cat_c, np.asarray(s.category)[np.asarray(ids)[v]])
    assert np.all(cat_n != cat_c) and np.all(cat_n >= 1)  # another *landmark* category
    np.testing.assert_array_equal(np.asarray(noisy.desc[:, nc:]), np.asarray(clean.desc[:, nc:]))


def test_ground_returns_only_mentioned_visible(view):
    _, inst = view
    # Mention B and hidden D only: Γ returns B; A (bigger) is not mentioned.
    mention = jnp.array([False, True, False, True, False])
    g = pc.ground(inst, SCENE, mention, PCFG)
    np.testing.assert_array_equal(np.asarray(g.valid), [True, False, False])
    assert int(g.category[0]) == 5 and int(g.color[0]) == 6
    np.testing.assert_array_equal(np.asarray(g.box[0]), BOX_B)
    np.testing.assert_array_equal(np.asarray(g.box[1:]), 0)
    g = pc.ground(inst, SCENE, jnp.array([True, True, True, True, True]), PCFG)
    # A 42 px, then B and C tie at 18 px: lower id first.
    np.testing.assert_array_equal(np.asarray(g.category), [3, 5, 0])


def test_jit_vmap_once(city_view):
    s, depth, inst = city_view

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batch(inst, depth, keys, noise, mention):
        det = jax.vmap(lambda i, d, k, n: pc.detect(i, d, s, k, n, PCFG))(inst, depth, keys, noise)
        gr = jax.vmap(lambda i: pc.ground(i, s, mention, PCFG))(inst)
        return det, gr

    b = 3
    insts, depths = jnp.stack([inst] * b), jnp.stack([depth] * b)
    keys = jax.random.split(KEY, b)
    noise = NoiseParams(miss_rate=jnp.array([0.0, 0.5, 1.0]), label_noise=jnp.zeros(b),
                        image_sigma=jnp.zeros(b), pose_drift_sigma=jnp.zeros(b))
    mention = s.category > 0
    det, gr = batch(insts, depths, keys, noise, mention)
    assert det.box.shape == (b, 4, 4) and det.desc.shape == (b, 4, interface.DESC_DIM)
    assert gr.box.shape == (b, 3, 4) and gr.valid.shape == (b, 3)
    n_valid = np.asarray(det.valid).sum(-1)
    assert n_valid[0] >= 3 and n_valid[2] == 0 and n_valid[1] <= n_valid[0]
    det2, _ = batch(insts, depths, keys, noise.replace(label_noise=jnp.ones(b)), mention)
    assert np.any(np.asarray(det2.desc) != np.asarray(det.desc))
