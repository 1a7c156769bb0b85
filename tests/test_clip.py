"""ψ_I / ψ_T encoders, the InfoNCE loss, checkpoints and the rendered dataset."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from s2d_jax.configs import ClipConfig
from s2d_jax.rl import clip

CFG = ClipConfig(d_embed=16, image_width=8, text_width=16)
VOCAB, HW, N = 12, (8, 8), 4


@pytest.fixture(scope="module")
def params():
    return clip.init_clip(jax.random.PRNGKey(0), CFG, VOCAB, HW, N)


def _synthetic(key, b=16, classes=6):
    """Views of one solid colour per class + noise; caption "<bos> class-word"."""
    k_c, k_n = jax.random.split(key)
    c = jax.random.randint(k_c, (b,), 0, classes)
    colours = jax.random.uniform(jax.random.PRNGKey(7), (classes, 3))
    images = jnp.clip(colours[c][:, None, None, :]
                      + 0.05 * jax.random.normal(k_n, (b, *HW, 3)), 0, 1)
    tokens = jnp.zeros((b, N), jnp.int32).at[:, 0].set(1).at[:, 1].set(c + 2)
    masks = jnp.zeros((b, N), bool).at[:, :2].set(True)
    return images, tokens, masks


_enc_img = jax.jit(jax.vmap(clip.encode_image, in_axes=(None, 0)))
_enc_txt = jax.jit(jax.vmap(clip.encode_text, in_axes=(None, 0, 0)))


def test_encoders_normalised_and_vmappable(params):
    images, tokens, masks = _synthetic(jax.random.PRNGKey(1), b=3)
    img = _enc_img(params, images)
    txt = _enc_txt(params, tokens, masks)
    assert img.shape == (3, CFG.d_embed) and txt.shape == (3, CFG.d_embed)
    np.testing.assert_allclose(np.linalg.norm(img, axis=-1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(txt, axis=-1), 1.0, rtol=1e-5)
    # single example = row of the batch
    np.testing.assert_allclose(jax.jit(clip.encode_image)(params, images[1]), img[1], atol=1e-5)
    # padded tokens do not change the text embedding; "a b" vs "b a" differ (positions)
    t = jnp.stack([tokens[0], tokens[0].at[3].set(9), jnp.array([1, 3, 4, 0]),
                   jnp.array([1, 4, 3, 0])])
    m = jnp.stack([masks[0], masks[0], jnp.array([1, 1, 1, 0], bool),
                   jnp.array([1, 1, 1, 0], bool)])
    e = _enc_txt(params, t, m)
    np.testing.assert_allclose(e[1], e[0], atol=1e-5)
    assert float(jnp.max(jnp.abs(e[2] - e[3]))) > 1e-4


def test_info_nce_hand():
    # B = 2, img = txt = I: logits = [[1, 0], [0, 1]] / τ, τ = 1; each row's CE is
    # −log(e / (e + 1)) = log(1 + e^{−1}) = 0.3132617 in both directions.
    ones = jnp.ones((2, 2), bool)
    loss, m = clip.info_nce(jnp.eye(2), jnp.eye(2), jnp.array([[1, 2], [1, 3]]), ones, 1.0)
    assert float(loss) == pytest.approx(math.log(1 + math.exp(-1)), rel=1e-5)
    assert float(m["clip/acc_i2t"]) == 1.0
    # τ = 0.5: logits [[2, 0], [0, 2]] -> log(1 + e^{−2}) = 0.1269280
    loss, _ = clip.info_nce(jnp.eye(2), jnp.eye(2), jnp.array([[1, 2], [1, 3]]), ones, 0.5)
    assert float(loss) == pytest.approx(math.log(1 + math.exp(-2)), rel=1e-5)
    # identical captions are both positives, target (½, ½):
    # CE = −½ log(e/(e+1)) − ½ log(1/(e+1)) = log(1 + e) − ½ = 0.8132617
    loss, _ = clip.info_nce(jnp.eye(2), jnp.eye(2), jnp.array([[1, 2], [1, 2]]), ones, 1.0)
    assert float(loss) == pytest.approx(math.log(1 + math.e) - 0.5, rel=1e-5)
    # padding beyond the mask does not make captions differ
    same = clip._same_text(jnp.array([[1, 2], [1, 5]]), jnp.array([[1, 0], [1, 0]], bool))
    assert bool(jnp.all(same))


def test_clip_loss_decreases(params):
    opt = optax.adam(1e-2)

    @jax.jit
    def step(p, s, key):
        (loss, m), g = jax.value_and_grad(clip.clip_loss, has_aux=True)(
            p, *_synthetic(key), 0.1)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    p, s = params, opt.init(params)
    key = jax.random.PRNGKey(2)  # same batch every step: loss must go down
    losses = []
    for _ in range(8):
        p, s, loss = step(p, s, key)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert losses[-1] < losses[0] - 0.2, losses


def test_save_load_round_trip(params, tmp_path):
    path = clip.save_clip(str(tmp_path / "clip"), params)
    restored = clip.load_clip(path, params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(restored), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert a.dtype == b.dtype
    assert restored.embed_dim == params.embed_dim


def test_load_errors_name_the_path(params, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing_ckpt"):
        clip.load_clip(str(tmp_path / "missing_ckpt"), params)
    path = clip.save_clip(str(tmp_path / "ck"), params)
    # another configuration: a different embedding size (only the static field differs,
    # which is what load_clip compares first)
    with pytest.raises(ValueError, match=r"ck.*embed_dim"):
        clip.load_clip(path, params.replace(embed_dim=8))
    # same sizes, different parameter shapes -> the first differing entry is named
    bad = params.replace(image=jax.tree.map(lambda x: x[..., :1], params.image))
    with pytest.raises(ValueError, match=r"ck.*\['image'\]"):
        clip.load_clip(path, bad)


def test_bad_config():
    with pytest.raises(ValueError, match="text_width"):
        clip.init_clip(jax.random.PRNGKey(0), ClipConfig(text_width=10), VOCAB, HW, N)
    with pytest.raises(ValueError, match="ClipConfig.compute_dtype must be one of"):
        ClipConfig(compute_dtype="float16")


def test_bfloat16_image_encoder_close_to_float32(params):
    """The reward's bf16 ψ_I: float32 output, unit norm, within bf16 rounding of float32."""
    images, _, _ = _synthetic(jax.random.PRNGKey(3), b=4)
    img32 = _enc_img(params, images)
    img16 = jax.jit(jax.vmap(lambda p, x: clip.encode_image(p, x, "bfloat16"),
                             in_axes=(None, 0)))(params, images)
    assert img16.dtype == jnp.float32
    np.testing.assert_allclose(np.linalg.norm(img16, axis=-1), 1.0, rtol=1e-5)
    # bf16 keeps 8 significant bits (relative error 2^-9 ≈ 0.002 a rounding); through 4
    # convolutions the embeddings must still agree to a cosine of 0.999, yet not bit for bit
    cos = np.sum(np.asarray(img16) * np.asarray(img32), axis=-1)
    assert np.all(cos > 0.999), cos
    assert not np.array_equal(np.asarray(img16), np.asarray(img32))


# ----------------------------------------------------------------------------- dataset


def test_visible_landmarks_hand():
    from s2d_jax.envs.types import Scene

    scene = Scene(center=jnp.zeros((3, 3)), half=jnp.ones((3, 3)),
                  category=jnp.array([2, 0, 5]), color=jnp.array([0, 9, 1]),
                  valid=jnp.array([True, True, False]))
    # object 0 (landmark): 5 px; object 1 (building): 6 px; object 2 (invalid): 5 px
    inst = jnp.full((4, 4), -1).at[0, :].set(0).at[1, 0].set(0).at[2, :].set(1)
    inst = inst.at[3, :2].set(1).at[1, 1:].set(2).at[3, 2:].set(2)
    np.testing.assert_array_equal(clip.visible_landmarks(scene, inst, 4), [True, False, False])
    np.testing.assert_array_equal(clip.visible_landmarks(scene, inst, 6), [False, False, False])


@pytest.fixture(scope="module")
def views():
    from s2d_jax.configs import EnvConfig

    env = EnvConfig()
    out = jax.jit(clip._views, static_argnums=(1, 2, 3, 4))(jax.random.PRNGKey(3), env, 8, 4,
                                                             "val_unseen")
    return env, jax.tree.map(np.asarray, out)


def test_make_clip_batch(views):
    from s2d_jax import interface
    from s2d_jax.envs import language

    env, (images, tokens, masks, n_vis) = views
    assert images.shape == (8, env.camera.height, env.camera.width, 3)
    assert tokens.shape == masks.shape == (8, env.task.max_tokens)
    assert images.min() >= 0.0 and images.max() <= 1.0
    vocab = language.default_vocabulary()
    # Every visible landmark fits the description: at most 3 prefix words ("you can see"),
    # 4 tokens for the first "<article> <colour> <category>" (categories of up to 2 words),
    # 5 for each further one ("and" first), BOS and EOS: 3 + 4 + 5 (k − 1) + 2 <= 48 for
    # k <= 8 landmarks.
    assert env.task.max_tokens == 48 and n_vis.max() <= 8, n_vis
    assert n_vis.max() >= 2, n_vis  # the batch has views with several landmarks
    colours = set(interface.COLORS)
    for i in range(8):
        text = vocab.decode(tokens[i], masks[i])
        # "only plain buildings" exactly when no landmark is visible
        assert (text == "only plain buildings") == (n_vis[i] == 0), text
        # one "<article> <colour> <category>" phrase per visible landmark, none dropped
        words = text.split()
        assert n_vis[i] == 0 or text.count(" and ") == n_vis[i] - 1, (text, n_vis[i])
        phrases = sum(w in ("a", "an") and nxt in colours for w, nxt in zip(words, words[1:]))
        assert phrases == n_vis[i] or n_vis[i] == 0, (text, n_vis[i])
        assert int(masks[i].sum()) == len(words) + 2, text  # BOS, the words, EOS
    with pytest.raises(ValueError, match="split"):
        clip.make_clip_batch(jax.random.PRNGKey(0), env, 2, split="dev")


def test_view_pose_in_a_street():
    from s2d_jax.configs import EnvConfig
    from s2d_jax.envs import splits

    env = EnvConfig()
    sc = env.scene

    def pose(k):
        return clip.sample_view_pose(k, splits.scene_from_seed(0, env), env)

    poses = np.asarray(jax.jit(jax.vmap(pose))(jax.random.split(jax.random.PRNGKey(0), 64)))
    off = lambda c: np.abs(c - np.round(c / sc.pitch) * sc.pitch)  # distance to a centre line
    in_street = (off(poses[:, 0]) <= 0.3 * sc.street_width + 1e-4) | (
        off(poses[:, 1]) <= 0.3 * sc.street_width + 1e-4)
    assert in_street.all()
    assert (poses[:, 2] >= env.task.altitude_min).all()
    assert (poses[:, 2] <= env.task.altitude_max).all()


def test_retrieval_beats_chance_tenfold():
    """Slow (≈ 30-60 s): a short training run must reach >= 10x chance on unseen scenes."""
    from s2d_jax.configs import EnvConfig

    env = EnvConfig()  # 32x32 views
    params, metrics = clip.train_clip(jax.random.PRNGKey(0), env,
                                      ClipConfig(steps=150, batch=64))
    assert metrics["clip/loss"] < metrics["clip/loss_first"]
    n = 32
    acc = float(clip.retrieval_accuracy(params, jax.random.PRNGKey(1), env, n, "val_unseen",
                                        repeats=4))
    assert acc >= 10.0 / n, acc
