"""The one TextEncoder in its three configurations: parameter trees, numbers, positions.

The instruction encoder, LMEnc and CLIP's ψ_T were three classes; they are now
configurations of ``encoders.TextEncoder``. Checkpoints (and, since Flax derives every
initialiser's key from the module path, the initial values) depend on the parameter
names and shapes, which are pinned here as literals; the outputs are checked against a
float64 numpy transcription of the maths, not against the module itself.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.models import dta as D
from s2d_jax.models.encoders import TextEncoder, sinusoid_positions
from s2d_jax.rl import clip

V, D_W, HEADS, N, E = 11, 8, 2, 5, 6
TOKENS = jnp.array([3, 7, 1, 9, 4], jnp.int32)
MASK = jnp.array([True, True, True, False, False])

LN = {"scale": (D_W,), "bias": (D_W,)}


def _mha(h):
    return {**{p: {"kernel": (D_W, h, D_W // h), "bias": (h, D_W // h)}
               for p in ("query", "key", "value")},
            "out": {"kernel": (h, D_W // h, D_W), "bias": (D_W,)}}


LAYER = {"LayerNorm_0": LN, "MultiHeadDotProductAttention_0": _mha(HEADS), "LayerNorm_1": LN,
         "Dense_0": {"kernel": (2 * D_W, D_W), "bias": (D_W,)},  # W_2: the MLP's output
         "Dense_1": {"kernel": (D_W, 2 * D_W), "bias": (2 * D_W,)}}
POLICY_TREE = {"Embed_0": {"embedding": (V, D_W)}, "pos": (N, D_W),
               "TransformerLayer_0": LAYER, "LayerNorm_0": LN}
LMENC_TREE = {**POLICY_TREE, "Dense_0": {"kernel": (D_W, E), "bias": (E,)}}
# ψ_T: 4 attention heads, its one layer's sublayers at the top level
CLIP_TREE = {"embed": {"embedding": (V, D_W)}, "ln0": LN, "attn": _mha(4), "ln1": LN,
             "mlp_in": {"kernel": (D_W, 2 * D_W), "bias": (2 * D_W,)},
             "mlp_out": {"kernel": (2 * D_W, D_W), "bias": (D_W,)}, "ln2": LN,
             "proj": {"kernel": (D_W, E), "bias": (E,)}}

ENCODERS = {"policy": TextEncoder(V, D_W, HEADS), "lmenc": TextEncoder(V, D_W, HEADS, out_dim=E),
            "clip": clip.text_encoder(V, E, D_W)}
TREES = {"policy": POLICY_TREE, "lmenc": LMENC_TREE, "clip": CLIP_TREE}


def _shapes(tree):
    return jax.tree.map(lambda x: tuple(x.shape), tree)


@pytest.fixture(scope="module")
def params():
    return {name: jax.jit(enc.init)(jax.random.PRNGKey(0), TOKENS, MASK)["params"]
            for name, enc in ENCODERS.items()}


def test_sinusoid_positions_by_hand():
    # d = 4: ω = (1, 10000^(−1/2) = 0.01); row p = (sin p, cos p, sin 0.01p, cos 0.01p)
    pe = np.asarray(sinusoid_positions(3, 4))
    want = [[0, 1, 0, 1], [math.sin(1), math.cos(1), math.sin(0.01), math.cos(0.01)],
            [math.sin(2), math.cos(2), math.sin(0.02), math.cos(0.02)]]
    np.testing.assert_allclose(pe, want, atol=1e-7)
    assert pe.dtype == np.float32


@pytest.mark.parametrize("name", list(ENCODERS))
def test_parameter_trees_are_the_checkpoints(name):
    tree = jax.eval_shape(ENCODERS[name].init, jax.random.PRNGKey(0), TOKENS, MASK)["params"]
    assert _shapes(tree) == TREES[name]


def test_lmenc_inside_dta_has_the_lmenc_tree():
    m = D.DTAModule(d_h=E, key_frames=2, prompt_len=20, lm_dim=D_W, lm_layers=1,
                    num_heads=HEADS, d_sens=100.0)
    buf = D.init_history(3, E, 1)
    tree = jax.eval_shape(m.init, jax.random.PRNGKey(0), jnp.zeros(E), jnp.zeros(E), buf,
                          jnp.zeros(4), jnp.zeros((), jnp.int32))["params"]["lmenc"]
    want = dict(LMENC_TREE, Embed_0={"embedding": (D.VOCAB_SIZE, D_W)}, pos=(20, D_W))
    assert _shapes(tree) == want


def test_initial_embedding_scales(params):
    # N(0, 0.02²) for the policy and LMEnc; unit variance for ψ_T (the sinusoids' scale)
    assert np.std(params["policy"]["Embed_0"]["embedding"]) == pytest.approx(0.02, rel=0.3)
    assert np.std(params["policy"]["pos"]) == pytest.approx(0.02, rel=0.3)
    assert np.std(params["clip"]["embed"]["embedding"]) == pytest.approx(1.0, rel=0.3)


# ----------------------------------------------------------------------------- reference


def _ln(x, p):
    mu, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-6) * p["scale"] + p["bias"]


def _gelu(x):  # flax's default: the tanh approximation
    return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def _layer(x, mask, ln_a, att, ln_m, w1, w2):
    """x += MHA(LN x) over the valid keys; x += W_2 gelu(W_1 LN x)."""
    y = _ln(x, ln_a)
    q, k, v = (np.einsum("ld,dhk->lhk", y, att[n]["kernel"]) + att[n]["bias"]
               for n in ("query", "key", "value"))
    s = np.einsum("qhk,lhk->hql", q, k) / math.sqrt(q.shape[-1])
    s = np.where(mask[None, None, :], s, -np.inf)
    a = np.exp(s - s.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    o = np.einsum("hql,lhk->qhk", a, v)
    x = x + np.einsum("qhk,hkd->qd", o, att["out"]["kernel"]) + att["out"]["bias"]
    y = _ln(x, ln_m)
    h = _gelu(y @ w1["kernel"] + w1["bias"])
    return x + h @ w2["kernel"] + w2["bias"]


def _mean(x, mask):
    return x[mask].mean(0)


def _reference(name, p, tokens, mask):
    """(tokens [N, d], pooled) of each configuration, in float64."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), p)
    tokens, mask = np.asarray(tokens), np.asarray(mask)
    if name == "clip":
        x = p["embed"]["embedding"][tokens] + np.asarray(sinusoid_positions(N, D_W), np.float64)
        x = _layer(x, mask, p["ln0"], p["attn"], p["ln1"], p["mlp_in"], p["mlp_out"])
        pooled = _ln(_mean(x, mask), p["ln2"]) @ p["proj"]["kernel"] + p["proj"]["bias"]
        return x, pooled
    x = p["Embed_0"]["embedding"][tokens] + p["pos"]
    lay = p["TransformerLayer_0"]
    x = _layer(x, mask, lay["LayerNorm_0"], lay["MultiHeadDotProductAttention_0"],
               lay["LayerNorm_1"], lay["Dense_1"], lay["Dense_0"])
    x = _ln(x, p["LayerNorm_0"])
    pooled = _mean(x, mask)
    if name == "lmenc":
        pooled = pooled @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"]
    return x, pooled


@pytest.mark.parametrize("name", list(ENCODERS))
def test_outputs_match_the_maths(params, name):
    x, pooled = jax.jit(ENCODERS[name].apply)({"params": params[name]}, TOKENS, MASK)
    want_x, want_pooled = _reference(name, params[name], TOKENS, MASK)
    np.testing.assert_allclose(pooled, want_pooled, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(x)[np.asarray(MASK)], want_x[np.asarray(MASK)],
                               rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", list(ENCODERS))
def test_padded_tokens_do_not_reach_the_pooled_output(params, name):
    apply = jax.jit(ENCODERS[name].apply)
    other = TOKENS.at[3].set(0).at[4].set(10)  # new ids at the two padded positions
    a = apply({"params": params[name]}, TOKENS, MASK)[1]
    b = apply({"params": params[name]}, other, MASK)[1]
    np.testing.assert_array_equal(a, b)


def test_clip_text_is_the_normalised_clip_configuration(params):
    cp = clip.ClipParams(None, {"params": params["clip"]}, E, V, 4, D_W)
    e = clip.encode_text(cp, TOKENS, MASK)
    _, pooled = _reference("clip", params["clip"], TOKENS, MASK)
    np.testing.assert_allclose(e, pooled / np.linalg.norm(pooled), rtol=1e-4, atol=1e-5)
    assert float(jnp.linalg.norm(e)) == pytest.approx(1.0, abs=1e-5)


def test_bad_options_name_the_field():
    with pytest.raises(ValueError, match="positions"):
        TextEncoder(V, D_W, HEADS, positions="rotary").init(jax.random.PRNGKey(0), TOKENS, MASK)
    with pytest.raises(ValueError, match="clip_names"):
        TextEncoder(V, D_W, HEADS, layers=2, clip_names=True).init(
            jax.random.PRNGKey(0), TOKENS, MASK)
