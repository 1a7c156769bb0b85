"""The main job's stages: image–text encoder, learned perception, behaviour cloning, GRPO,
evaluation.

``run(config, run_dir, stages, resume)`` is what ``python -m
experiments.grpo_openfly`` calls. Every stage derives its per-step keys as
``fold_in(stage_key, step)``, so a run resumed from a checkpoint replays
exactly the steps an uninterrupted run would have taken and ends with the
same ``results.json`` (same seed, same machine).

Run-directory layout: ``config.json``, ``metrics.jsonl``, ``tb/`` (TensorBoard
events), ``ckpt/<stage>/`` (orbax), ``results.json``, ``results.md``,
``plots/*.png``. Every stage's checkpoints follow one layout, ``ckpt/<stage>/<n>/`` after
``n`` finished iterations (``s2d_jax.rl.checkpoint``), and one loop drives both training
stages (``s2d_jax.rl.loop.train_loop``).
"""

from __future__ import annotations

import concurrent.futures
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from s2d_jax import viz
from s2d_jax.configs import TrainConfig, to_dict
from s2d_jax.envs import language, splits
from s2d_jax.envs.metrics import summarize
from s2d_jax.models.dta import prompt_to_text
from s2d_jax.rl import clip, detect, detect_eval, pretrained, rollout
from s2d_jax.rl.checkpoint import restore_latest, stage_checkpointer
from s2d_jax.rl.grpo_step import grpo_knobs
from s2d_jax.rl.loop import cadence, train_loop
from s2d_jax.rl.train import make_train, static_config

STAGES = ("clip", "detect", "bc", "grpo", "eval")
NEEDS_PERCEPTION = ("bc", "grpo", "eval")  # stages whose policy acts on perception
BASELINES = rollout.BASELINE_NAMES + ("bc",)


class RunLogger:
    """metrics.jsonl + TensorBoard + in-memory history for the plots."""

    def __init__(self, run_dir: str, resume: bool):
        from tensorboardX import SummaryWriter

        self.path = os.path.join(run_dir, "metrics.jsonl")
        self.history: dict[str, dict[str, list]] = {}
        if resume and os.path.exists(self.path):
            with open(self.path) as f:
                for line in f:
                    rec = json.loads(line)
                    self._remember(rec)
        elif os.path.exists(self.path):
            os.remove(self.path)
        self.tb = SummaryWriter(os.path.join(run_dir, "tb"))

    def _remember(self, rec):
        hist = self.history.setdefault(rec["stage"], {})
        for k, v in rec.items():
            if k not in ("stage", "step", "time"):
                hist.setdefault(k, []).append((rec["step"], v))

    def truncate(self, stage: str, step: int) -> None:
        """Forget records of ``stage`` past ``step`` (they will be replayed after resume)."""
        if not os.path.exists(self.path):
            return
        with open(self.path) as f:
            recs = [json.loads(line) for line in f]
        keep = [r for r in recs if not (r["stage"] == stage and r["step"] > step)]
        with open(self.path, "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in keep)
        self.history = {}
        for r in keep:
            self._remember(r)

    def log(self, stage: str, step: int, metrics: dict) -> dict:
        rec = {"stage": stage, "step": int(step), "time": time.time()}
        rec.update({k: float(v) for k, v in metrics.items()})
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        for k, v in metrics.items():
            self.tb.add_scalar(f"{stage}/{k}", float(v), int(step))
        self._remember(rec)
        return rec

    def close(self):
        self.tb.close()


class Precompiler:
    """Compiles the later stages' jitted steps in background threads (``workers``; the jobs
    start in the order they are submitted).

    XLA compilation is host work: while the accelerator trains the image–text encoder and
    behaviour-clones, one host thread lowers and compiles the GRPO step and the evaluation
    rollouts (``jit(f).lower(*args).compile()`` fills the same cache that ``f(*args)``
    reads). ``wait(name)`` blocks until that function is compiled, so the main thread never
    compiles it a second time; a compile error is raised there. Disabled, ``wait`` is a no-op
    and each step compiles when first called, as before.
    """

    def __init__(self, enabled: bool, workers: int = 1):
        self._pool = concurrent.futures.ThreadPoolExecutor(workers) if enabled else None
        self._jobs: dict[str, concurrent.futures.Future] = {}

    def submit(self, name: str, fn, make_args) -> None:
        """Compile jitted ``fn`` for the arguments ``make_args()`` returns (built in the thread,
        shaped exactly as the later call's)."""
        if self._pool is not None:
            self._jobs[name] = self._pool.submit(lambda: fn.lower(*make_args()).compile())

    def wait(self, name: str) -> None:
        job = self._jobs.pop(name, None)
        if job is not None:
            job.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def stage_keys(seed: int) -> tuple:
    """The run's root keys (clip, init, bc, grpo, eval, detect): fold_in(PRNGKey(seed), i)
    (detect's is the last, so adding the stage left the other keys as they were)."""
    root = jax.random.PRNGKey(seed)
    return tuple(jax.random.fold_in(root, i) for i in range(6))


def restore_trained(run_dir: str, saved: dict, trainer, stage: str = "bc") -> tuple:
    """(frozen detector parameters or None, train state) of a run directory's last ``bc`` or
    ``grpo`` checkpoint, for the tools that read a finished (or cut) run: the like-trees are
    built under the run's own keys (``stage_keys``), as ``run`` builds them. ``saved`` is
    the run's ``config.json``; ``trainer`` is ``make_train`` of that config (or of one of
    the same ``static_config``)."""
    if stage not in ("bc", "grpo"):
        raise ValueError(f"stage: expected 'bc' or 'grpo', got {stage!r}")
    cfg = trainer.config
    _, k_init, k_bc, k_grpo, _, _ = stage_keys(cfg.seed)
    params0 = trainer.init_params(k_init)
    det = None
    if cfg.perception == "learned":
        det_like = detect.init_params(jax.random.PRNGKey(0), cfg.env, cfg.detect)
        det, _ = stage_checkpointer(run_dir, "detect", saved).restore(det_like)
    if stage == "bc":
        like = trainer.bc_init(params0, k_bc, det)
    else:
        clip_like = clip.init_for(jax.random.PRNGKey(0), cfg.env, cfg.clip)
        like = trainer.grpo_init(params0, clip_like, k_grpo, det)
    state, _ = stage_checkpointer(run_dir, stage, saved).restore(like)
    return det, state


def run(config: TrainConfig, run_dir: str, stages=STAGES, resume: bool = False,
        progress: bool = True, precompile: bool = True, trainer=None,
        overlap: bool | None = None) -> dict:
    """Run the requested stages in ``run_dir``; returns the results dict.

    ``trainer``: a :func:`make_train` result to reuse (its compiled steps), built for a
    configuration with the same ``static_config`` (it may differ in seed, cadences,
    evaluation and the traced GRPO knobs); default: a new one for ``config``.
    With ``precompile`` the BC step, the GRPO step and the evaluation rollouts compile in a
    background thread while earlier stages run (see ``Precompiler``); results are the same.
    On by default, on a CPU backend too: XLA:CPU keeps about one and a half of two cores
    busy, and the compiles that must happen anyway fill the rest (the ``quick`` preset on a
    2-core EPYC: 64–101 s shorter, the same numbers, ~1 GB more peak memory;
    docs/PERFORMANCE.md).

    ``overlap``: train the image–text encoder in a second host thread while the detector
    trains (the two stages are independent: neither reads the other's parameters), and
    build the run's initial parameters and episodes side by side; the parameters and
    results are the same as one after the other. Default (None): on where the host has
    cores to spare for it (``host_threads() > 1``), off on a 2-core CPU.
    """
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ValueError(f"unknown stage(s) {unknown}; expected a subset of {STAGES}")
    pretrained.check(config)  # named frozen perception: present and made for these views
    if trainer is not None and static_config(trainer.config) != static_config(config):
        raise ValueError("run: the trainer was built for another configuration (its "
                         "static_config differs)")
    os.makedirs(run_dir, exist_ok=True)
    ckpt_root = os.path.join(run_dir, "ckpt")
    if not resume and os.path.isdir(ckpt_root) and os.listdir(ckpt_root):
        raise ValueError(f"run directory {run_dir} already holds checkpoints; pass --resume to "
                         "continue it or choose another --run-dir")
    cfg_json = json.loads(json.dumps(to_dict(config), default=float))
    ckpts = {s: stage_checkpointer(run_dir, s, cfg_json) for s in STAGES[:4]}
    if resume:  # a checkpoint of another configuration stops the run before any work
        for ckpt in ckpts.values():
            ckpt.check_config()
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(cfg_json, f, indent=2)
    t_setup = time.time()
    logger = RunLogger(run_dir, resume)
    k_clip, k_init, k_bc, k_grpo, k_eval, k_det = stage_keys(config.seed)
    trainer = make_train(config) if trainer is None else trainer
    env_cfg = config.env
    overlap = host_threads() > 1 if overlap is None else overlap
    # Four independent programs, each compiled on first use (host work that releases the
    # GIL): the quick evaluations' episodes, the encoder's and the detector's shapes
    # (learned perception; None with oracle) and the policy's initial parameters.
    setup = {
        "val_small": lambda: splits.make_split("val_unseen", min(32, config.eval.episodes),
                                               env_cfg),
        "clip_like": lambda: clip.init_for(jax.random.PRNGKey(0), env_cfg, config.clip),
        "det_like": lambda: _det_like(config, jax.random.PRNGKey(0)),
        "params0": lambda: trainer.init_params(k_init),
    }
    pre = Precompiler(precompile, workers=host_threads() if overlap else 1)
    try:
        # The BC step, the first program the stages call and one of the largest, compiles
        # from its arguments' shapes alone. With ``overlap`` it starts beside the setup
        # (the full preset on an H200: BC's stage 180 -> 124 s, the run 4 min 55 s -> 4 min
        # 34 s); on a 2-core CPU it waits for the setup, whose compiles already keep both
        # cores busy (there the earlier start made the setup and the perception stages 62 s
        # longer and BC 26 s shorter; docs/PERFORMANCE.md).
        def submit_bc():
            if _unfinished(ckpts, stages, "bc", config.bc.steps):
                pre.submit("bc", trainer.bc_step,
                           lambda: _bc_step_shapes(trainer, config, k_init, k_bc))

        if overlap:
            submit_bc()
        built = _side_by_side(setup, 4 if overlap else 1)
        val_small, clip_like, det_like, params0 = (built[k] for k in setup)
        if not overlap:
            submit_bc()
        _submit_compiles(pre, trainer, config, stages, ckpts, params0, clip_like, det_like,
                         val_small, (k_grpo, k_eval))
        return _run_stages(config, run_dir, stages, progress, logger, trainer, ckpts, pre,
                           val_small, clip_like, det_like, params0,
                           (k_clip, k_det, k_bc, k_grpo, k_eval), overlap,
                           time.time() - t_setup)
    finally:
        pre.close()


def host_threads() -> int:
    """Host threads the main job gives to work beside the accelerator's: compiles in the
    background and the encoder's training beside the detector's. 1 on a machine of fewer
    than 8 cores (on a 2-core CPU, XLA's own threads already keep the cores busy), else
    cores // 4, at most 4 (a 16-core GPU host: 4)."""
    cores = os.cpu_count() or 1
    return 1 if cores < 8 else min(4, cores // 4)


def _side_by_side(jobs: dict, workers: int) -> dict:
    """``{name: job()}``, the jobs run in ``workers`` host threads (1: one after another, in
    order, in this thread)."""
    if workers <= 1:
        return {k: f() for k, f in jobs.items()}
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        futures = {k: pool.submit(f) for k, f in jobs.items()}
        return {k: f.result() for k, f in futures.items()}


def _unfinished(ckpts, stages, stage: str, total: int) -> bool:
    """Whether this call runs iterations of ``stage`` (requested, fewer than ``total`` saved)."""
    return stage in stages and (ckpts[stage].latest_step() or 0) < total


def _det_like(config, key):
    """Fresh detector parameters (the structure learned perception loads or trains into);
    None with oracle perception."""
    if config.perception != "learned":
        return None
    return detect.init_params(key, config.env, config.detect)


def _bc_step_shapes(trainer, config, k_init, k_bc) -> tuple:
    """The BC step's arguments, ``(state, key)``, as shapes (``jax.eval_shape`` traces the
    initial parameters, the detector's and ``bc_init``, and computes nothing): the same
    shapes and dtypes as the arguments of the stage's first call, so compiling for them
    fills the cache that call reads."""
    params = jax.eval_shape(trainer.init_params, k_init)
    det = jax.eval_shape(lambda k: _det_like(config, k), jax.random.PRNGKey(0))
    return (jax.eval_shape(trainer.bc_init, params, k_bc, det),
            jax.eval_shape(lambda k: jax.random.fold_in(k, 0), k_bc))


def _submit_compiles(pre: Precompiler, trainer, config, stages, ckpts, params0, clip_like,
                     det_like, val_small, keys) -> None:
    """Queue, in the order the stages need them, the steps after BC the run will call."""
    k_grpo, k_eval = keys
    knobs = grpo_knobs(config)
    bc_left = _unfinished(ckpts, stages, "bc", config.bc.steps)
    grpo_left = _unfinished(ckpts, stages, "grpo", config.grpo.iterations)
    quick_eval = bc_left or grpo_left  # the in-training evaluations run
    if quick_eval:
        pre.submit("quick_eval", trainer.evaluate_rollout,
                   lambda: (params0, val_small, k_eval, det_like))
    if grpo_left:
        pre.submit("grpo", trainer.grpo_step,
                   lambda: (trainer.grpo_init(params0, clip_like, k_grpo, det_like),
                            jax.random.fold_in(k_grpo, 0), knobs))
    if "eval" in stages and config.eval.splits:
        split = config.eval.splits[0]

        @functools.cache  # the episodes are built once, for both evaluation programs
        def eval_args():
            return (splits.make_split(split, config.eval.episodes, config.env),
                    jax.random.fold_in(k_eval, splits.SPLITS.index(split)))

        block = config.eval.block
        if not (quick_eval and block == val_small.start_pose.shape[0]):
            # (else the blocks are the quick evaluation's shapes, compiled above)
            take = lambda e: jax.tree.map(lambda x: x[:block], e) if block else e
            pre.submit("eval", trainer.evaluate_rollout,
                       lambda: (params0, take(eval_args()[0]), eval_args()[1], det_like))
        pre.submit("baselines", trainer.evaluate_baselines, eval_args)
        if oracle_row(config):
            pre.submit("eval_oracle", trainer.evaluate_oracle, lambda: (params0, *eval_args()))


def _train_encoder(config, key, like) -> tuple:
    """The ``clip`` stage's work: ψ_I, ψ_T trained from ``key`` (or, with
    ``clip.pretrained``, loaded into the structure of ``like``) and their metrics, the
    held-out retrieval accuracy among 16 test-split descriptions included."""
    if config.clip.pretrained:
        params = pretrained.load_clip(config.clip.pretrained, like)
        metrics = {"clip/pretrained": 1.0}
    else:
        params, metrics = clip.train_clip(key, config.env, config.clip)
    n_ret = 16
    metrics.update({"clip/retrieval_top1_test": float(clip.retrieval_accuracy(
        params, key, config.env, n_ret, "test")), "clip/retrieval_chance": 1.0 / n_ret})
    return params, metrics


def _run_stages(config, run_dir, stages, progress, logger, trainer, ckpts, pre, val_small,
                clip_like, det_like, params0, keys, overlap, setup_s) -> dict:
    k_clip, k_det, k_bc, k_grpo, k_eval = keys
    clock = {"setup": setup_s, "start": time.time()}

    def lap(stage):  # wall time of each stage, compilation the thread did not hide included
        now = time.time()
        clock[stage], clock["start"] = now - clock["start"], now

    # ---- stages: the frozen image–text encoder ψ_I, ψ_T and learned perception (the
    # detector and grounding head, frozen afterwards). Independent of each other: with
    # ``overlap`` the encoder trains in a second thread while the detector trains here.
    train_clip = (ckpts["clip"].latest_step() is None
                  and ("clip" in stages or "grpo" in stages))

    def finish_clip(trained):
        """The encoder's parameters: restored, else ``trained`` (logged and saved), else the
        untrained shapes (no stage of this call uses it)."""
        if not train_clip:
            return ckpts["clip"].restore(clip_like)[0] if ckpts["clip"].latest_step() \
                is not None else clip_like
        params, cm = trained
        if progress:
            how = ("pretrained (" + config.clip.pretrained + ")" if config.clip.pretrained
                   else f"loss {cm['clip/loss']:.3f}")
            print(f"clip: {how}, held-out retrieval top-1 "
                  f"{cm['clip/retrieval_top1_test']:.2f} (chance "
                  f"{cm['clip/retrieval_chance']:.3f})")
        done = 0 if config.clip.pretrained else config.clip.steps  # steps run here
        logger.log("clip", done, cm)
        ckpts["clip"].save(done, params)
        return params

    if train_clip and progress and not config.clip.pretrained:
        print(f"clip: training the frozen image-text encoder ({config.clip.steps} steps)")
    perceive = lambda: train_perception(config, stages, progress, logger, ckpts["detect"],
                                        det_like, k_det)
    if not (overlap and train_clip and det_like is not None):
        clip_params = finish_clip(_train_encoder(config, k_clip, clip_like) if train_clip else None)
        lap("clip")
        det_params = perceive()
        lap("detect")
    else:
        with concurrent.futures.ThreadPoolExecutor(1) as side:
            job = side.submit(lambda: (time.time(), _train_encoder(config, k_clip, clip_like),
                                       time.time()))
            det_params = perceive()
            lap("detect")
            t0, trained, t1 = job.result()
        # The encoder's own wall time beside the detector's, and the two together.
        clock["clip"], clock["overlap"] = t1 - t0, time.time() - clock["start"] + clock["detect"]
        clip_params = finish_clip(trained)
        clock["start"] = time.time()

    def quick_eval(params):
        pre.wait("quick_eval")
        per = trainer.evaluate_rollout(params, val_small, k_eval, det_params)[0]
        return summarize(jax.device_get(per))

    def train_stage(stage, step_fn, like, key, total, show):
        """Restore the stage's latest checkpoint (its later metrics are replayed) and run
        the iterations left."""
        state, start = restore_latest(ckpts[stage], like)
        if start:
            logger.truncate(stage, start)
        if stage not in stages:
            return state
        pre.wait(stage)
        return train_loop(stage, step_fn, state, key, start, total, ckpts[stage], logger,
                          cadence(config, stage), show,
                          eval_fn=lambda s: {"eval/sr": quick_eval(s.params)["sr"]},
                          progress=progress)

    # ---- stage 1: behaviour cloning
    bc_state = train_stage("bc", trainer.bc_step, trainer.bc_init(params0, k_bc, det_params),
                           k_bc,
                           config.bc.steps, ("bc/loss", "bc/accuracy", "eval/sr"))
    bc_params = bc_state.params
    lap("bc")

    # ---- stage 2: GRPO (the configured knobs: traced arguments of the compiled step)
    knobs = grpo_knobs(config)
    grpo_state = train_stage("grpo", lambda s, k: trainer.grpo_step(s, k, knobs),
                             trainer.grpo_init(bc_params, clip_params, k_grpo, det_params),
                             k_grpo,
                             config.grpo.iterations, ("train/return", "grpo/kl", "eval/sr"))
    params = grpo_state.params
    lap("grpo")

    results = {}
    if "eval" in stages:
        pre.wait("eval")
        pre.wait("baselines")
        pre.wait("eval_oracle")
        results, rollouts = evaluate_all(trainer, config, params, bc_params, k_eval, progress,
                                         det_params)
        # Which perception the rows were measured with, and the detector's held-out quality.
        det_hist = logger.history.get("detect", {})
        results["perception"] = dict(
            {"mode": config.perception},
            **{k.split("/", 1)[1]: v[-1][1] for k, v in det_hist.items()
               if k.startswith("detect/") and not k.endswith("_s")})
        with open(os.path.join(run_dir, "results.json"), "w") as f:
            json.dump(results, f, indent=2)
        with open(os.path.join(run_dir, "results.md"), "w") as f:
            f.write(results_markdown(results, config))
        make_plots(config, logger, run_dir, *_plot_source(rollouts))
    lap("eval")
    times = {f"time/{k}_s": round(v, 1) for k, v in clock.items() if k != "start"}
    logger.log("time", 0, times)
    print(wall_times_line(clock))
    logger.close()
    for c in ckpts.values():
        c.close()
    return results


def wall_times_line(clock: dict) -> str:
    """The console's line of stage wall times, e.g. "stage wall times: setup 9 s, clip 40 s,
    detect 50 s, ...", where the encoder trained beside the detector "clip 40 s beside
    detect 50 s (both 52 s)"."""
    parts = [f"{k} {clock[k]:.0f} s" for k in ("setup", "clip", "detect", "bc", "grpo", "eval")
             if k in clock]
    if "overlap" in clock:
        parts = [p for p in parts if not p.startswith(("clip ", "detect "))]
        parts.insert(1, f"clip {clock['clip']:.0f} s beside detect {clock['detect']:.0f} s "
                        f"(both {clock['overlap']:.0f} s)")
    return "stage wall times: " + ", ".join(parts)


def train_perception(config: TrainConfig, stages, progress, logger, ckpt, det_like, key):
    """The ``detect`` stage: the learned detector's parameters (restored when checkpointed,
    else trained when this call runs the stage or one that acts on perception, as the
    encoder is for GRPO), or None with oracle perception.

    Training is one call of :func:`s2d_jax.rl.detect.train_detector` from the stage key, so
    a run killed inside the stage retrains it to the same parameters on resume. Logged at
    the stage's last step: the training losses (``detect/loss`` …) and the held-out
    quality on val_unseen views (``detect/ap50``, ``detect/map50``, ``detect/recall``,
    ``detect/precision``, ``detect/cat_acc``, ``detect/col_acc``, ``detect/ground_recall``,
    ``detect/ground_precision``). With ``detect.pretrained`` the stage loads the named
    file instead (``rl/pretrained.py``) and logs, at step 0, its held-out quality and
    ``detect/pretrained`` 1.
    """
    if det_like is None:
        return None
    if ckpt.latest_step() is not None:
        return ckpt.restore(det_like)[0]
    if "detect" not in stages and not any(s in stages for s in NEEDS_PERCEPTION):
        return det_like  # no stage of this call acts on perception
    d_cfg = config.detect
    if d_cfg.pretrained:  # frozen, from a file; its held-out quality measured here as well
        params, dm = detect_eval.load_and_assess(key, config.env, d_cfg, config.eval.episodes,
                                                 det_like)
        dm["detect/pretrained"] = 1.0
        if progress:
            print(detect_eval.summary_line(dm, f"pretrained ({d_cfg.pretrained})"))
        logger.log("detect", 0, dm)
        ckpt.save(0, params)
        return params
    bar = tqdm(total=d_cfg.steps, desc="detect", disable=not progress)

    def show(step, m):
        bar.update(step - bar.n)
        bar.set_postfix(loss=f"{m['detect/loss']:.3f}")

    params, dm = detect_eval.train_and_assess(key, config.env, d_cfg, config.eval.episodes,
                                              show)
    bar.close()
    if progress:
        print(detect_eval.summary_line(dm))
    logger.log("detect", d_cfg.steps, dm)
    ckpt.save(d_cfg.steps, params)
    return params


def oracle_row(config: TrainConfig) -> bool:
    """Whether the results carry "S2D, oracle perception (same policy)": with learned
    perception and ``eval.oracle_row`` (with oracle perception it is the policy's row)."""
    return config.eval.oracle_row and config.perception == "learned"


def evaluate_all(trainer, config: TrainConfig, params, bc_params, key, progress=True,
                 perception=None) -> dict:
    """Policy rows per split plus baseline rows, as DESIGN.md §7 lays out; ``perception``:
    the learned detector's parameters (None with oracle perception). With
    :func:`oracle_row`, ``results["oracle_perception"][split]``: the final policy on the
    simulator's exact detections and grounding, same episodes and keys."""
    results: dict = {"baselines": {b: {} for b in BASELINES}}
    if oracle_row(config):
        results["oracle_perception"] = {}
    rollouts = {}
    block = config.eval.block

    def policy_rows(p, episodes, k):
        """(per-episode metrics [B], the rollout) of the greedy policy ``p``; with
        ``eval.block`` one call per block of episodes (block b under ``fold_in(k, b)``), the
        rollout then of the first block only (what the plots draw from)."""
        if not block:
            return trainer.evaluate_rollout(p, episodes, k, perception)
        parts = [trainer.evaluate_rollout(
            p, jax.tree.map(lambda x, b=b: x[b * block:(b + 1) * block], episodes),
            jax.random.fold_in(k, b), perception) for b in range(config.eval.episodes // block)]
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *[q[0] for q in parts]), parts[0][1]

    for split in tqdm(list(config.eval.splits), desc="eval", disable=not progress):
        episodes = splits.make_split(split, config.eval.episodes, config.env)
        k = jax.random.fold_in(key, splits.SPLITS.index(split))
        per, roll = policy_rows(params, episodes, k)
        rollouts[split] = (episodes, per, roll)
        results[split] = summarize(jax.device_get(per))
        results["baselines"]["bc"][split] = summarize(
            jax.device_get(policy_rows(bc_params, episodes, k)[0]))
        for name, per_b in jax.device_get(trainer.evaluate_baselines(episodes, k)).items():
            results["baselines"][name][split] = summarize(per_b)
        if oracle_row(config):
            results["oracle_perception"][split] = summarize(
                jax.device_get(trainer.evaluate_oracle(params, episodes, k)))
    return results, rollouts


def results_markdown(results: dict, config: TrainConfig) -> str:
    aerial = config.env.protocol == "aerialvln"  # + nDTW, SDTW against the reference path
    cols = ("ne", "sr", "osr", "spl", "spl_clipped") + (("ndtw", "sdtw") if aerial else ())
    names = {"spl_clipped": "SPLc", "ndtw": "nDTW", "sdtw": "SDTW"}
    r = config.env.success_radius
    protocol = (f"AerialVLN protocol: NE in x/y; SR, OSR within {r:g} m in x/y; nDTW and SDTW "
                f"(x 100) against the reference path, normalised by {r:g} m. " if aerial else "")
    per = results.get("perception", {"mode": config.perception})
    seen = (f"learned perception (detector val_unseen AP@0.5 {per['ap50']:.2f}, grounding "
            f"recall {per['ground_recall']:.2f})" if "ap50" in per else
            f"{per['mode']} perception")
    lines = [f"# Results ({config.env.protocol} protocol, {seen})", "",
             protocol + "NE in metres; SR, OSR, SPL in percent. SPL is OpenFly's own formula (not "
             "clipped; it can exceed 100 when an agent stops inside the success radius short "
             "of the straight-line distance); SPLc is the standard SPL of Anderson et al. "
             "(2018), success x shortest / max(path, shortest).", "",
             "| split | method | " + " | ".join(names.get(c, c.upper()) for c in cols)
             + " | episodes |",
             "|---|---|" + "---|" * (len(cols) + 1)]
    for split in config.eval.splits:
        if split not in results:
            continue
        rows = [("S2D (BC+GRPO)", results[split])]
        if split in results.get("oracle_perception", {}):
            rows.append(("S2D, oracle perception (same policy)",
                         results["oracle_perception"][split]))
        rows += [(b, results["baselines"][b].get(split, {})) for b in BASELINES]
        for name, r in rows:
            vals = " | ".join(f"{r.get(c, float('nan')):.1f}" for c in cols)
            lines.append(f"| {split} | {name} | {vals} | {r.get('episodes', 0)} |")
    return "\n".join(lines) + "\n"


def _plot_source(rollouts: dict, n: int = 6):
    """The first ``n`` evaluated episodes of val_unseen (else the first split), on the host."""
    split = "val_unseen" if "val_unseen" in rollouts else next(iter(rollouts))
    episodes, per, roll = rollouts[split]
    take = lambda tree: jax.device_get(jax.tree.map(lambda x: x[:n], tree))
    take_t = lambda tree: jax.device_get(jax.tree.map(lambda x: x[:, :n], tree))
    roll = roll._replace(transitions=take_t(roll.transitions), start_pose=take(roll.start_pose),
                         final_state=None, num_steps=take(roll.num_steps))
    return split, take(episodes), take(per), roll


def make_plots(config: TrainConfig, logger: RunLogger, run_dir: str, split, eps, per, roll):
    """Learning curves, bird's-eye views of evaluated episodes, a DTA frame strip."""
    out = os.path.join(run_dir, "plots")
    os.makedirs(out, exist_ok=True)
    for stage in ("bc", "grpo"):
        hist = logger.history.get(stage, {})
        hist = {("eval/sr (val_unseen)" if k == "eval/sr" else k): v for k, v in hist.items()}
        viz.plot_curves(hist, os.path.join(out, f"curves_{stage}.png"), f"{stage} learning curves")
    vocab = language.default_vocabulary()
    paths = np.asarray(rollout.positions(roll))
    panels = []
    for b in range(paths.shape[0]):
        n = int(roll.num_steps[b])
        sc = jax.tree.map(lambda x, b=b: np.asarray(x[b]), eps.scene)
        panels.append({
            "scene": {"center": sc.center, "half": sc.half, "category": sc.category,
                      "color": sc.color, "valid": sc.valid},
            "mention": np.asarray(eps.mention_mask[b]),
            "reference": np.asarray(eps.reference[b][: int(eps.reference_len[b])]),
            "path": paths[b, : n + 1], "goal": np.asarray(eps.goal[b]),
            "instruction": vocab.decode(np.asarray(eps.tokens[b]), np.asarray(eps.token_mask[b])),
            "success": bool(per["success"][b]), "ne": float(per["ne"][b]),
        })
    viz.plot_birdseye(panels, os.path.join(out, f"birdseye_{split}.png"),
                      config.env.success_radius)
    # Egocentric strip of episode 0 with the key frames chosen at its last live step.
    n0 = max(1, min(int(roll.num_steps[0]), 16))
    tr = roll.transitions
    frames = np.asarray(tr.obs.rgb[:n0, 0])
    step = n0 - 1
    aux = {k: np.asarray(v[step, 0]) for k, v in tr.aux.items()}
    key_frames = _key_frame_steps(aux)
    viz.plot_frame_strip(frames, key_frames, prompt_to_text(aux["prompt"]),
                         panels[0]["instruction"], os.path.join(out, "frames_dta.png"), step)


def _key_frame_steps(aux: dict) -> list[int]:
    """Absolute frame indices τ of the DTA key frames chosen at one step (the policy's
    ``aux["key_step"]``: which frame a slot holds depends on ``model.history_retention``)."""
    return [int(s) for s, v in zip(aux["key_step"], aux["key_valid"]) if v]


__all__ = ["run", "evaluate_all", "results_markdown", "make_plots", "STAGES", "BASELINES"]
