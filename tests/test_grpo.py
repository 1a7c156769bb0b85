"""GRPO advantages, KL, clipped surrogate and loss against hand-computed numbers."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.rl import grpo


def test_discounted_returns():
    rewards = jnp.array([[1.0, 1.0], [2.0, 1.0], [3.0, 5.0]])  # [T=3, B=2]
    mask = jnp.array([[1, 1], [1, 1], [1, 0]])
    # col 0: 1 + 0.9·2 + 0.81·3 = 5.23; col 1: 1 + 0.9·1 (step 3 masked) = 1.9
    np.testing.assert_allclose(grpo.discounted_returns(rewards, mask, 0.9), [5.23, 1.9],
                               rtol=1e-6)


def test_group_advantages_hand():
    returns = jnp.array([[1.0, 2.0, 3.0, 4.0], [5.0, 5.0, 5.0, 5.0]])
    adv = np.asarray(grpo.group_advantages(returns, 1e-8))
    # μ = 2.5; population σ² = (2.25 + 0.25 + 0.25 + 2.25)/4 = 1.25 -> σ = 1.118034
    s = math.sqrt(1.25)
    np.testing.assert_allclose(adv[0], [-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s], rtol=1e-5)
    np.testing.assert_array_equal(adv[1], np.zeros(4))  # identical returns -> zeros


def test_group_advantages_stats():
    returns = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 8)) * 4.0 + 2.0
    adv = np.asarray(grpo.group_advantages(returns, 1e-8))
    np.testing.assert_allclose(adv.mean(-1), 0.0, atol=1e-5)
    np.testing.assert_allclose(adv.std(-1), 1.0, atol=1e-5)  # numpy std: population (ddof 0)


def test_categorical_kl():
    # p = (0.5, 0.5), q = (0.25, 0.75):
    # KL = 0.5 ln(0.5/0.25) + 0.5 ln(0.5/0.75) = 0.5 ln(4/3) = 0.1438410
    kl = grpo.categorical_kl(jnp.array([0.0, 0.0]), jnp.array([0.0, math.log(3.0)]))
    assert float(kl) == pytest.approx(0.5 * math.log(4.0 / 3.0), rel=1e-5)
    logits = jax.random.normal(jax.random.PRNGKey(1), (4, 6, 10)) * 3.0
    other = jax.random.normal(jax.random.PRNGKey(2), (4, 6, 10)) * 3.0
    assert np.all(np.asarray(grpo.categorical_kl(logits, other)) >= 0.0)
    np.testing.assert_allclose(grpo.categorical_kl(logits, logits), 0.0, atol=1e-6)
    # invariant to a constant shift of the logits
    np.testing.assert_allclose(grpo.categorical_kl(logits + 5.0, other),
                               grpo.categorical_kl(logits, other), atol=1e-5)


def _one(x):
    return jnp.full((1, 1, 1), x, jnp.float32)


@pytest.mark.parametrize(
    "log_ratio, adv, expected",
    [
        (0.5, 1.0, 1.2),  # ρ = e^0.5 = 1.6487 > 1.2, A > 0: min(1.6487, 1.2) = 1.2 (clipped)
        (-0.5, -1.0, -0.8),  # ρ = 0.6065 < 0.8, A < 0: min(−0.6065, −0.8) = −0.8 (clipped)
        (-0.5, 1.0, math.exp(-0.5)),  # A > 0, ρ < 1−ε: min(0.6065, 0.8) = 0.6065 (unclipped)
        (0.5, -1.0, -math.exp(0.5)),  # A < 0, ρ > 1+ε: min(−1.6487, −1.2) = −1.6487
        (0.1, 2.0, 2.0 * math.exp(0.1)),  # inside the trust region: ρA = 2.2103
    ],
)
def test_clipping(log_ratio, adv, expected):
    j = grpo.grpo_objective(_one(log_ratio), _one(0.0), jnp.full((1, 1), adv), _one(0.0),
                            _one(1.0), 0.2, 0.0)
    assert float(j) == pytest.approx(expected, rel=1e-5)


def test_per_trajectory_length_weighting():
    # A = 0 so ℓ = 0 and J = mean_i [−β/T_i Σ_t mask KL]:
    # traj 1: T_1 = 2, KL (1, 3) -> mean 2 (the masked 100s ignored);
    # traj 2: T_2 = 4, KL (2, 2, 2, 6) -> mean 3; J = −1 · (2 + 3)/2 = −2.5
    # (a token mean would give −(1+3+2+2+2+6)/6 = −2.667)
    kl = jnp.array([[[1.0, 3.0, 100.0, 100.0], [2.0, 2.0, 2.0, 6.0]]])
    mask = jnp.array([[[1, 1, 0, 0], [1, 1, 1, 1]]], jnp.float32)
    z = jnp.zeros_like(kl)
    j = grpo.grpo_objective(z, z, jnp.zeros((1, 2)), kl, mask, 0.2, 1.0)
    assert float(j) == pytest.approx(-2.5)
    # a fully masked trajectory contributes 0 (T_i = max(0, 1) = 1): (−2 + 0)/2 = −1
    mask0 = mask.at[0, 1].set(0.0)
    j0 = grpo.grpo_objective(z, z, jnp.zeros((1, 2)), kl, mask0, 0.2, 1.0)
    assert float(j0) == pytest.approx(-1.0)
    # mean over groups: a second group with J = 1 (A = 1, ρ = 1) -> (−2.5 + 1)/2 = −0.75
    kl2 = jnp.concatenate([kl, jnp.zeros_like(kl)])
    mask2 = jnp.concatenate([mask, mask])
    adv2 = jnp.array([[0.0, 0.0], [1.0, 1.0]])
    z2 = jnp.zeros_like(kl2)
    j2 = grpo.grpo_objective(z2, z2, adv2, kl2, mask2, 0.2, 1.0)
    assert float(j2) == pytest.approx(-0.75)


@pytest.fixture(scope="module")
def loss_and_grad():
    return jax.jit(jax.value_and_grad(grpo.grpo_loss, has_aux=True))


def test_grpo_loss_hand_and_grad(loss_and_grad):
    G, M, T, A = 1, 2, 3, 4
    logits = jax.random.normal(jax.random.PRNGKey(3), (G, M, T, A))
    ref = jax.random.normal(jax.random.PRNGKey(4), (G, M, T, A))
    actions = jnp.array([[[0, 1, 2], [3, 3, 1]]])
    logp_cur = jnp.take_along_axis(jax.nn.log_softmax(logits), actions[..., None], -1)[..., 0]
    logp_old = logp_cur + jnp.array([[[0.0, 0.3, -0.3], [0.1, 0.0, 0.0]]])
    adv = jnp.array([[1.0, -1.0]])
    mask = jnp.array([[[1, 1, 1], [1, 1, 0]]], jnp.float32)
    (loss, metrics), g = loss_and_grad(logits, actions, logp_old, ref, adv, mask, 0.2, 0.1)
    # The expected J by hand, in numpy (float64), ε_c = 0.2, β = 0.1.
    z, zr = np.asarray(logits, np.float64), np.asarray(ref, np.float64)
    log_p = z - z.max(-1, keepdims=True)
    log_p -= np.log(np.exp(log_p).sum(-1, keepdims=True))
    log_q = zr - zr.max(-1, keepdims=True)
    log_q -= np.log(np.exp(log_q).sum(-1, keepdims=True))
    kl = (np.exp(log_p) * (log_p - log_q)).sum(-1)  # KL(π_θ ‖ π_ref) per step, [1, 2, 3]
    # log ρ = log π_θ(a) − log π_old(a) = −(the offsets above): ρ = 1, e^−0.3, e^0.3 | e^−0.1, 1
    rho = np.exp(-np.array([[[0.0, 0.3, -0.3], [0.1, 0.0, 0.0]]]))
    # min(ρA, clip(ρ, 0.8, 1.2)A):
    #   traj 1, A = +1: min(1, 1) = 1; min(0.7408, 0.8) = 0.7408; min(1.3499, 1.2) = 1.2
    #   traj 2, A = −1: min(−0.9048, −0.9048) = −0.9048; min(−1, −1) = −1; (step 3 masked)
    ell = np.array([[[1.0, math.exp(-0.3), 1.2], [-math.exp(-0.1), -1.0, 0.0]]])
    a = np.array([1.0, -1.0])[None, :, None]
    m = np.asarray(mask, np.float64)
    np.testing.assert_allclose(np.minimum(rho * a, np.clip(rho, 0.8, 1.2) * a) * m, ell,
                               rtol=1e-12)
    per_traj = (m * (ell - 0.1 * kl)).sum(-1) / m.sum(-1)  # 1/T_i Σ_t, T = (3, 2)
    # surrogate means (1 + 0.740818 + 1.2)/3 = 0.980273 and (−0.904837 − 1)/2 = −0.952419
    np.testing.assert_allclose((m * ell).sum(-1) / m.sum(-1), [[0.980273, -0.952419]],
                               atol=1e-6)
    j = per_traj.mean()  # 1/M Σ_i, then the mean over the G = 1 group
    assert float(metrics["grpo/objective"]) == pytest.approx(j, rel=1e-5, abs=1e-6)
    assert float(loss) == pytest.approx(-j, rel=1e-5, abs=1e-6)
    assert float(metrics["grpo/kl"]) == pytest.approx((m * kl).sum() / 5, rel=1e-5)
    # ratios e^0, e^−0.3, e^0.3, e^−0.1, e^0 over the 5 valid steps;
    # |ρ − 1| > 0.2 for e^−0.3 = 0.741 and e^0.3 = 1.350 -> clip_frac 2/5
    assert float(metrics["grpo/clip_frac"]) == pytest.approx(0.4)
    r = [1.0, math.exp(-0.3), math.exp(0.3), math.exp(-0.1), 1.0]
    assert float(metrics["grpo/ratio_mean"]) == pytest.approx(sum(r) / 5, rel=1e-5)
    assert set(metrics) == {"grpo/kl", "grpo/clip_frac", "grpo/ratio_mean", "grpo/entropy",
                            "grpo/objective"}
    assert np.all(np.isfinite(np.asarray(g)))
    # the masked step gets no gradient
    np.testing.assert_array_equal(np.asarray(g)[0, 1, 2], np.zeros(A))
    assert float(metrics["grpo/entropy"]) > 0.0


def test_grpo_gradient_direction(loss_and_grad):
    # uniform policy = reference = old; one step, A = +1 for action 2:
    # a gradient-descent step on −J raises log π(2).
    logits = jnp.zeros((1, 1, 1, 3))
    actions = jnp.array([[[2]]])
    logp_old = jnp.full((1, 1, 1), -math.log(3.0))
    (loss, metrics), g = loss_and_grad(logits, actions, logp_old, logits, jnp.ones((1, 1)),
                                       jnp.ones((1, 1, 1)), 0.2, 0.1)
    # ρ = 1, KL = 0 -> J = 1
    assert float(loss) == pytest.approx(-1.0, rel=1e-5)
    # ∂(−ρ)/∂z_a = −ρ (δ_{a2} − π_a) = (1/3, 1/3, −2/3)
    np.testing.assert_allclose(np.asarray(g)[0, 0, 0], [1 / 3, 1 / 3, -2 / 3], atol=1e-5)
    assert float(metrics["grpo/kl"]) == pytest.approx(0.0, abs=1e-6)
