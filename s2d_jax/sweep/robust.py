"""Robustness: a trained run evaluated under every noise setting in one compiled program.

``run_robust(source, run_dir, ...)`` loads the greedy policy of ``source`` — a sweep run
directory (``variants/<variant>/params``, every seed) or a main-job run directory (its
latest ``ckpt/grpo``, else ``ckpt/bc``; one seed) — with the frozen detector it was
trained to perceive through under learned perception (the sweep's ``detect/``, or the main
job's ``ckpt/detect``; none with oracle perception), and evaluates it on the
configuration's splits under :data:`~s2d_jax.sweep.variants.NOISE_GRID` (Gaussian image
noise, pose drift, detector miss rate and label noise, one knob at a time, plus the clean
setting): ``Programs.evaluate_noise``, a vmap over the L settings of a vmap over the S
seeds, one compile for all splits. Every setting sees the same episodes and keys, so the
clean setting reproduces the plain evaluation exactly. With learned perception the knobs
degrade the learned detections: image noise reaches the detector through the pixels, and
miss rate and label noise drop and relabel its detections before grounding
(:mod:`s2d_jax.rl.perception`); pose drift acts on the pose estimate. With oracle
perception the detector knobs act on the simulator's exact proposals. Outputs as every
sweep's (:mod:`s2d_jax.sweep.report`), ``plots/noise.png`` among them.
"""

from __future__ import annotations

import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from s2d_jax.configs import TrainConfig, apply_overrides, from_dict, to_dict
from s2d_jax.envs import splits
from s2d_jax.envs.metrics import summarize
from s2d_jax.rl import checkpoint, clip, detect
from s2d_jax.rl.tracing import count_compiles
from s2d_jax.rl.train import make_train
from s2d_jax.sweep import programs as P
from s2d_jax.sweep import report
from s2d_jax.sweep.variants import NOISE_GRID, PAPER_ROBUST, NoiseSetting

PAPER_AT = {"clean": "clean", "image_sigma=0.1": "image_sigma=0.1",
            "pose_drift_sigma=0.3": "moderate pose drift"}
NOTE = ("One knob at a time, the others at zero; every setting runs the same episodes with "
        "the same keys. The paper states no magnitude for its 'moderate accumulated "
        "localization drift'; its figures are shown beside pose_drift_sigma=0.3 m per step.")
NOISE_REACH = {
    "learned": "Learned perception: the noise degrades the learned detections. Image noise "
               "reaches the detector through the pixels; miss_rate drops each detection and "
               "label_noise replaces a landmark detection's category before grounding, so "
               "a missed detection leaves the grounding too; pose drift acts on the pose "
               "estimate only.",
    "oracle": "Oracle perception: miss_rate and label_noise act on the simulator's exact "
              "proposals and grounding, image noise on the pixels the policy's encoder "
              "reads; pose drift on the pose estimate.",
}


def note(mode: str) -> str:
    """The robustness table's note under ``TrainConfig.perception = mode``."""
    return NOTE + " " + NOISE_REACH[mode]


def _zeros_like_shapes(tree):
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), tree)


def _read_json(path: str) -> dict:
    if not os.path.exists(path):
        raise ValueError(f"{path}: no such file (is {os.path.dirname(path)} a run directory?)")
    with open(path) as f:
        return json.load(f)


class Source(NamedTuple):
    """A trained run to evaluate: its config, seeds, params [S], the frozen detector
    (None with oracle perception), sweep.json's perception record and a description."""

    cfg: TrainConfig
    seeds: list
    params: object
    perception: object
    perception_record: dict
    desc: str


def _detector_like(cfg: TrainConfig):
    return detect.init_params(jax.random.PRNGKey(0), cfg.env, cfg.detect)


def _sweep_detector(cfg: TrainConfig, source: str):
    """The detector of a sweep run directory (``detect/``), or None (oracle perception)."""
    from s2d_jax.sweep.runner import perception_record

    if cfg.perception != "learned":
        return None, perception_record(cfg, source)
    path = os.path.join(source, "detect")
    if not os.path.isdir(path):
        raise ValueError(f"{source}: learned perception but no detect/ (the sweep's frozen "
                         "detector) in the run directory")
    det = P.uncommitted(detect.load_detector(path, _detector_like(cfg)))
    return det, perception_record(cfg, source)


def _main_job_detector(cfg: TrainConfig, source: str, cfg_json: dict):
    """The main job's detector (``ckpt/detect``), or None (oracle perception)."""
    if cfg.perception != "learned":
        return None, {"mode": cfg.perception}
    ckpt = checkpoint.stage_checkpointer(source, "detect", cfg_json)
    try:
        if ckpt.latest_step() is None:
            raise ValueError(f"{source}: learned perception but no ckpt/detect checkpoint "
                             "(run the main job's detect stage)")
        det = ckpt.restore(_detector_like(cfg))[0]
    finally:
        ckpt.close()
    rec = {"mode": "learned", "detector": os.path.join(source, "ckpt", "detect"),
           "trained_by": "the main job's detect stage"}
    res = os.path.join(source, "results.json")
    if os.path.exists(res):  # the main job's record of the detector's held-out quality
        rec.update({k: v for k, v in _read_json(res).get("perception", {}).items()
                    if k != "mode"})
    return P.uncommitted(det), rec


def load_source(source: str, variant: str = "full") -> Source:
    """The :class:`Source` of a trained run directory (module docstring)."""
    base = from_dict(_read_json(os.path.join(source, "config.json")))
    vjson = os.path.join(source, "variants", f"{variant}.json")
    if os.path.isdir(os.path.join(source, "variants")):
        rec = _read_json(vjson)
        cfg = apply_overrides(base, {f"model.{k}": v for k, v in rec["switches"].items()})
        seeds = rec["seeds"]
        trainer = make_train(cfg)
        like = _zeros_like_shapes(jax.eval_shape(
            P.make_programs(trainer).init_params, P.seed_keys(seeds, "init")))
        want = {"params": like, "meta": {"members": np.int32(len(seeds))}}
        params = P.uncommitted(checkpoint.load_params(
            os.path.join(source, "variants", variant, "params"), want,
            f"variant {variant!r}")["params"])
        det, per = _sweep_detector(cfg, source)
        return Source(cfg, seeds, params, det, per,
                      f"{source} variant {variant} ({rec['label']})")
    trainer = make_train(base)
    key = jax.random.PRNGKey(base.seed)
    params0 = _zeros_like_shapes(jax.eval_shape(trainer.init_params, key))
    cfg_json = json.loads(json.dumps(to_dict(base), default=float))
    det, per = _main_job_detector(base, source, cfg_json)
    for stage in ("grpo", "bc"):
        ckpt = checkpoint.stage_checkpointer(source, stage, cfg_json)
        if ckpt.latest_step() is None:
            ckpt.close()
            continue
        if stage == "grpo":
            clip_like = clip.init_for(jax.random.PRNGKey(0), base.env, base.clip)
            like = trainer.grpo_init(params0, clip_like, key, det)
        else:
            like = trainer.bc_init(params0, key, det)
        state, _ = ckpt.restore(like)
        ckpt.close()
        return Source(base, [base.seed], P.stack([state.params]), det, per,
                      f"{source} ({stage} checkpoint)")
    raise ValueError(f"{source}: neither variants/ nor ckpt/grpo or ckpt/bc checkpoints")


def evaluate_grid(progs: P.Programs, cfg: TrainConfig, seeds, params, settings,
                  progress: bool = True, perception=None) -> list[dict]:
    """Per setting: {seed: {split: summary}} from one vmapped program per split shape;
    ``perception``: the frozen detector (unbatched; None with oracle perception)."""
    noise = P.noise_batch(settings)
    k_eval = P.seed_keys(seeds, "eval")
    out = [{str(s): {} for s in seeds} for _ in settings]
    for split in tqdm(list(cfg.eval.splits), desc="robust eval", disable=not progress):
        episodes = splits.make_split(split, cfg.eval.episodes, cfg.env)
        keys = P.fold(k_eval, splits.SPLITS.index(split))
        per = jax.device_get(progs.evaluate_noise(params, episodes, keys, noise, perception))
        for li in range(len(settings)):
            for si, s in enumerate(seeds):
                out[li][str(s)][split] = summarize(
                    jax.tree.map(lambda x, li=li, si=si: x[li, si], per))
    return out


def run_robust(source: str, run_dir: str, variant: str = "full",
               settings: tuple[NoiseSetting, ...] = NOISE_GRID, progress: bool = True,
               resume: bool = False, meta: dict | None = None) -> dict:
    """Evaluate ``source`` under ``settings`` into ``run_dir`` (module docstring)."""
    out_json = os.path.join(run_dir, "sweep.json")
    if os.path.exists(out_json):
        if resume:
            if progress:
                print(f"robust: {out_json} is finished, not recomputed")
            return _read_json(out_json)
        raise ValueError(f"run directory {run_dir} already holds sweep.json; pass --resume "
                         "to keep it or choose another --run-dir")
    t0 = time.perf_counter()
    src = load_source(source, variant)
    cfg, seeds, params, desc = src.cfg, src.seeds, src.params, src.desc
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(to_dict(cfg), f, indent=2, default=float)
    progs = P.make_programs(make_train(cfg))
    with count_compiles() as compiles:
        t1 = time.perf_counter()
        evals = evaluate_grid(progs, cfg, seeds, params, settings, progress, src.perception)
        eval_s = time.perf_counter() - t1
    paper = {k: dict(PAPER_ROBUST[v]) for k, v in PAPER_AT.items()}
    rows = [report.row(s.name, s.name, paper.get(s.name, {}), {"eval": ev}, family=s.family,
                       level=s.level, wall_s={"eval": round(eval_s, 2)},
                       compiles=dict(compiles), traces=progs.traces.as_dict())
            for s, ev in zip(settings, evals)]
    title = f"Robustness of {desc}"
    result = report.sweep_record("robust", title, note(cfg.perception), cfg, seeds, rows,
                                 wall_s=time.perf_counter() - t0,
                                 meta=dict(meta or {}, source=source, variant=variant, trained=desc,
                                           eval_s=round(eval_s, 2), settings=len(settings)),
                                 perception=src.perception_record)
    report.write_outputs(run_dir, result)
    return result


__all__ = ["run_robust", "load_source", "evaluate_grid", "Source", "note"]
