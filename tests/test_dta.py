"""DTA: relevance weights α, key frames, the structured prompt and the DTA module."""

import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.models import dta as D

FAST = {"xla_backend_optimization_level": 0}  # tiny programs: compile time dominates
_jit = functools.partial(jax.jit, compiler_options=FAST)
_prompt = _jit(D.build_prompt, static_argnums=(5, 6))


def test_relevance_weights_hand_numbers():
    # query (1, 0), keys (1, 0), (0, 1), (2, 0) with the last one invalid; d = 2:
    # logits 1/√2 = 0.70711, 0 -> α = (e^0.70711, 1) / (e^0.70711 + 1)
    #                              = (2.02811, 1) / 3.02811 = (0.66976, 0.33024), 0.
    alpha = D.relevance_weights(jnp.array([1.0, 0.0]), jnp.array([[1.0, 0], [0, 1], [2, 0]]),
                                jnp.array([True, True, False]))
    np.testing.assert_allclose(alpha, [0.66976, 0.33024, 0.0], atol=1e-5)
    assert float(alpha.sum()) == pytest.approx(1.0)


def test_relevance_weights_all_invalid_is_zero():
    alpha = D.relevance_weights(jnp.ones(3), jnp.ones((4, 3)) * 1e4, jnp.zeros(4, bool))
    np.testing.assert_array_equal(alpha, np.zeros(4))


def test_select_key_frames_0_1_many():
    alpha = jnp.array([0.1, 0.5, 0.3, 0.9])
    idx, valid = D.select_key_frames(jnp.zeros(4), jnp.zeros(4, bool), 2)
    assert valid.tolist() == [False, False]
    idx, valid = D.select_key_frames(alpha, jnp.array([False, False, True, False]), 2)
    assert valid.tolist() == [True, False] and int(idx[0]) == 2  # the single frame
    # frame 3 has the largest α but is invalid: top two valid = 1 (0.5), 2 (0.3)
    idx, valid = D.select_key_frames(alpha, jnp.array([True, True, True, False]), 2)
    assert idx.tolist() == [1, 2] and valid.tolist() == [True, True]



def test_select_key_frames_breaks_near_ties_by_recency():
    # Four valid slots of a ring buffer holding frames τ = 4, 5, 6, 3 (slot order). α is
    # uniform up to float rounding (0.25 + 3e-8 in slot 1, 0.25 − 1.5e-8 in slot 3): the
    # bonus ε·(τ − 6) = 2^-20 · (−2, −1, 0, −3) ≈ (−1.9e-6, −9.5e-7, 0, −2.9e-6) outweighs
    # the rounding, so the newest frames win: slot 2 (τ 6), then slot 1 (τ 5).
    alpha = jnp.array([0.25, 0.25 + 3e-8, 0.25, 0.25 - 1.5e-8])
    step = jnp.array([4, 5, 6, 3], jnp.int32)
    mask = jnp.ones(4, bool)
    idx, valid = D.select_key_frames(alpha, mask, 2, step)
    assert idx.tolist() == [2, 1] and valid.tolist() == [True, True]
    # without the frame times the rounding decides: slot 1 (the largest), then slot 0
    assert D.select_key_frames(alpha, mask, 2)[0].tolist() == [1, 0]
    # a real difference still wins over recency: α 0.3 at the oldest frame (slot 3, τ 3)
    # scores 0.3 − 2.9e-6 > 0.25; then the newest, slot 2
    alpha = jnp.array([0.25, 0.25, 0.25, 0.3])
    assert D.select_key_frames(alpha, mask, 2, step)[0].tolist() == [3, 2]
    # an invalid slot's time is ignored: slot 2 (τ 6) masked, newest valid is slot 1 (τ 5)
    mask = jnp.array([True, True, False, True])
    alpha = jnp.array([0.25, 0.25, 0.9, 0.25])
    assert D.select_key_frames(alpha, mask, 2, step)[0].tolist() == [1, 0]

def _buffer_with_one_frame():
    buf = D.init_history(4, 2, 2)
    # frame τ = 2 at (−5, 0, 10), yaw 0; one grounding tuple: clock tower (2), blue (2),
    # φ with ϑ = 20° (left), ρ̄ = 0.1 (10 m: near), ζ̄ = 0.05 (5 m: above); slot 1 invalid.
    th = math.radians(20)
    phi = jnp.array([[math.sin(th), math.cos(th), 0.1, 0.05, 0.2], [0, 0, 0, 0, 0]])
    return D.push_history(buf, 2, jnp.array([1.0, 0.0]), jnp.array([-5.0, 0, 10, 0]),
                          jnp.array([2, 7]), jnp.array([2, 1]), phi, jnp.array([True, False]),
                          jnp.array([True, False]))


def test_push_history_ring():
    buf = _buffer_with_one_frame()
    assert buf.valid.tolist() == [False, False, True, False] and int(buf.step[2]) == 2
    for t in range(3, 7):  # slots 3, 0, 1, 2: t = 6 overwrites frame 2
        buf = D.push_history(buf, t, jnp.ones(2), jnp.zeros(4), jnp.zeros(2, int),
                             jnp.zeros(2, int), jnp.zeros((2, 5)), jnp.zeros(2, bool),
                             jnp.zeros(2, bool))
    assert buf.valid.all() and buf.step.tolist() == [4, 5, 6, 3]


def _push_scored(buf, t, h, query, recent=0):
    z = jnp.zeros
    return D.push_history(buf, t, jnp.asarray(h, jnp.float32), z(4), z(2, int), z(2, int),
                          z((2, 5)), z(2, bool), z(2, bool), query=query, recent=recent)


def test_push_history_relevance_retention_hand_numbers():
    # H = 3, query (1, 0): a frame's logit is its h's first entry.
    q = jnp.array([1.0, 0.0])
    buf = D.init_history(3, 2, 2)
    for t, h in enumerate(([2.0, 0], [5.0, 0], [1.0, 0])):  # logits 2, 5, 1 fill slots 0-2
        buf = _push_scored(buf, t, h, q)
    assert buf.step.tolist() == [0, 1, 2] and buf.valid.all()
    buf = _push_scored(buf, 3, [3.0, 0], q)  # 3 > min 1 (slot 2): replaces it
    assert buf.step.tolist() == [0, 1, 3]
    buf = _push_scored(buf, 4, [0.5, 0], q)  # 0.5 < min 2: not kept
    assert buf.step.tolist() == [0, 1, 3]
    buf = _push_scored(buf, 5, [2.0, 9.0], q)  # 2 = min 2 (slot 0): a tie goes to the new
    assert buf.step.tolist() == [5, 1, 3]
    np.testing.assert_array_equal(buf.h[0], [2.0, 9.0])


def test_relevance_retention_beside_the_newest_frames_hand_numbers():
    # H = 3, R = 1, query (1, 0): frames 0-2 (logits 2, 5, 1) fill the buffer; every new
    # frame enters, evicting the lowest-logit frame older than itself.
    q = jnp.array([1.0, 0.0])
    buf = D.init_history(3, 2, 2)
    for t, h in enumerate(([2.0, 0], [5.0, 0], [1.0, 0])):
        buf = _push_scored(buf, t, h, q, recent=1)
    buf = _push_scored(buf, 3, [0.5, 0], q, recent=1)  # evicts frame 2 (logit 1)
    assert buf.step.tolist() == [0, 1, 3]
    buf = _push_scored(buf, 4, [9.0, 0], q, recent=1)  # evicts frame 3 (0.5), now old
    assert buf.step.tolist() == [0, 1, 4]
    # R = 2 at t = 5: frame 4 is one of the newest two, so only frames 0 and 1 (logits 2,
    # 5) may go: frame 0 does, and frame 5 (logit -3) enters all the same
    buf = _push_scored(buf, 5, [-3.0, 0], q, recent=2)
    assert buf.step.tolist() == [5, 1, 4]
    # t = 6: frame 5 is protected now (logit -3, the lowest); of frames 1 and 4 (logits 5,
    # 9) frame 1 goes
    buf = _push_scored(buf, 6, [0.0, 0], q, recent=2)
    assert buf.step.tolist() == [5, 6, 4]


@pytest.mark.parametrize("recent", [0, 2])
def test_relevance_retention_keeps_the_full_historys_top_h(recent):
    """Over 40 frames, the buffer of 5 holds the newest R frames and the 5 − R highest-logit
    older frames of the episode (numpy's argsort over their logits); with R = 0 its top 5,
    so the key frames are the full history's."""
    r = np.random.RandomState(3)
    hs, qv = r.randn(40, 6).astype(np.float32), r.randn(6).astype(np.float32)
    buf, q = D.init_history(5, 6, 2), jnp.asarray(qv)
    for t in range(40):
        buf = _push_scored(buf, t, hs[t], q, recent)
        if t < 5:
            kept = list(range(t + 1))
        else:
            newest = list(range(t - recent + 1, t + 1))
            older = t - recent + 1  # frames 0 .. older - 1 compete for 5 − R slots
            kept = sorted(np.argsort(-(hs[:older] @ qv))[:5 - recent].tolist() + newest)
        assert sorted(np.asarray(buf.step)[np.asarray(buf.valid)].tolist()) == kept, t
    # the ring keeps the last 5 instead
    ring = D.init_history(5, 6, 2)
    for t in range(40):
        ring = _push_scored(ring, t, hs[t], None)
    assert sorted(np.asarray(ring.step).tolist()) == [35, 36, 37, 38, 39]


def test_history_retention_is_validated():
    from s2d_jax.configs import ModelConfig

    with pytest.raises(ValueError, match="ModelConfig.history_retention"):
        ModelConfig(history_retention="oldest")
    with pytest.raises(ValueError, match="ModelConfig.history_recent"):
        ModelConfig(history_recent=2)  # the ring keeps its last H anyway
    with pytest.raises(ValueError, match="ModelConfig.history_recent"):
        ModelConfig(history=4, history_retention="relevance", history_recent=4)
    assert ModelConfig(history_retention="relevance", history_recent=3).history_recent == 3


def test_build_prompt_and_text():
    buf = _buffer_with_one_frame()
    # now t = 5 at (10, 0, 10), yaw 0: age 3; frame 2 is 15 m behind -> dx in [−20, −10)
    # (bin 2, shown as −15), dy, dz in the centre bins, dyaw 0.
    idx, valid = D.select_key_frames(jnp.array([0, 0, 1.0, 0]), buf.valid, 2)
    tok = _prompt(buf, idx, valid, jnp.array([10.0, 0, 10, 0]), 5, 100.0, 20)
    cell = 3 * 9 + 0 * 3 + 2  # bearing "left" (3), range "near" (0), height "above" (2)
    expected = [D.BOS, D.FRAME, D.AGE0 + 2, D.DX0 + 2, D.DY0 + 4, D.DZ0 + 2, D.YAW0,
                D.CAT0 + 2, D.COL0 + 2, D.SP0 + cell, D.EOS]
    assert tok.tolist() == expected + [D.PAD] * 9
    frames = json.loads(D.prompt_to_text(tok))
    assert frames == [{"frame": -3, "pose": [-15.0, 0.0, 0.0, 0], "landmarks": [
        {"category": "clock tower", "color": "blue", "bearing": "left", "range": "near",
         "height": "above"}]}]
    # no key frame: just BOS EOS
    none = _prompt(buf, idx, jnp.zeros(2, bool), jnp.zeros(4), 5, 100.0, 20)
    assert none.tolist()[:3] == [D.BOS, D.EOS, D.PAD]
    assert D.prompt_length(2, 4) == 38  # 2 + 2 · (6 + 3 · 4)


def test_unknown_spatial_renders_unknown():
    buf = _buffer_with_one_frame()
    buf = buf.replace(g_phi_valid=jnp.zeros_like(buf.g_phi_valid))
    idx, valid = D.select_key_frames(jnp.array([0, 0, 1.0, 0]), buf.valid, 2)
    tok = _prompt(buf, idx, valid, jnp.array([10.0, 0, 10, 0]), 5, 100.0, 20)
    lm = json.loads(D.prompt_to_text(tok))[0]["landmarks"][0]
    assert lm["bearing"] == lm["range"] == lm["height"] == "unknown"


# ----------------------------------------------------------------------------- module

DH, H = 8, 4


def _module(**kw):
    return D.DTAModule(DH, 2, 40, 8, 1, 2, 100.0, **kw)


@pytest.fixture(scope="module")
def setup():
    mod = _module()
    r = np.random.RandomState(0)
    h_t, e_bar = jnp.asarray(r.randn(DH), jnp.float32), jnp.asarray(r.randn(DH), jnp.float32)
    empty = D.init_history(H, DH, 2)
    params = _jit(mod.init)(jax.random.PRNGKey(0), h_t, e_bar, empty, jnp.zeros(4), 0)
    buf = empty
    for t in range(3):
        buf = D.push_history(buf, t, jnp.asarray(r.randn(DH), jnp.float32),
                             jnp.array([2.0 * t, 0, 5, 0]), jnp.array([1, 3]), jnp.array([0, 4]),
                             jnp.asarray(r.rand(2, 5), jnp.float32), jnp.ones(2, bool),
                             jnp.array([True, t > 0]))
    return params, h_t, e_bar, empty, buf


def _ln(params, x):
    ln = params["params"]["ln"]
    return (x - x.mean()) / jnp.sqrt(x.var() + 1e-6) * ln["scale"] + ln["bias"]


def test_empty_buffer(setup):
    params, h_t, e_bar, empty, _ = setup
    h_tilde, m_t, alpha, _, valid, _, _ = _jit(_module().apply)(params, h_t, e_bar, empty,
                                                                 jnp.zeros(4), 0)
    np.testing.assert_allclose(h_tilde, _ln(params, h_t), atol=1e-5)  # zero history sum
    np.testing.assert_array_equal(m_t, np.zeros(DH))
    assert not valid.any() and float(jnp.abs(alpha).sum()) == 0.0


def test_weighted_history_and_ablations(setup):
    params, h_t, e_bar, _, buf = setup
    outs = {}
    for name, kw in (("full", {}), ("mean", {"dta": False}), ("nosg", {"sparse_grounding": False})):
        outs[name] = _jit(_module(**kw).apply)(params, h_t, e_bar, buf, jnp.zeros(4), 3)
    h_tilde, m_t, alpha, idx, valid, prompt, query = outs["full"]
    p = params["params"]
    # α = softmax((W_hᵀ W_q ē)·h_τ / √d) over the three valid frames
    q = e_bar @ p["w_q_hist"]["kernel"]
    ref_alpha = jax.nn.softmax((buf.h[:3] @ p["w_h"]) @ q / math.sqrt(DH))
    np.testing.assert_allclose(alpha[:3], ref_alpha, atol=1e-5)
    assert float(alpha[3]) == 0.0
    # the returned query gives the same logits (what relevance retention ranks frames by)
    np.testing.assert_allclose(buf.h[:3] @ query, (buf.h[:3] @ p["w_h"]) @ q / math.sqrt(DH),
                               atol=1e-5)
    v = p["w_v"]["kernel"]
    np.testing.assert_allclose(h_tilde, _ln(params, h_t + (alpha @ buf.h) @ v), atol=1e-5)
    assert valid.all() and float(jnp.abs(m_t).max()) > 0
    assert idx.tolist() == np.argsort(-np.asarray(alpha[:3]))[:2].tolist()
    # dta=False: uniform mean (1/3 each) instead of α; key frames, prompt, m_t unchanged
    h_mean, m_mean, alpha_m, idx_m, _, prompt_m, _ = outs["mean"]
    np.testing.assert_allclose(h_mean, _ln(params, h_t + buf.h[:3].mean(0) @ v), atol=1e-5)
    np.testing.assert_array_equal(alpha_m, alpha)
    np.testing.assert_array_equal(idx_m, idx)
    np.testing.assert_array_equal(prompt_m, prompt)
    np.testing.assert_allclose(m_mean, m_t, atol=1e-6)
    # sparse_grounding=False: m_t = 0, h̃ unchanged
    h_nosg, m_nosg = outs["nosg"][:2]
    np.testing.assert_array_equal(m_nosg, np.zeros(DH))
    np.testing.assert_allclose(h_nosg, h_tilde, atol=1e-6)


def test_one_frame_is_selected(setup):
    params, h_t, e_bar, empty, buf = setup
    one = jax.tree_util.tree_map(lambda e, b: e.at[0].set(b[0]), empty, buf)
    _, m_t, alpha, idx, valid, prompt, _ = _jit(_module().apply)(params, h_t, e_bar, one,
                                                                 jnp.zeros(4), 1)
    assert float(alpha[0]) == pytest.approx(1.0) and valid.tolist() == [True, False]
    assert int(idx[0]) == 0 and float(jnp.abs(m_t).max()) > 0
    assert json.loads(D.prompt_to_text(prompt))[0]["frame"] == -1


def test_history_agg_none_drops_the_history_term(setup):
    """dta=False, history_agg="none": h̃ = LN(h_t) (no history); key frames, prompt and m_t
    as with DTA."""
    params, h_t, e_bar, _, buf = setup
    full = _jit(_module().apply)(params, h_t, e_bar, buf, jnp.zeros(4), 3)
    none = _jit(_module(dta=False, history_agg="none").apply)(params, h_t, e_bar, buf,
                                                               jnp.zeros(4), 3)
    np.testing.assert_allclose(none[0], _ln(params, h_t), atol=1e-5)
    for a, b in zip(full[1:], none[1:]):
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32),
                                   atol=1e-6)


def test_history_agg_is_validated():
    from s2d_jax.configs import ModelConfig

    with pytest.raises(ValueError, match="ModelConfig.history_agg"):
        ModelConfig(dta=False, history_agg="max")
    with pytest.raises(ValueError, match="while dta=True"):
        ModelConfig(history_agg="none")
    assert ModelConfig(dta=False, history_agg="none").history_agg == "none"
