"""Evaluation of the learned detector and grounding head on held-out scenes.

Against the oracle of the same interface (``envs.perception.detect`` / ``ground``,
noise-free) on views along held-out expert routes: recall and precision at IoU ≥ 0.5
(greedy one-to-one matching), category and colour accuracy of the matched boxes,
landmark AP@0.5 (all-point interpolated, detections matched in score order as PASCAL VOC
and COCO do) and its mean over landmark categories, and grounding precision and recall
against the oracle Γ.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax import interface
from s2d_jax.configs import DetectConfig, EnvConfig, NoiseParams
from s2d_jax.envs import camera, perception, splits
from s2d_jax.envs.types import Episode
from s2d_jax.models import detector as det_lib
from s2d_jax.rl import detect

IOU_MATCH = 0.5

def box_iou(a, b) -> jnp.ndarray:
    """Pairwise IoU [P, G] of int pixel boxes a [P, 4], b [G, 4] (u0, v0, u1, v1)."""
    a, b = a.astype(jnp.float32)[:, None], b.astype(jnp.float32)[None]
    iw = jnp.maximum(jnp.minimum(a[..., 2], b[..., 2]) - jnp.maximum(a[..., 0], b[..., 0]), 0)
    ih = jnp.maximum(jnp.minimum(a[..., 3], b[..., 3]) - jnp.maximum(a[..., 1], b[..., 1]), 0)
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])
    inter = iw * ih
    return inter / jnp.maximum(area(a) + area(b) - inter, 1e-6)


def match_boxes(pred, pred_valid, gt, gt_valid, thr: float = IOU_MATCH) -> jnp.ndarray:
    """Greedy one-to-one matching by descending IoU ≥ thr: the gt row of each pred row
    [P] int32 (−1 unmatched). pred [P, 4], gt [G, 4] with validity [P], [G]."""
    iou = jnp.where(pred_valid[:, None] & gt_valid[None, :], box_iou(pred, gt), -1.0)

    def body(_, carry):
        iou, assign = carry
        flat = jnp.argmax(iou)
        r, c = flat // iou.shape[1], flat % iou.shape[1]
        ok = iou[r, c] >= thr
        assign = jnp.where(ok, assign.at[r].set(c), assign)
        iou = jnp.where(ok, iou.at[r, :].set(-1.0).at[:, c].set(-1.0), iou)
        return iou, assign

    init = (iou, jnp.full((pred.shape[0],), -1, jnp.int32))
    return jax.lax.fori_loop(0, min(pred.shape[0], gt.shape[0]), body, init)[1]


def match_in_score_order(pred, pred_valid, gt, gt_valid, thr: float = IOU_MATCH):
    """PASCAL VOC / COCO matching: pred rows [P] taken in order (descending score), each
    to the unmatched gt row of largest IoU ≥ thr. Returns the gt row of each pred row
    [P] int32 (−1: a false positive)."""
    iou = jnp.where(pred_valid[:, None] & gt_valid[None, :], box_iou(pred, gt), -1.0)

    def body(r, carry):
        taken, assign = carry
        row = jnp.where(taken, -1.0, iou[r])
        c = jnp.argmax(row)
        ok = row[c] >= thr
        return taken.at[c].set(taken[c] | ok), assign.at[r].set(jnp.where(ok, c, -1))

    init = (jnp.zeros((gt.shape[0],), bool), jnp.full((pred.shape[0],), -1, jnp.int32))
    return jax.lax.fori_loop(0, pred.shape[0], body, init)[1]


def average_precision(scores, tp, num_gt: int) -> float:
    """All-point interpolated AP (PASCAL VOC 2010+, as COCO per IoU threshold): detections
    sorted by descending score, precision made monotone from the right, summed over the
    recall steps. scores, tp [D] (host arrays); ``num_gt`` ground-truth objects; 0 when
    there are none."""
    if num_gt <= 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    hit = np.asarray(tp, np.float64)[order]
    ctp, cfp = np.cumsum(hit), np.cumsum(1.0 - hit)
    recall = ctp / num_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], recall])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    return float(np.sum((mrec[1:] - mrec[:-1]) * mpre[1:len(mrec)]))


@functools.partial(jax.jit, static_argnums=(3, 4))
def _eval_views(params, episodes: Episode, keys, env_cfg: EnvConfig, detect_cfg: DetectConfig,
                image_sigma=0.0):
    """Summed counts over views, one route view per (episode, key) pair, and the per-view
    rows AP needs (scores and matches of the K best peaks at a near-zero threshold); the
    detector sees the views under Gaussian RGB noise ``image_sigma`` (the oracle's
    targets come from the noise-free instance image)."""
    poses, n = detect.expert_poses(episodes, env_cfg)
    pcfg = env_cfg.perception
    ap_cfg = dataclasses.replace(detect_cfg, score_threshold=1e-3)

    def one(ep, pose_seq, n_i, k):
        k_t, k_r, k_d = jax.random.split(k, 3)
        pose = pose_seq[jax.random.randint(k_t, (), 0, n_i)]
        rgb, depth, inst = camera.render(ep.scene, pose, env_cfg.camera, k_r, image_sigma)
        oracle = perception.detect(inst, depth, ep.scene, k_d, NoiseParams(), pcfg)
        oracle_g = perception.ground(inst, ep.scene, ep.mention_mask, pcfg)
        props, gnd = det_lib.perceive(params, rgb, ep.tokens, ep.token_mask, detect_cfg, pcfg)
        a = match_boxes(props.box, props.valid, oracle.box, oracle.valid)
        hit = a >= 0
        ref = oracle.desc[jnp.maximum(a, 0)]  # descriptor of the matched oracle row
        c = interface.NUM_CATEGORIES
        cat_ok = jnp.argmax(props.desc[:, :c], -1) == jnp.argmax(ref[:, :c], -1)
        col_ok = jnp.argmax(props.desc[:, c:], -1) == jnp.argmax(ref[:, c:], -1)
        ga = match_boxes(gnd.box, gnd.valid, oracle_g.box, oracle_g.valid)
        counts = {"gt": jnp.sum(oracle.valid), "pred": jnp.sum(props.valid),
                  "hit": jnp.sum(hit), "cat": jnp.sum(hit & cat_ok),
                  "col": jnp.sum(hit & col_ok), "g_gt": jnp.sum(oracle_g.valid),
                  "g_pred": jnp.sum(gnd.valid),
                  "g_hit": jnp.sum(ga >= 0)}
        # AP rows: every decoded peak (threshold 1e-3), matched in score order.
        det = det_lib.detect_view(params, rgb, ap_cfg, pcfg.k_max)
        am = match_in_score_order(det.proposals.box, det.proposals.valid, oracle.box,
                                  oracle.valid)
        gt_cat = jnp.argmax(oracle.desc[:, :c], -1)
        rows = {"score": jnp.where(det.proposals.valid, det.score, -1.0), "tp": am >= 0,
                "cat": det.category, "tp_cat": (am >= 0) & (det.category
                                                            == gt_cat[jnp.maximum(am, 0)]),
                "gt_cat": jnp.where(oracle.valid, gt_cat, -1)}
        return counts, rows

    views = keys.shape[1]
    rep = lambda x: jnp.repeat(x, views, axis=0)
    flat_keys = keys.reshape(-1, *keys.shape[2:])
    counts, rows = jax.vmap(one)(jax.tree.map(rep, episodes), rep(poses), rep(n), flat_keys)
    return jax.tree.map(jnp.sum, counts), rows


def landmark_ap(rows: dict) -> tuple[float, float]:
    """(class-agnostic landmark AP@0.5, mean over landmark categories of the per-category
    AP@0.5) from :func:`_eval_views`'s rows. Per category c: the detections labelled c
    against the ground-truth landmarks of category c, a detection a true positive when
    its score-order match (class-agnostic, IoU ≥ 0.5) is a landmark of category c; the
    mean is over the categories that occur in the ground truth."""
    r = {k: np.asarray(v).reshape(-1) for k, v in rows.items()}
    live = r["score"] >= 0.0
    gt = r["gt_cat"][r["gt_cat"] >= 0]
    ap = average_precision(r["score"][live], r["tp"][live], int(gt.size))
    per = [average_precision(r["score"][live & (r["cat"] == c)],
                             r["tp_cat"][live & (r["cat"] == c)], int(np.sum(gt == c)))
           for c in np.unique(gt)]
    return ap, float(np.mean(per)) if per else 0.0


def evaluate_detector(params: det_lib.DetectorParams, key, env_cfg: EnvConfig,
                      detect_cfg: DetectConfig, episodes: int = 32, views: int = 4,
                      split: str = "val_unseen", image_sigma: float = 0.0) -> dict:
    """Quality of :func:`~s2d_jax.models.detector.perceive` on ``split``'s fixed episodes.

    ``views`` random poses along each episode's expert route, rendered noise-free (or
    under Gaussian RGB noise ``image_sigma``, image in [0, 1], as the robustness sweep's
    knob adds it), are compared with the oracle's proposals and Γ. Returns floats: "det/recall",
    "det/precision" (IoU ≥ 0.5, greedy one-to-one matching), "det/cat_acc",
    "det/col_acc" (of matched boxes), "det/ap50" (class-agnostic landmark AP@0.5 over the
    K best peaks of each view), "det/map50" (its mean over landmark categories,
    :func:`landmark_ap`), "ground/recall", "ground/precision" (IoU ≥ 0.5 against the
    oracle Γ) and the counts "det/gt", "det/pred", "ground/gt", "ground/pred".
    """
    if episodes < 1 or views < 1:
        raise ValueError(f"evaluate_detector: episodes and views must be >= 1, got "
                         f"{episodes}, {views}")
    eps = splits.make_split(split, episodes, env_cfg)
    keys = jax.random.split(key, episodes * views).reshape(episodes, views, 2)
    counts, rows = jax.device_get(_eval_views(params, eps, keys, env_cfg, detect_cfg,
                                              image_sigma))
    s = {k: float(v) for k, v in counts.items()}
    ap, map_ = landmark_ap(rows)
    ratio = lambda a, b: s[a] / max(s[b], 1.0)
    return {"det/recall": ratio("hit", "gt"), "det/precision": ratio("hit", "pred"),
            "det/cat_acc": ratio("cat", "hit"), "det/col_acc": ratio("col", "hit"),
            "det/ap50": ap, "det/map50": map_,
            "ground/recall": ratio("g_hit", "g_gt"), "ground/precision": ratio("g_hit", "g_pred"),
            "det/gt": s["gt"], "det/pred": s["pred"], "ground/gt": s["g_gt"],
            "ground/pred": s["g_pred"]}


# Views of the held-out quality a training run reports with its detector (val_unseen).
REPORT_EPISODES, REPORT_VIEWS = 32, 4


def train_and_assess(key, env_cfg: EnvConfig, detect_cfg: DetectConfig, eval_episodes: int,
                     progress_cb=None) -> tuple[det_lib.DetectorParams, dict]:
    """Train the detector from ``key`` (:func:`s2d_jax.rl.detect.train_detector`) and
    measure it on val_unseen views (:func:`evaluate_detector`, the first
    min(REPORT_EPISODES, ``eval_episodes``) episodes): (params, metrics), the training
    losses and the quality under the ``detect/`` names a run logs (``det/ap50`` ->
    ``detect/ap50``, ``ground/recall`` -> ``detect/ground_recall``). The one recipe of the
    main job's ``detect`` stage and of a sweep's shared detector."""
    params, metrics = detect.train_detector(key, env_cfg, detect_cfg, progress_cb)
    metrics.update(assess(params, key, env_cfg, detect_cfg, eval_episodes))
    return params, metrics


def load_and_assess(key, env_cfg: EnvConfig, detect_cfg: DetectConfig, eval_episodes: int,
                    like: det_lib.DetectorParams) -> tuple[det_lib.DetectorParams, dict]:
    """:func:`train_and_assess` for a pretrained detector: the file ``detect_cfg.pretrained``
    names (``rl/pretrained.py``), loaded into the structure of ``like``, and its held-out
    quality (:func:`assess`). The one recipe of the main job and of a sweep."""
    from s2d_jax.rl import pretrained

    params = pretrained.load_detector(detect_cfg.pretrained, like)
    return params, assess(params, key, env_cfg, detect_cfg, eval_episodes)


def assess(params, key, env_cfg: EnvConfig, detect_cfg: DetectConfig,
           eval_episodes: int) -> dict:
    """The held-out quality a run reports with its detector, trained or pretrained:
    :func:`evaluate_detector` on the first min(REPORT_EPISODES, ``eval_episodes``)
    val_unseen episodes, under the ``detect/`` names."""
    quality = evaluate_detector(params, key, env_cfg, detect_cfg,
                                episodes=min(REPORT_EPISODES, eval_episodes),
                                views=REPORT_VIEWS)
    return {k.replace("det/", "detect/").replace("ground/", "detect/ground_"): v
            for k, v in quality.items()}


def summary_line(metrics: dict, source: str | None = None) -> str:
    """One line of a :func:`train_and_assess` (or, ``source`` naming it, a pretrained
    detector's :func:`assess`) result for the console."""
    m = metrics
    how = source or f"loss {m['detect/loss']:.3f}"
    return (f"detect: {how}; val_unseen AP@0.5 {m['detect/ap50']:.2f}, "
            f"recall {m['detect/recall']:.2f}, precision {m['detect/precision']:.2f}, "
            f"category {m['detect/cat_acc']:.2f}, grounding recall "
            f"{m['detect/ground_recall']:.2f}")
