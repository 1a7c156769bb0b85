"""Training and evaluation of the learned detector and grounding head (models/detector.py).

Data. Views come from TRAIN-split scenes only, paired with a train-split episode of the
same scene so that an instruction and its mention labels exist: the train split's fixed
episodes and their expert routes form a pool (:func:`make_pool`); each view then either
sits at a
random pose of an expert route (the poses the UAV visits at run time) or at a free
street pose in the episode's scene (``rl.clip.sample_view_pose``: more landmark views).
Targets come from the renderer's instance image — the objects covering at least
``perception.min_pixels`` pixels, with their pixel boxes (``perception.instance_stats``),
category and colour from the scene — and, for grounding, the episode's ``mention_mask``
(a visible landmark is positive iff the instruction mentions it). Privileged labels are
training targets only: ``perceive`` never sees them.

Losses (:func:`detector_loss`, pure, (loss, metrics)): CenterNet's penalty-reduced focal
loss on the per-class centre heat map (Gaussian targets, α = 2, β = 4), L1 on the box
edges (cells), cross-entropy on landmark category and colour at the objects' centre
cells, and binary cross-entropy on the grounding logits of the visible landmarks' cells.

Evaluation on held-out scenes: :mod:`s2d_jax.rl.detect_eval`.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from s2d_jax.configs import DetectConfig, EnvConfig
from s2d_jax.envs import camera, language, perception, splits
from s2d_jax.envs.nav_env import NavEnv
from s2d_jax.envs.types import Episode, Scene
from s2d_jax.models import detector as det_lib
from s2d_jax.rl import rollout
from s2d_jax.rl.clip import sample_view_pose

ROUTE_FRAC = 0.5  # share of training views on expert routes (the rest: free street views)
MAX_IMAGE_SIGMA = 0.03  # training views get Gaussian RGB noise σ ~ U[0, 0.03]
YAW_JITTER = 0.1  # rad, std of the yaw jitter of route views
BOX_WEIGHT = 1.0


@struct.dataclass
class ViewPool:
    """Episodes [P] (batched Episode), expert poses [P, T+1, 4] (row t after t actions,
    the last repeated) and num_poses [P] int32 (actions + 1)."""

    episodes: Episode
    poses: jnp.ndarray
    num_poses: jnp.ndarray


@struct.dataclass
class Targets:
    """Training targets of one view over its S scene objects (h×w = the head grid).

    Per cell and class: heat [h, w, 2] Gaussian centre targets (also the weights of the
    dense terms), pos [h, w, 2] the centre cells, and the targets of the object whose
    Gaussian is largest there: edges [h, w, 2, 4] its box edges from the cell centre (in
    cells), cat [h, w] its landmark category − 1 (landmark channel), col [h, w, 2] its
    colour. Per object: vis [S] (valid and ≥ min_pixels), cls [S] int32 (0 building,
    1 landmark), cell [S] flat centre cell, mention [S] bool (a visible, mentioned landmark).
    """

    heat: jnp.ndarray
    pos: jnp.ndarray
    edges: jnp.ndarray
    cat: jnp.ndarray
    col: jnp.ndarray
    vis: jnp.ndarray
    cls: jnp.ndarray
    cell: jnp.ndarray
    mention: jnp.ndarray


# ----------------------------------------------------------------------------- data


def expert_poses(episodes: Episode, env_cfg: EnvConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Poses [B, T+1, 4] along the expert's roll-outs and their count [B] (actions + 1).

    The one stepper: the expert agent drives the kinematic ``NavEnv`` through
    ``rollout.unroll``; row t is the true pose after t actions, the last repeated once the
    episode has ended (a finished env keeps its state). The expert reads poses only, so the
    flight renders 4×4 views: the poses are those of any camera, at a fraction of the cost.
    """
    tiny = dataclasses.replace(env_cfg.camera, width=4, height=4)
    env = NavEnv(dataclasses.replace(env_cfg, dynamics="kinematic", camera=tiny))
    b = episodes.start_pose.shape[0]
    key_reset, key_roll = jax.random.split(jax.random.PRNGKey(0))
    state0 = jax.vmap(env.reset)(jax.random.split(key_reset, b), episodes)
    roll = rollout.unroll(env, rollout.expert_agent(env_cfg.preset), state0, key_roll,
                          env_cfg.max_steps)
    path = jnp.concatenate([roll.start_pose[None], roll.transitions.pose], axis=0)
    return jnp.swapaxes(path, 0, 1), roll.num_steps + 1


_expert_poses = jax.jit(expert_poses, static_argnums=1)


def make_pool(env_cfg: EnvConfig, num_episodes: int) -> ViewPool:
    """The train split's first ``num_episodes`` fixed episodes and their expert routes.

    ``splits.make_split`` builds them with its cached batched sampler: the evaluation of
    the same number of episodes of any split reuses that compiled program.
    """
    episodes = splits.make_split("train", num_episodes, env_cfg)
    poses, n = _expert_poses(episodes, env_cfg)
    return ViewPool(episodes=episodes, poses=poses, num_poses=n.astype(jnp.int32))


def make_targets(inst, scene: Scene, mention, min_pixels: int) -> Targets:
    """Targets of one view from its instance image inst [H, W] (see :class:`Targets`)."""
    h, w = inst.shape
    gh, gw = h // det_lib.STRIDE, w // det_lib.STRIDE
    s = scene.category.shape[0]
    count, box = perception.instance_stats(inst, s)
    vis = scene.valid & (count >= min_pixels)
    cls = (scene.category > 0).astype(jnp.int32)
    b = box.astype(jnp.float32) / det_lib.STRIDE  # in cells
    gj = jnp.clip(jnp.floor(0.5 * (b[:, 0] + b[:, 2])), 0, gw - 1)
    gi = jnp.clip(jnp.floor(0.5 * (b[:, 1] + b[:, 3])), 0, gh - 1)
    cell = (gi * gw + gj).astype(jnp.int32)
    # CenterNet targets: a Gaussian per object at its centre cell, σ = size / 6 (≥ ¼ cell).
    sig = jnp.maximum(jnp.stack([b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], -1) / 6.0, 0.25)
    yy, xx = jnp.meshgrid(jnp.arange(gh), jnp.arange(gw), indexing="ij")
    g = jnp.exp(-0.5 * (((xx[None] - gj[:, None, None]) / sig[:, 0, None, None]) ** 2
                        + ((yy[None] - gi[:, None, None]) / sig[:, 1, None, None]) ** 2))
    of_cls = vis[:, None] & (cls[:, None] == jnp.arange(det_lib.NUM_CLASSES))  # [S, 2]
    g = jnp.where(of_cls[:, None, None, :], g[..., None], 0.0)  # [S, h, w, 2]
    heat, owner = jnp.max(g, axis=0), jnp.argmax(g, axis=0)  # [h, w, 2]
    pos = jnp.zeros((gh * gw, det_lib.NUM_CLASSES), bool).at[cell].max(of_cls)
    # Box, category and colour are regressed at every cell near a centre, weighted by the
    # heat target (TTFNet): a peak one cell off the true centre still reads a trained box.
    centre = jnp.stack([xx, yy, xx, yy], -1)[:, :, None, :] + 0.5
    return Targets(heat=heat, pos=pos.reshape(gh, gw, -1), edges=b[owner] - centre,
                   cat=jnp.maximum(scene.category[owner[..., det_lib.LANDMARK]] - 1, 0),
                   col=scene.color[owner], vis=vis, cls=cls, cell=cell,
                   mention=mention.astype(bool) & vis & (cls == 1))


def sample_batch(key, pool: ViewPool, env_cfg: EnvConfig, batch: int):
    """Rendered training views: (rgb [B, H, W, 3], Targets [B], tokens [B, N], masks [B, N])."""
    def one(k):
        k_ep, k_t, k_mode, k_pose, k_yaw, k_sig, k_render = jax.random.split(k, 7)
        i = jax.random.randint(k_ep, (), 0, pool.num_poses.shape[0])
        ep = jax.tree.map(lambda x: x[i], pool.episodes)
        route = pool.poses[i, jax.random.randint(k_t, (), 0, pool.num_poses[i])]
        route = route.at[3].add(YAW_JITTER * jax.random.normal(k_yaw))
        free = sample_view_pose(k_pose, ep.scene, env_cfg)
        pose = jnp.where(jax.random.bernoulli(k_mode, ROUTE_FRAC), route, free)
        sigma = jax.random.uniform(k_sig) * MAX_IMAGE_SIGMA
        rgb, _, inst = camera.render(ep.scene, pose, env_cfg.camera, k_render, sigma)
        tg = make_targets(inst, ep.scene, ep.mention_mask, env_cfg.perception.min_pixels)
        return rgb, tg, ep.tokens, ep.token_mask

    return jax.vmap(one)(jax.random.split(key, batch))


# ----------------------------------------------------------------------------- losses


def _view_terms(params, out: det_lib.DetectorOutput, tg: Targets, tokens, token_mask):
    """Summed loss terms and their normalisers for one view."""
    lp, lq = jax.nn.log_sigmoid(out.heat), jax.nn.log_sigmoid(-out.heat)  # log p, log(1-p)
    p = jnp.exp(lp)
    focal = jnp.where(tg.pos, (1 - p) ** 2 * lp, (1 - tg.heat) ** 4 * p ** 2 * lq)
    w, w_lm = tg.heat, tg.heat[..., det_lib.LANDMARK]  # [h, w, 2], [h, w]
    l1 = jnp.sum(jnp.abs(out.box - tg.edges), -1)
    ce = optax.softmax_cross_entropy_with_integer_labels
    ce_cat, ce_col = ce(out.cat, tg.cat), ce(out.col, tg.col)
    pos_lm = tg.pos[..., det_lib.LANDMARK]
    logits = det_lib.ground_logits(params, det_lib.cell_query(out, tg.cell, tg.cls), tokens,
                                   token_mask)
    bce = optax.sigmoid_binary_cross_entropy(logits, tg.mention.astype(jnp.float32))
    lm = (tg.vis & (tg.cls == det_lib.LANDMARK)).astype(jnp.float32)
    return {"heat": -jnp.sum(focal), "n_pos": jnp.sum(tg.pos),
            "box": jnp.sum(l1 * w), "col": jnp.sum(ce_col * w), "w": jnp.sum(w),
            "cat": jnp.sum(ce_cat * w_lm), "w_lm": jnp.sum(w_lm),
            "ground": jnp.sum(bce * lm), "n_lm": jnp.sum(lm), "n_pos_lm": jnp.sum(pos_lm),
            "cat_hit": jnp.sum((jnp.argmax(out.cat, -1) == tg.cat) & pos_lm),
            "ground_hit": jnp.sum(((logits > 0) == tg.mention) * lm)}


def detector_loss(params: det_lib.DetectorParams, rgb, targets: Targets, tokens, masks):
    """Detector + grounding loss of a batch rgb [B, H, W, 3]; returns (loss, metrics).

    loss = focal / #centres + (BOX_WEIGHT · L1 + CE_col) / Σ heat + CE_cat / Σ heat_lm
           + BCE_ground / #visible landmarks; the dense terms are heat-weighted sums over
    the cells, every sum over the whole batch. Metrics: the terms, "detect/loss", and the
    category accuracy at landmark centres and grounding accuracy (logit > 0) in the batch.
    """
    chex.assert_rank(rgb, 4)
    out = det_lib.apply_detector(params, rgb)
    t = jax.vmap(functools.partial(_view_terms, params))(out, targets, tokens, masks)
    t = jax.tree.map(lambda v: jnp.sum(v).astype(jnp.float32), t)
    n = lambda k: jnp.maximum(t[k], 1.0)  # counts; a heat sum is ≥ its centres' count
    terms = {"heat": t["heat"] / n("n_pos"), "box": BOX_WEIGHT * t["box"] / n("w"),
             "col": t["col"] / n("w"), "cat": t["cat"] / n("w_lm"),
             "ground": t["ground"] / n("n_lm")}
    loss = sum(terms.values())
    metrics = {f"detect/{k}": v for k, v in terms.items()}
    metrics.update({"detect/loss": loss, "detect/cat_acc_train": t["cat_hit"] / n("n_pos_lm"),
                    "detect/ground_acc_train": t["ground_hit"] / n("n_lm")})
    return loss, metrics


# ----------------------------------------------------------------------------- training


def init_params(key, env_cfg: EnvConfig, detect_cfg: DetectConfig) -> det_lib.DetectorParams:
    """Fresh detector parameters for the env's views and instructions."""
    cam = env_cfg.camera
    return det_lib.init_detector(key, detect_cfg, language.default_vocabulary().size,
                                 (cam.height, cam.width), env_cfg.task.max_tokens)


def train_detector(key, env_cfg: EnvConfig, detect_cfg: DetectConfig, progress_cb=None):
    """Train the detector and grounding head with Adam on fresh rendered batches.

    Learning rate: 10 % linear warm-up to ``detect_cfg.lr``, cosine decay to lr / 10;
    gradients clipped to global norm 1. ``progress_cb(step, metrics)`` (floats) is called
    every tenth of the run and after the last step. Returns (params, metrics) with the
    loss terms averaged over the last 10 steps, "detect/loss_first", "detect/pool_s"
    (building the episode pool) and "detect/train_s" (the step loop, compilation included).
    """
    det_lib.check_image_hw((env_cfg.camera.height, env_cfg.camera.width))
    k_init, k_data = jax.random.split(key)
    params = init_params(k_init, env_cfg, detect_cfg)
    t0 = time.perf_counter()
    pool = jax.block_until_ready(make_pool(env_cfg, detect_cfg.episodes))
    pool_s = time.perf_counter() - t0
    steps = detect_cfg.steps
    warmup = max(1, steps // 10)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(
        optax.warmup_cosine_decay_schedule(0.0, detect_cfg.lr, warmup, max(steps, warmup + 1),
                                           detect_cfg.lr / 10.0)))

    @jax.jit
    def step(params, opt_state, pool, k):
        batch = sample_batch(k, pool, env_cfg, detect_cfg.batch)
        (_, m), grads = jax.value_and_grad(detector_loss, has_aux=True)(params, *batch)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, m

    opt_state = opt.init(params)
    history = []
    every = max(1, steps // 10)
    t0 = time.perf_counter()
    for i, k in enumerate(jax.random.split(k_data, steps)):
        params, opt_state, m = step(params, opt_state, pool, k)
        history.append(m)
        if progress_cb is not None and ((i + 1) % every == 0 or i + 1 == steps):
            progress_cb(i + 1, {name: float(v) for name, v in m.items()})
    hist = jax.tree.map(lambda *x: np.asarray(jnp.stack(x)), *history)
    metrics = {k: float(v[-10:].mean()) for k, v in hist.items()}
    metrics.update({"detect/loss_first": float(hist["detect/loss"][0]),
                    "detect/pool_s": pool_s, "detect/train_s": time.perf_counter() - t0})
    return params, metrics


# ----------------------------------------------------------------------------- checkpoints


def _tree(params: det_lib.DetectorParams) -> dict:
    meta = {k: np.asarray(getattr(params, k), np.int32)
            for k in ("width", "d_ground", "vocab_size")}
    return {"det": params.det, "ground": params.ground, "meta": meta}


def save_detector(path: str, params: det_lib.DetectorParams) -> str:
    """Write ``params`` to the orbax checkpoint directory ``path`` (atomic, overwrites)."""
    from s2d_jax.rl import checkpoint

    return checkpoint.save_params(path, _tree(params))


def load_detector(path: str, like: det_lib.DetectorParams) -> det_lib.DetectorParams:
    """Restore a :func:`save_detector` checkpoint into the structure of ``like``.

    Raises FileNotFoundError naming ``path`` if it is missing, ValueError naming it (and
    the size or entry that differs) if it was written for another configuration
    (``checkpoint.load_params``).
    """
    from s2d_jax.rl import checkpoint

    got = checkpoint.load_params(path, _tree(like), "detector")
    return like.replace(det=got["det"], ground=got["ground"])
