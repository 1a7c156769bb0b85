"""φ (spatial encoding) and the grounded current-view feature f̂ against hand numbers."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.models import grounding as G

FOV, D_SENS = 90.0, 100.0
FAST = {"xla_backend_optimization_level": 0}  # tiny programs: compile time dominates
_jit = functools.partial(jax.jit, compiler_options=FAST)
_phi = _jit(G.spatial_encoding, static_argnums=(2, 3, 4))
_phi_batch = _jit(G.spatial_encoding_batch, static_argnums=(2, 3, 4))


def _depth(h, w, box, value):
    d = np.zeros((h, w), np.float32)
    u0, v0, u1, v1 = box
    d[v0:v1, u0:u1] = value
    return jnp.asarray(d)


def test_centred_box_bearing_zero():
    # 8x8, fov 90 -> f = 4 / tan 45° = 4, principal point (4, 4); box [2, 6) x [2, 6) has
    # its centre (4, 4) on the optical axis. d̃ = 10 -> body (10, 0, 0):
    # ϑ = 0 -> [sin, cos] = [0, 1]; ρ̄ = 10/100 = 0.1; ζ̄ = 0; ᾱ = sqrt(16/64) = 0.5.
    box = (2, 2, 6, 6)
    p, valid = _phi(jnp.array(box), _depth(8, 8, box, 10.0), FOV, D_SENS)
    assert bool(valid)
    np.testing.assert_allclose(p, [0.0, 1.0, 0.1, 0.0, 0.5], atol=1e-6)


def test_off_centre_box_right_third():
    # 12x12, f = 6, c = (6, 6); box u in [8, 12) (the right third), v in [4, 8): centre
    # (10, 6). x_c = d (10 − 6)/6 = 2d/3 to the right -> y_body = −2d/3, x_body = d.
    # ϑ = −atan(2/3) = −0.58800 rad: sin = −0.55470, cos = 0.83205.
    # d = 10: range = sqrt(10² + 6.6667²) = 12.0185 -> ρ̄ = 0.120185; ζ̄ = 0;
    # ᾱ = sqrt(4·4 / 144) = 1/3.
    box = (8, 4, 12, 8)
    p, valid = _phi(jnp.array(box), _depth(12, 12, box, 10.0), FOV, D_SENS)
    th = -math.atan(2.0 / 3.0)
    assert bool(valid)
    np.testing.assert_allclose(p, [math.sin(th), math.cos(th), 0.120185, 0.0, 1.0 / 3.0],
                               atol=1e-5)
    assert float(p[0]) == pytest.approx(-0.55470, abs=1e-5)


def test_box_above_centre_vertical_offset():
    # 8x8, box u in [3, 5), v in [0, 2): centre (4, 1) -> y_c = d (1 − 4)/4 = −0.75 d (up).
    # pitch 0: z_body = −y_c = 7.5 for d = 10 -> ζ̄ = 0.075; x_body = 10 -> ρ̄ = 0.1;
    # ᾱ = sqrt(2·2/64) = 0.25.
    box = (3, 0, 5, 2)
    p, _ = _phi(jnp.array(box), _depth(8, 8, box, 10.0), FOV, D_SENS)
    np.testing.assert_allclose(p, [0.0, 1.0, 0.1, 0.075, 0.25], atol=1e-6)


def test_pitch_down_centred_box():
    # pitch 30° down: the optical axis is (cos 30°, 0, −sin 30°) in the body frame; a point
    # on it at planar depth 10 is at (8.6603, 0, −5) -> ρ̄ = 0.086603, ζ̄ = −0.05.
    box = (2, 2, 6, 6)
    p, _ = _phi(jnp.array(box), _depth(8, 8, box, 10.0), FOV, D_SENS,
                              30.0)
    np.testing.assert_allclose(p, [0.0, 1.0, 0.086603, -0.05, 0.5], atol=1e-6)


def test_median_of_valid_depths_only():
    # centred 2x2 box on an 8x8 image with depths {1, 2, 3, 0 (no return)}: the median of
    # the valid {1, 2, 3} is 2 -> ρ̄ = 0.02. With {1, 2, 3, 200 (≥ d_sens)} likewise;
    # with {1, 2, 3, 4} the even-count median is (2 + 3)/2 = 2.5 -> ρ̄ = 0.025.
    box = jnp.array([3, 3, 5, 5])
    for vals, rho in (([1, 2, 3, 0], 0.02), ([1, 2, 3, 200], 0.02), ([1, 2, 3, 4], 0.025)):
        d = np.full((8, 8), 7.0, np.float32)  # outside the box: ignored
        d[3:5, 3:5] = np.array(vals, np.float32).reshape(2, 2)
        p, valid = _phi(box, jnp.asarray(d), FOV, D_SENS)
        assert bool(valid)
        assert float(p[2]) == pytest.approx(rho, abs=1e-7)


def test_box_without_valid_depth_is_invalid():
    box = (2, 2, 6, 6)
    for value in (0.0, 150.0):  # no return / beyond the sensor range
        p, valid = _phi(jnp.array(box), _depth(8, 8, box, value), FOV, D_SENS)
        assert not bool(valid)
        np.testing.assert_array_equal(p, np.zeros(5))


def test_batch_matches_numpy_median():
    rng = np.random.RandomState(0)
    depth = rng.uniform(0, 130, (12, 16)).astype(np.float32)
    depth[rng.rand(12, 16) < 0.3] = 0.0
    boxes = np.array([[0, 0, 16, 12], [3, 2, 9, 7], [5, 5, 6, 6], [10, 1, 15, 11], [4, 4, 4, 9]])
    p, valid = _phi_batch(jnp.asarray(boxes), jnp.asarray(depth), FOV, D_SENS)
    for i, (u0, v0, u1, v1) in enumerate(boxes):
        vals = depth[v0:v1, u0:u1]
        vals = vals[(vals > 0) & (vals < D_SENS)]
        assert bool(valid[i]) == (vals.size > 0)
        if vals.size:
            med = float(np.median(vals))
            f = 8.0  # 16 / 2 / tan 45°
            x, y = med, -med * ((u0 + u1) / 2 - 8) / f
            assert float(p[i, 2]) == pytest.approx(math.hypot(x, y) / D_SENS, rel=1e-5)
        single, _ = _phi(jnp.asarray(boxes[i]), jnp.asarray(depth), FOV, D_SENS)
        np.testing.assert_allclose(single, p[i], atol=1e-6)


@pytest.mark.parametrize("decimals", [3, 0])  # 0: many equal depths (ties at the median)
def test_box_median_equals_numpy_with_ties_and_even_counts(decimals):
    from s2d_jax.models.grounding import _box_median_depth

    rng = np.random.RandomState(1)
    depth = np.round(rng.uniform(-5, 130, (32, 32)), decimals).astype(np.float32)
    depth[rng.rand(32, 32) < 0.3] = 0.0  # no return; negatives and >= D_SENS are invalid too
    u0, v0 = rng.randint(0, 32, 40), rng.randint(0, 32, 40)
    boxes = np.stack([u0, v0, np.minimum(32, u0 + rng.randint(0, 20, 40)),
                      np.minimum(32, v0 + rng.randint(0, 20, 40))], 1)
    med, n = _box_median_depth(jnp.asarray(boxes), jnp.asarray(depth), D_SENS)
    for i, (a, b, c, d) in enumerate(boxes):
        vals = depth[b:d, a:c]
        vals = vals[(vals > 0) & (vals < D_SENS)]
        assert int(n[i]) == vals.size
        assert float(med[i]) == (float(np.median(vals)) if vals.size else 0.0)  # exact


@pytest.mark.parametrize("hw", [(7, 5), (1, 1), (3, 40)])
def test_box_median_when_blocks_are_padded(hw):
    # the sorted pixels are cut into blocks of isqrt(P − 1) + 1: 35 pixels -> 6 blocks of 6
    # (one padded slot), 1 pixel -> one block of 1, 120 pixels -> 11 blocks of 11 (one padded)
    from s2d_jax.models.grounding import _box_median_depth

    h, w = hw
    rng = np.random.RandomState(2)
    depth = np.round(rng.uniform(-5, 130, (h, w)), 1).astype(np.float32)
    u0, v0 = rng.randint(0, w, 30), rng.randint(0, h, 30)
    boxes = np.stack([u0, v0, np.minimum(w, u0 + rng.randint(0, w + 1, 30)),
                      np.minimum(h, v0 + rng.randint(0, h + 1, 30))], 1)
    boxes[0] = [0, 0, w, h]  # the whole image
    med, n = _box_median_depth(jnp.asarray(boxes), jnp.asarray(depth), D_SENS)
    for i, (a, b, c, d) in enumerate(boxes):
        vals = depth[b:d, a:c]
        vals = vals[(vals > 0) & (vals < D_SENS)]
        assert int(n[i]) == vals.size
        assert float(med[i]) == (float(np.median(vals)) if vals.size else 0.0)


# ----------------------------------------------------------------------------- module

D, K, DO = 16, 3, 6


@pytest.fixture(scope="module")
def module_and_params():
    mod = G.GroundingModule(D)
    args = (jnp.ones(D), jnp.ones(D), jnp.zeros((K, DO)), jnp.zeros((K, 5)),
            jnp.ones(K, bool), jnp.ones(K, bool))
    params = _jit(mod.init)(jax.random.PRNGKey(0), *args)
    return mod, params


def _inputs(seed=1):
    r = np.random.RandomState(seed)
    f = lambda *s: jnp.asarray(r.randn(*s), jnp.float32)  # noqa: E731
    return f(D), f(D), f(K, DO), f(K, 5)


def _ln_wg(params, f_base):
    p = params["params"]
    x = f_base @ p["w_g"]["kernel"]
    mu, var = x.mean(), x.var()
    return (x - mu) / jnp.sqrt(var + 1e-6) * p["ln"]["scale"] + p["ln"]["bias"]


def test_no_proposals_gives_ln_wg_fbase(module_and_params):
    mod, params = module_and_params
    f_base, e_bar, desc, p = _inputs()
    none = jnp.zeros(K, bool)
    f_hat, eta = _jit(mod.apply)(params, f_base, e_bar, desc, p, jnp.ones(K, bool), none)
    np.testing.assert_allclose(f_hat, _ln_wg(params, f_base), atol=1e-5)
    np.testing.assert_array_equal(eta, np.zeros(K))
    # with proposals the object residual changes f̂; η sums to 1 over the valid ones
    some = jnp.array([True, False, True])
    f_hat2, eta2 = mod.apply(params, f_base, e_bar, desc, p, jnp.ones(K, bool), some)
    assert float(jnp.max(jnp.abs(f_hat2 - f_hat))) > 1e-3
    assert float(eta2.sum()) == pytest.approx(1.0, abs=1e-6) and float(eta2[1]) == 0.0


def test_semantic_enhancement_off(module_and_params):
    _, params = module_and_params
    f_base, e_bar, desc, p = _inputs()
    off = G.GroundingModule(D, semantic_enhancement=False)
    f_hat, _ = off.apply(params, f_base, e_bar, desc, p, jnp.ones(K, bool), jnp.ones(K, bool))
    np.testing.assert_allclose(f_hat, _ln_wg(params, f_base), atol=1e-5)


def test_invalid_depth_uses_unknown_embedding(module_and_params):
    mod, params = module_and_params
    f_base, e_bar, desc, p = _inputs()
    pv = jnp.array([True, False, True])
    valid = jnp.ones(K, bool)
    a, _ = mod.apply(params, f_base, e_bar, desc, p, pv, valid)
    b, _ = mod.apply(params, f_base, e_bar, desc, p.at[1].set(99.0), pv, valid)
    np.testing.assert_allclose(a, b, atol=1e-6)  # p of proposal 1 is ignored ...
    bumped = jax.tree_util.tree_map(lambda x: x, params)
    bumped["params"]["unknown_spatial"] = params["params"]["unknown_spatial"] + 1.0
    c, _ = mod.apply(bumped, f_base, e_bar, desc, p, pv, valid)
    assert float(jnp.max(jnp.abs(c - a))) > 1e-4  # ... the learned embedding replaces it
