"""Frozen image–text encoder pair ψ_I, ψ_T of the semantic reward (stands in for CLIP).

Both towers map to L2-normalised [E] embeddings so that cos(ψ_I(I), ψ_T(L)) is a dot
product (paper Eq. r_sem and s_vis). They are trained here from scratch with a
symmetric InfoNCE loss on rendered views paired with generated descriptions of the
landmarks they show (:func:`make_clip_batch`), then frozen.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from s2d_jax.configs import ClipConfig, EnvConfig
from s2d_jax.envs import camera, language, splits
from s2d_jax.models.encoders import DTYPES, TextEncoder


def _l2n(x: jnp.ndarray) -> jnp.ndarray:
    return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-6)


class ImageEncoder(nn.Module):
    """ψ_I: small CNN, rgb [..., H, W, 3] in [0, 1] -> L2-normalised [..., E].

    ``dtype`` is the convolutions' compute dtype (parameters stay float32); the pooled
    features, the head and the normalisation are float32 whatever it is.
    """

    embed_dim: int
    width: int = 16
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, rgb):
        x = (rgb * 2.0 - 1.0).astype(self.dtype)
        pooled = []
        for i, (ch, stride) in enumerate([(1, 1), (2, 2), (4, 2), (4, 2)]):
            x = nn.relu(nn.Conv(self.width * ch, (3, 3), strides=stride, dtype=self.dtype,
                                name=f"conv{i}")(x))
            # multi-scale pooling: max finds small salient landmarks (a few pixels) already
            # in the early layers, mean summarises the layout
            pooled += [jnp.max(x, axis=(-3, -2))] + ([jnp.mean(x, axis=(-3, -2))] if i == 3 else [])
        x = jnp.concatenate(pooled, -1).astype(jnp.float32)
        x = nn.relu(nn.Dense(2 * self.embed_dim, name="fc")(nn.LayerNorm(name="ln")(x)))
        return _l2n(nn.Dense(self.embed_dim, name="proj")(x))


TEXT_HEADS = 4  # attention heads of ψ_T


def text_encoder(vocab_size: int, embed_dim: int, width: int) -> TextEncoder:
    """ψ_T: token embedding + sinusoid positions + 1 self-attention block, masked mean,
    LN, projection to [E] (L2-normalised by :func:`encode_text`).

    The attention layer binds colour words to the category word they qualify (a bag of
    words could not tell "red fountain, blue stadium" from its swap). Token embeddings
    have unit variance, the scale of the sinusoid positions.
    """
    return TextEncoder(vocab_size, width, TEXT_HEADS, layers=1, out_dim=embed_dim,
                       embed_std=1.0, positions="sinusoid", norm_pooled=True,
                       clip_names=True)


@struct.dataclass
class ClipParams:
    """Parameters of ψ_I (``image``) and ψ_T (``text``); the sizes are static fields."""

    image: Any
    text: Any
    embed_dim: int = struct.field(pytree_node=False)
    vocab_size: int = struct.field(pytree_node=False)
    image_width: int = struct.field(pytree_node=False)
    text_width: int = struct.field(pytree_node=False)


def _modules(params: ClipParams, dtype: str = "float32") -> tuple[ImageEncoder, TextEncoder]:
    return (ImageEncoder(params.embed_dim, params.image_width, DTYPES[dtype]),
            text_encoder(params.vocab_size, params.embed_dim, params.text_width))


def init_for(key, env_cfg: EnvConfig, cfg: ClipConfig) -> ClipParams:
    """Fresh parameters for the env's views, vocabulary and instruction length (also the
    restore target of a checkpoint: the one place the encoder's shapes come from)."""
    cam = env_cfg.camera
    return init_clip(key, cfg, language.default_vocabulary().size, (cam.height, cam.width),
                     env_cfg.task.max_tokens)


def init_clip(key, cfg: ClipConfig, vocab_size: int, image_hw: tuple[int, int],
              num_tokens: int) -> ClipParams:
    """Fresh parameters for images [H, W, 3] and token sequences [N] over ``vocab_size`` ids."""
    for name in ("d_embed", "image_width", "text_width"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"ClipConfig.{name}={getattr(cfg, name)} must be positive")
    if cfg.text_width % TEXT_HEADS:
        raise ValueError(f"ClipConfig.text_width={cfg.text_width} must be a multiple of "
                         f"the {TEXT_HEADS} attention heads")
    if vocab_size < 2:
        raise ValueError(f"vocab_size must be >= 2, got {vocab_size}")
    shell = ClipParams(None, None, cfg.d_embed, vocab_size, cfg.image_width, cfg.text_width)
    img_mod, txt_mod = _modules(shell)
    k_i, k_t = jax.random.split(key)
    img = jax.jit(img_mod.init)(k_i, jnp.zeros((*image_hw, 3)))
    txt = jax.jit(txt_mod.init)(k_t, jnp.zeros((num_tokens,), jnp.int32),
                                jnp.ones((num_tokens,), bool))
    return shell.replace(image=img, text=txt)


def encode_image(params: ClipParams, rgb, compute_dtype: str = "float32") -> jnp.ndarray:
    """ψ_I(I): rgb [H, W, 3] in [0, 1] -> L2-normalised float32 [E].

    ``compute_dtype`` ("float32" | "bfloat16") is that of the convolutions only
    (:class:`ImageEncoder`); training always uses float32.
    """
    chex.assert_rank(rgb, 3)
    return _modules(params, compute_dtype)[0].apply(params.image, rgb)


def encode_text(params: ClipParams, tokens, mask) -> jnp.ndarray:
    """ψ_T(L): tokens [N] int32, mask [N] bool -> L2-normalised [E]."""
    chex.assert_rank([tokens, mask], 1)
    return _l2n(_modules(params)[1].apply(params.text, tokens, mask)[1])


def clip_loss(params: ClipParams, images, tokens, masks, temperature):
    """Symmetric InfoNCE over a batch: images [B, H, W, 3], tokens/masks [B, N].

    Pairs whose descriptions are token-identical are all positives (the targets of a
    row are spread uniformly over them), so repeated captions are not pushed apart.
    """
    chex.assert_rank(images, 4)
    chex.assert_equal_shape([tokens, masks])
    img = jax.vmap(encode_image, in_axes=(None, 0))(params, images)
    txt = jax.vmap(encode_text, in_axes=(None, 0, 0))(params, tokens, masks)
    return info_nce(img, txt, tokens, masks, temperature)


def info_nce(img, txt, tokens, masks, temperature):
    """Symmetric InfoNCE of embeddings img, txt [B, E] (captions tokens/masks [B, N])."""
    logits = img @ txt.T / temperature  # [B, B]
    same = _same_text(tokens, masks).astype(jnp.float32)
    target = same / jnp.sum(same, axis=-1, keepdims=True)
    loss_i2t = optax.softmax_cross_entropy(logits, target).mean()
    loss_t2i = optax.softmax_cross_entropy(logits.T, target).mean()
    loss = 0.5 * (loss_i2t + loss_t2i)
    hit = jnp.take_along_axis(same, jnp.argmax(logits, -1)[:, None], -1)[:, 0]
    metrics = {"clip/loss": loss, "clip/acc_i2t": hit.mean(),
               "clip/pos_cos": jnp.mean(jnp.sum(img * txt, -1))}
    return loss, metrics


def _same_text(tokens, masks) -> jnp.ndarray:
    """[B, B] bool: descriptions i and j are identical (same valid tokens)."""
    t = jnp.where(masks, tokens, -1)
    return jnp.all(t[:, None, :] == t[None, :, :], axis=-1)


# ----------------------------------------------------------------------------- dataset

_MAX_IMAGE_SIGMA = 0.03  # training views get Gaussian RGB noise σ ~ U[0, 0.03]


def sample_view_pose(key, scene, env_cfg: EnvConfig) -> jnp.ndarray:
    """Pose [4] in a street at flight altitude, looking along it or toward a landmark.

    Street centre lines are x = i·pitch or y = i·pitch; the UAV sits within ±30 % of the
    street width of one, at z ~ U[altitude_min, altitude_max]; half of the views look
    along the street, half toward a landmark (nearer ones likelier), yaw jitter 0.15 rad.
    """
    sc, task = env_cfg.scene, env_cfg.task
    k_o, k_i, k_s, k_off, k_z, k_mode, k_dir, k_lm, k_j = jax.random.split(key, 9)
    along_y = jax.random.bernoulli(k_o)
    line = jax.random.randint(k_i, (), 0, sc.grid + 1) * sc.pitch
    s = jax.random.uniform(k_s) * sc.grid * sc.pitch
    off = jax.random.uniform(k_off, minval=-0.3, maxval=0.3) * sc.street_width
    x, y = jnp.where(along_y, line + off, s), jnp.where(along_y, s, line + off)
    z = jax.random.uniform(k_z, minval=task.altitude_min, maxval=task.altitude_max)
    yaw_street = jnp.where(along_y, 0.5 * jnp.pi, 0.0) + jnp.pi * jax.random.bernoulli(k_dir)
    dxy = scene.center[:, :2] - jnp.stack([x, y])
    dist = jnp.linalg.norm(dxy, axis=-1)
    target_ok = scene.valid & (scene.category > 0) & (dist > 5.0)
    idx = jax.random.categorical(k_lm, jnp.where(target_ok, -dist / 40.0, -jnp.inf))
    yaw_lm = jnp.arctan2(dxy[idx, 1], dxy[idx, 0])
    toward = jax.random.bernoulli(k_mode) & jnp.any(target_ok)
    yaw = jnp.where(toward, yaw_lm, yaw_street) + 0.15 * jax.random.normal(k_j)
    return jnp.stack([x, y, z, yaw]).astype(jnp.float32)


def visible_landmarks(scene, inst, min_pixels: int) -> jnp.ndarray:
    """[S] bool: landmark objects (category > 0) covering >= min_pixels of inst [H, W]."""
    s = scene.category.shape[0]
    counts = jnp.zeros((s,), jnp.int32).at[jnp.where(inst >= 0, inst, s).ravel()].add(
        1, mode="drop")
    return scene.valid & (scene.category > 0) & (counts >= min_pixels)


def _views(key, env_cfg: EnvConfig, batch: int, min_pixels: int, split: str):
    """(images [B, H, W, 3], tokens [B, N], masks [B, N], n_visible [B])."""
    splits.check_split(split)

    def one(k):
        k_scene, k_pose, k_render, k_sigma, k_text = jax.random.split(k, 5)
        # A random scene of the split (the episodes' splits: the training scenes for
        # train/val_seen, the never-trained-on scenes for val_unseen/test).
        scene = splits.scene_from_seed(splits.random_scene_seed(k_scene, split, env_cfg),
                                       env_cfg)
        pose = sample_view_pose(k_pose, scene, env_cfg)
        sigma = jax.random.uniform(k_sigma) * _MAX_IMAGE_SIGMA
        rgb, _, inst = camera.render(scene, pose, env_cfg.camera, k_render, sigma)
        vis = visible_landmarks(scene, inst, min_pixels)
        ids, mask = language.describe_view(scene.category, scene.color, vis,
                                           env_cfg.task.max_tokens, k_text)
        return rgb, ids, mask, jnp.sum(vis)

    return jax.vmap(one)(jax.random.split(key, batch))


def make_clip_batch(key, env_cfg: EnvConfig, batch: int, min_pixels: int = 4,
                    split: str = "train"):
    """Rendered views and descriptions of the landmarks they show.

    Returns images [B, H, W, 3] in [0, 1], tokens [B, N] int32, masks [B, N] bool with
    N = env_cfg.task.max_tokens. A view without a visible landmark is described as
    "only plain buildings". Jittable (``env_cfg``, ``batch``, ``split`` static).
    """
    return _views(key, env_cfg, batch, min_pixels, split)[:3]


def train_clip(key, env_cfg: EnvConfig, clip_cfg: ClipConfig):
    """Contrastive pre-training of ψ_I, ψ_T with Adam on fresh rendered batches.

    Learning rate: linear warm-up over the first 10 % of the steps to ``clip_cfg.lr``,
    then cosine decay to lr / 10.

    Returns (params, metrics) with "clip/loss" (mean of the last 10 steps),
    "clip/loss_first", "clip/acc_i2t" (in-batch, last 10 steps) and "clip/train_s".
    """
    k_init, k_data = jax.random.split(key)
    params = init_for(k_init, env_cfg, clip_cfg)
    warmup = max(1, clip_cfg.steps // 10)
    opt = optax.adam(optax.warmup_cosine_decay_schedule(
        0.0, clip_cfg.lr, warmup, max(clip_cfg.steps, warmup + 1), clip_cfg.lr / 10.0))

    @jax.jit
    def step(params, opt_state, k):
        batch = make_clip_batch(k, env_cfg, clip_cfg.batch, clip_cfg.min_pixels)
        (_, m), grads = jax.value_and_grad(clip_loss, has_aux=True)(
            params, *batch, clip_cfg.temperature)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, m

    opt_state = opt.init(params)
    t0 = time.perf_counter()
    history = []
    for k in jax.random.split(k_data, clip_cfg.steps):
        params, opt_state, m = step(params, opt_state, k)
        history.append(m)
    hist = jax.tree.map(lambda *x: np.asarray(jnp.stack(x)), *history)
    train_s = time.perf_counter() - t0
    metrics = {"clip/loss": float(hist["clip/loss"][-10:].mean()),
               "clip/loss_first": float(hist["clip/loss"][0]),
               "clip/acc_i2t": float(hist["clip/acc_i2t"][-10:].mean()),
               "clip/train_s": train_s}
    return params, metrics


def retrieval_accuracy(params: ClipParams, key, env_cfg: EnvConfig, n: int,
                       split: str = "val_unseen", strict: bool = True,
                       landmark_views: bool = True, min_pixels: int = 4, repeats: int = 8):
    """Image→text top-1 accuracy among ``n`` candidate descriptions of ``split`` views.

    Each of ``repeats`` rounds renders n views (with ``landmark_views``, views that show
    at least one landmark: the first n of 4n draws) and retrieves, for every image, the
    most similar of the n descriptions. ``strict``: correct only for the view's own row
    (chance 1/n); otherwise a token-identical description also counts (e.g. two views
    of "only plain buildings"). Returns the mean accuracy [].
    """
    if n < 2 or repeats < 1:
        raise ValueError(f"retrieval_accuracy: need n >= 2 and repeats >= 1, got n={n}, "
                         f"repeats={repeats}")
    return _retrieval(params, key, env_cfg, n, split, strict, landmark_views, min_pixels,
                      repeats)


@functools.partial(jax.jit, static_argnums=tuple(range(2, 9)))
def _retrieval(params, key, env_cfg, n, split, strict, landmark_views, min_pixels, repeats):
    def one(k):
        pool = 4 * n if landmark_views else n
        images, tokens, masks, n_vis = _views(k, env_cfg, pool, min_pixels, split)
        keep = jnp.argsort(n_vis == 0, stable=True)[:n]  # landmark views first
        images, tokens, masks = images[keep], tokens[keep], masks[keep]
        img = jax.vmap(encode_image, in_axes=(None, 0))(params, images)
        txt = jax.vmap(encode_text, in_axes=(None, 0, 0))(params, tokens, masks)
        pick = jnp.argmax(img @ txt.T, axis=-1)
        if strict:
            return jnp.mean(pick == jnp.arange(n))
        return jnp.mean(jnp.take_along_axis(_same_text(tokens, masks), pick[:, None], -1))

    return jnp.mean(jax.lax.map(one, jax.random.split(key, repeats)))


# ----------------------------------------------------------------------------- checkpoints


def _to_tree(params: ClipParams) -> dict:
    meta = {k: np.asarray(getattr(params, k), np.int32)
            for k in ("embed_dim", "vocab_size", "image_width", "text_width")}
    return {"image": params.image, "text": params.text, "meta": meta}


def save_clip(path: str, params: ClipParams) -> str:
    """Write ``params`` to the orbax checkpoint directory ``path`` (atomic, overwrites)."""
    from s2d_jax.rl import checkpoint

    return checkpoint.save_params(path, _to_tree(params))


def load_clip(path: str, like: ClipParams) -> ClipParams:
    """Restore a checkpoint written by :func:`save_clip` into the structure of ``like``.

    Raises FileNotFoundError naming ``path`` if it is missing, ValueError naming it and
    the first differing entry if the checkpoint was written for another configuration
    (``checkpoint.load_params``).
    """
    from s2d_jax.rl import checkpoint

    got = checkpoint.load_params(path, _to_tree(like), "CLIP")
    return like.replace(image=got["image"], text=got["text"])
