import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax import interface
from s2d_jax.configs import SceneConfig
from s2d_jax.envs import scene as sc
from s2d_jax.envs import semantics
from s2d_jax.envs.types import Scene

CFG = SceneConfig()  # grid 4, pitch 60, street 20, 20 landmarks, 64 objects
NUM_SCENES = 4


@pytest.fixture(scope="module")
def scenes():
    gen = jax.jit(jax.vmap(lambda k: sc.generate_scene(k, CFG)))
    keys = jax.random.split(jax.random.key(0), NUM_SCENES)
    return jax.tree.map(np.asarray, gen(keys)), gen, keys


def _one(scenes, b):
    return jax.tree.map(lambda a: a[b], scenes[0])


def test_shapes_and_layout(scenes):
    s = scenes[0]
    S = CFG.num_objects
    assert s.center.shape == (NUM_SCENES, S, 3) and s.half.shape == (NUM_SCENES, S, 3)
    assert s.category.dtype == np.int32 and s.color.dtype == np.int32 and s.valid.dtype == bool
    L = CFG.num_landmarks
    assert np.all(s.valid[:, :L]) and np.all(s.category[:, :L] >= 1)
    assert np.all(s.category[:, :L] < interface.NUM_CATEGORIES)
    assert np.all(s.color[:, :L] < semantics.NUM_LANDMARK_COLORS)
    assert np.all(s.category[:, L:] == 0)
    bld = s.valid[:, L:]
    assert np.all(s.color[:, L:][bld] >= semantics.NUM_LANDMARK_COLORS)
    # 64 lots - 20 landmark lots = 44 building rows; empty lots make some invalid.
    assert 0 < bld.sum() < NUM_SCENES * 44
    assert np.all(np.isfinite(s.center)) and np.all(s.half[~s.valid] == 0)
    h = s.half[:, L:, 2][bld] * 2
    assert np.all(h >= CFG.min_building_height) and np.all(h <= CFG.max_building_height)


def test_determinism(scenes):
    _, gen, keys = scenes
    again = gen(keys)
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(scenes[0]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    s = scenes[0]
    assert not np.allclose(s.center[0], s.center[1])


def test_boxes_inside_blocks_and_disjoint(scenes):
    s = scenes[0]
    lo, hi = s.center - s.half, s.center + s.half
    v = s.valid
    # Block index from the low corner; the box must fit in [i·60 + 10, (i+1)·60 − 10].
    i = np.floor(lo[..., :2] / CFG.pitch)
    assert np.all((lo[..., :2] >= i * CFG.pitch + 10.0 + CFG.setback - 1e-4)[v])
    assert np.all((hi[..., :2] <= (i + 1) * CFG.pitch - 10.0 - CFG.setback + 1e-4)[v])
    assert np.all((i >= 0) & (i < CFG.grid) | ~v[..., None])
    assert np.allclose(lo[..., 2][v], 0.0, atol=1e-5) and np.all(s.half[v] > 0)
    for b in range(NUM_SCENES):
        vb = v[b]
        lb, hb = lo[b][vb], hi[b][vb]
        overlap = np.all((lb[:, None] < hb[None]) & (lb[None] < hb[:, None]), axis=-1)
        np.fill_diagonal(overlap, False)
        assert not overlap.any()


def test_streets_free_at_all_altitudes(scenes):
    blocked = jax.jit(sc.segment_blocked)
    end = CFG.grid * CFG.pitch + 10.0
    # Boxes keep street_width/2 + setback = 11 m from every centre line: margin 10.9 stays free.
    for b in range(NUM_SCENES):
        s = _one(scenes, b)
        for k in range(CFG.grid + 1):
            c = k * CFG.pitch
            for z in (0.5, 20.0, 80.0):
                for p0, p1 in (((c, -10.0, z), (c, end, z)), ((-10.0, c, z), (end, c, z))):
                    assert not blocked(s, jnp.array(p0), jnp.array(p1), 10.9)
        # Sanity: a diagonal through the city at 2 m altitude does hit something.
        assert blocked(s, jnp.array([0.0, 0.0, 2.0]), jnp.array([end, end, 2.0]), 0.0)


def test_landmarks_beside_their_intersection(scenes):
    s = scenes[0]
    L = CFG.num_landmarks
    corner = np.asarray(jax.vmap(lambda x: sc.landmark_corner(x, CFG))(
        jax.tree.map(jnp.asarray, s)))
    assert corner.shape == (NUM_SCENES, CFG.num_objects, 2) and corner.dtype == np.int32
    assert np.all(corner[:, L:] == -1) and np.all((corner[:, :L] >= 0) & (corner[:, :L] <= 4))
    # The face nearest the intersection sits street_width/2 + setback = 11 m from it per axis.
    c = corner[:, :L] * CFG.pitch
    lo = s.center[:, :L, :2] - s.half[:, :L, :2]
    hi = s.center[:, :L, :2] + s.half[:, :L, :2]
    near = np.minimum(np.abs(lo - c), np.abs(hi - c))
    np.testing.assert_allclose(near, 11.0, atol=1e-3)
    assert len(sc.intersections(CFG)) == 25
    np.testing.assert_allclose(sc.intersections(CFG)[7], [60.0, 120.0])  # 7 = 1·5 + 2
    np.testing.assert_allclose(sc.city_bounds(CFG), [[-10, -10], [250, 250]])


def test_category_and_colour_coverage(scenes):
    s = scenes[0]
    lm = s.valid & (s.category > 0)
    assert len(np.unique(s.category[lm])) >= 10
    assert len(np.unique(s.color[lm])) == 8


def test_distractors_in_every_scene(scenes):
    s = scenes[0]
    for b in range(NUM_SCENES):
        lm = s.valid[b] & (s.category[b] > 0)
        cat, col = s.category[b][lm], s.color[b][lm]
        same_cat = cat[:, None] == cat[None]
        same_col = col[:, None] == col[None]
        assert np.any(same_cat & ~same_col), "no same-category/other-colour pair"
        assert np.any(same_col & ~same_cat), "no same-colour/other-category pair"
        uniq = np.asarray(sc.unique_landmark_mask(_one(scenes, b)))
        pair_counts = (same_cat & same_col).sum(1)
        np.testing.assert_array_equal(uniq[: CFG.num_landmarks], pair_counts == 1)


def _hand_scene():
    # Box 0: centre (10, 0, 5), half (1, 1, 5) -> x in [9, 11], y in [-1, 1], z in [0, 10].
    # Box 1: invalid, sits on the segments below and must be ignored.
    return Scene(center=jnp.array([[10.0, 0.0, 5.0], [3.0, 0.0, 5.0]]),
                 half=jnp.array([[1.0, 1.0, 5.0], [1.0, 1.0, 5.0]]),
                 category=jnp.zeros(2, jnp.int32), color=jnp.zeros(2, jnp.int32),
                 valid=jnp.array([True, False]))


@pytest.mark.parametrize("p0,p1,margin,expected", [
    ((0, 0, 5), (20, 0, 5), 0.0, True),  # straight through
    ((0, 3, 5), (20, 3, 5), 0.0, False),  # passes 2 m beside the y = 1 face
    ((0, 3, 5), (20, 3, 5), 2.5, True),  # inflated face at y = 3.5 > 3
    ((0, 0, 5), (8.9, 0, 5), 0.0, False),  # stops 0.1 m short of x = 9
    ((0, 0, 5), (8.9, 0, 5), 1.2, True),  # inflated face at x = 7.8
    ((10, 0, 20), (10, 0, 12), 0.0, False),  # vertical, stays above the top z = 10
    ((10, 0, 20), (10, 0, 9), 0.0, True),  # vertical, ends inside
    ((0, -5, 12), (20, 5, 8), 0.0, True),  # diagonal: at x = 10, y = 0, z = 10 (top face)
    ((0, -5, 13), (20, 5, 9), 0.0, False),  # same but 1 m higher: z = 11 at x = 10
    ((10, 0, 5), (10, 0, 5), 0.0, True),  # degenerate segment inside the box
])
def test_segment_blocked_hand_made(p0, p1, margin, expected):
    got = sc.segment_blocked(_hand_scene(), jnp.array(p0, jnp.float32),
                             jnp.array(p1, jnp.float32), margin)
    assert bool(got) is expected


def test_point_in_boxes():
    s = _hand_scene()
    assert bool(sc.point_in_boxes(s, jnp.array([10.5, 0.5, 9.0])))
    assert not bool(sc.point_in_boxes(s, jnp.array([11.5, 0.0, 5.0])))
    assert bool(sc.point_in_boxes(s, jnp.array([11.5, 0.0, 5.0]), 0.6))  # 11 + 0.6 > 11.5
    assert not bool(sc.point_in_boxes(s, jnp.array([3.0, 0.0, 5.0])))  # invalid box


def test_bad_config():
    with pytest.raises(ValueError, match="num_landmarks"):
        sc.generate_scene(jax.random.key(0), dataclasses.replace(CFG, num_landmarks=65))
    with pytest.raises(ValueError, match="num_objects"):
        sc.generate_scene(jax.random.key(0), dataclasses.replace(CFG, num_objects=10))
    with pytest.raises(ValueError, match="landmark_distractor_frac"):
        sc.generate_scene(jax.random.key(0),
                          dataclasses.replace(CFG, landmark_distractor_frac=1.5))
