"""Learned perception in the rollout (s2d_jax/rl/perception.py): no oracle leaks into the
observation, the noise knobs reach the learned detections, the mode is validated, and the
detect stage is reproducible (what its resume relies on)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax import configs, interface
from s2d_jax.configs import NoiseParams
from s2d_jax.envs import splits
from s2d_jax.envs.nav_env import NavEnv
from s2d_jax.models import detector as det_lib
from s2d_jax.rl import detect
from s2d_jax.rl.perception import PerceptionEnv, perturb

CFG = configs.preset("smoke")
ENV_CFG, PCFG = CFG.env, CFG.env.perception
# An untrained detector scores every cell about 0.1 (heat) and 0.12 (grounding): with
# thresholds below those, proposals and Γ rows exist and every path is exercised.
DCFG = dataclasses.replace(CFG.detect, score_threshold=0.05, grounding_threshold=0.05)


@pytest.fixture(scope="module")
def params():
    return detect.init_params(jax.random.PRNGKey(7), ENV_CFG, DCFG)


@pytest.fixture(scope="module")
def episodes():
    return splits.make_split("val_unseen", 8, ENV_CFG)


def _obs_pair(params, eps_a, eps_b, noise=None):
    """Observations (reset, then one forward step) of two episode batches from the same
    keys, in learned and in oracle mode: {mode: (obs_a, obs_b)}."""
    plain = NavEnv(ENV_CFG)
    learned = PerceptionEnv(plain, params, DCFG, PCFG)
    noise = NoiseParams() if noise is None else noise
    n = eps_a.start_pose.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    noise_b = jax.tree.map(lambda x: jnp.full((n,), x, jnp.float32), noise)

    @jax.jit
    def both(eps_a, eps_b):
        out = {}
        for name, env in (("learned", learned), ("oracle", plain)):
            def run(eps, env=env):
                s0 = jax.vmap(env.reset)(keys, eps, noise_b)
                s1 = jax.vmap(env.step)(s0, jnp.ones((n,), jnp.int32))
                return s0.obs, s1.obs
            out[name] = (run(eps_a), run(eps_b))
        return out

    return jax.device_get(both(eps_a, eps_b))


def test_learned_observation_carries_no_hidden_label(params, episodes):
    """Episodes that render the same pixels but differ in what only the simulator knows —
    which objects the instruction mentions, the goal, the route and the target id — give
    the same learned observation; the oracle's Γ tells them apart."""
    scene = episodes.scene
    landmarks = scene.valid & (scene.category > 0)
    other = episodes.replace(
        mention_mask=landmarks & ~episodes.mention_mask.astype(bool),  # every other landmark
        goal=episodes.goal + jnp.array([40.0, -25.0, 3.0]),
        reference=episodes.reference[:, ::-1], target=(episodes.target + 1) % 3)
    out = _obs_pair(params, episodes, other)
    for t in range(2):  # at reset and after a step
        a, b = out["learned"][0][t], out["learned"][1][t]
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(x, y)
        assert a.proposals.valid.any() and a.grounding.valid.any()  # rows to compare
    # The oracle reads the mention mask: its Γ differs on the same pixels.
    oa, ob = out["oracle"][0][0], out["oracle"][1][0]
    np.testing.assert_array_equal(oa.rgb, ob.rgb)
    assert not (np.array_equal(oa.grounding.valid, ob.grounding.valid)
                and np.array_equal(oa.grounding.box, ob.grounding.box))


def test_zero_noise_is_the_detector_itself(params, episodes):
    """At zero noise the wrapper's rows are :func:`models.detector.perceive` of the view."""
    (s0, _), _ = _obs_pair(params, episodes, episodes)["learned"]
    fn = jax.vmap(det_lib.perceive, in_axes=(None, 0, 0, 0, None, None))
    props, gnd = jax.device_get(jax.jit(fn, static_argnums=(4, 5))(
        params, s0.rgb, s0.tokens, s0.token_mask, DCFG, PCFG))
    for x, y in zip(jax.tree.leaves((props, gnd)), jax.tree.leaves((s0.proposals, s0.grounding))):
        np.testing.assert_array_equal(x, y)


def test_each_noise_knob_changes_proposals_and_grounding(params, episodes):
    base = _obs_pair(params, episodes, episodes)["learned"][0][0]
    assert base.proposals.valid.any() and base.grounding.valid.any()

    def at(**kw):
        return _obs_pair(params, episodes, episodes, NoiseParams(**kw))["learned"][0][0]

    # miss_rate = 1: every detection is dropped, so Γ is empty too.
    miss = at(miss_rate=1.0)
    assert not miss.proposals.valid.any() and not miss.grounding.valid.any()
    np.testing.assert_array_equal(miss.proposals.box, 0)
    # label_noise = 1: the same rows (same pixels), every landmark row's category replaced
    # by another landmark category, in the proposals' descriptor and in Γ.
    flip = at(label_noise=1.0)
    np.testing.assert_array_equal(flip.proposals.valid, base.proposals.valid)
    np.testing.assert_array_equal(flip.proposals.box, base.proposals.box)
    c = interface.NUM_CATEGORIES
    v = base.proposals.valid
    cat0 = base.proposals.desc[..., :c].argmax(-1)[v]
    cat1 = flip.proposals.desc[..., :c].argmax(-1)[v]
    assert (cat0 > 0).all() and (cat1 > 0).all() and (cat1 != cat0).all()
    gv = base.grounding.valid
    np.testing.assert_array_equal(flip.grounding.valid, gv)
    assert (flip.grounding.category[gv] != base.grounding.category[gv]).all()
    # Image noise reaches the detector through the pixels.
    noisy = at(image_sigma=0.2)
    assert not np.array_equal(noisy.rgb, base.rgb)
    assert not (np.array_equal(noisy.proposals.box, base.proposals.box)
                and np.array_equal(noisy.proposals.desc, base.proposals.desc)
                and np.array_equal(noisy.grounding.box, base.grounding.box))


def test_perturb_by_hand():
    """Three rows: a landmark of category 12 (valid), a landmark of category 1 (valid), an
    invalid row. No noise: unchanged. label_noise = 1: each valid landmark gets
    c' = (c − 1 + s) mod 12 + 1 for a shift s in [1, 11], never c, always in 1..12."""
    k = 3
    props = interface.Proposals(box=jnp.array([[1, 2, 3, 4], [5, 6, 7, 8], [0, 0, 0, 0]]),
                                desc=jnp.zeros((k, interface.DESC_DIM)),
                                valid=jnp.array([True, True, False]))
    d = det_lib.Detections(proposals=props, score=jnp.array([0.9, 0.5, 0.0]),
                           cls=jnp.array([1, 1, 1], jnp.int32),
                           category=jnp.array([12, 1, 0], jnp.int32),
                           color=jnp.array([3, 0, 0], jnp.int32), query=jnp.zeros((k, 2)))
    same = perturb(d, jax.random.PRNGKey(0), 0.0, 0.0)
    np.testing.assert_array_equal(same.category, [12, 1, 0])
    np.testing.assert_array_equal(same.proposals.valid, [True, True, False])
    # desc = one-hot(category) ‖ one-hot(colour), zero for the invalid row
    np.testing.assert_array_equal(same.proposals.desc[0].nonzero()[0],
                                  [12, interface.NUM_CATEGORIES + 3])
    np.testing.assert_array_equal(same.proposals.desc[2], 0)
    for seed in range(20):
        f = perturb(d, jax.random.PRNGKey(seed), 0.0, 1.0)
        assert f.category[0] != 12 and f.category[1] != 1 and int(f.category[2]) == 0
        assert 1 <= int(f.category[0]) <= 12 and 1 <= int(f.category[1]) <= 12
    gone = perturb(d, jax.random.PRNGKey(0), 1.0, 0.0)
    np.testing.assert_array_equal(gone.proposals.valid, False)
    np.testing.assert_array_equal(gone.score, 0.0)


def test_perception_mode_is_validated():
    with pytest.raises(ValueError, match="TrainConfig.perception"):
        dataclasses.replace(CFG, perception="exact")
    assert all(configs.preset(n).perception == "learned" for n in configs.PRESET_NAMES)


def test_detect_stage_is_reproducible(smoke_config):
    """The stage retrains from its key on resume: the same key gives the same parameters
    (the preset's own 10 steps, twice)."""
    first = detect.train_detector(jax.random.PRNGKey(0), smoke_config.env,
                                  smoke_config.detect)[0]
    again = detect.train_detector(jax.random.PRNGKey(0), smoke_config.env,
                                  smoke_config.detect)[0]
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
