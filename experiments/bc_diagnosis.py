"""Where a trained policy departs from the expert: its greedy action against the expert's
label, step by step, in two rollouts of the same episodes.

    python -m experiments.bc_diagnosis RUN_DIR [--stage bc|grpo] [--split val_unseen]
        [--episodes 16] [--steps T] [--json OUT]

* **teacher-forced**: the expert flies (the states BC trains on); the policy's argmax is
  compared with the expert's action at every live step.
* **free flight**: the policy flies greedily (what evaluation does) and the expert labels
  every state it reaches (what DAgger would teach there).

For each: accuracy overall, at the steps where the expert's action changes (a turn's onset,
a climb, the STOP: where cloning errors compound) and elsewhere; the confusion matrix
(rows: expert label, columns: policy action); each episode's first disagreement; the share
of labels that are vertical moves; the last action of each episode (0 = STOP). The policy is
restored from the run's ``ckpt/<stage>`` (with its frozen detector under learned
perception), so a run killed after BC can be read too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def action_agreement(pred: np.ndarray, label: np.ndarray, mask: np.ndarray,
                     num_actions: int, vertical: tuple[int, ...] = ()) -> dict:
    """Agreement of the policy's actions with the expert's labels.

    pred, label [T, B] int; mask [T, B] bool (live steps). A step is a *change* where the
    label differs from the step before (t = 0 counts as one). Returns ``accuracy``,
    ``accuracy_at_changes``, ``accuracy_elsewhere``, ``changes`` (count), ``live_steps``,
    ``confusion`` [A, A] (rows label, columns pred), ``first_disagreement`` [B] (−1: none),
    ``vertical_label_share`` (labels in ``vertical`` among live steps).
    """
    pred, label, mask = np.asarray(pred), np.asarray(label), np.asarray(mask, bool)
    if not (pred.shape == label.shape == mask.shape) or pred.ndim != 2:
        raise ValueError(f"action_agreement: pred, label and mask must share one [T, B] "
                         f"shape, got {pred.shape}, {label.shape}, {mask.shape}")
    change = np.concatenate([np.ones_like(label[:1], bool), label[1:] != label[:-1]], 0)
    ok = pred == label
    rate = lambda sel: float(ok[sel].mean()) if sel.any() else float("nan")
    confusion = np.zeros((num_actions, num_actions), np.int64)
    np.add.at(confusion, (label[mask], pred[mask]), 1)
    wrong = ~ok & mask
    first = np.where(wrong.any(0), np.argmax(wrong, 0), -1)
    vert = np.isin(label, np.asarray(vertical, np.int64)) & mask
    return {"accuracy": rate(mask), "accuracy_at_changes": rate(mask & change),
            "accuracy_elsewhere": rate(mask & ~change), "changes": int((mask & change).sum()),
            "live_steps": int(mask.sum()), "confusion": confusion.tolist(),
            "first_disagreement": first.tolist(),
            "vertical_label_share": float(vert.sum() / max(int(mask.sum()), 1))}


def diagnose(run_dir: str, stage: str = "bc", split: str = "val_unseen", episodes: int = 16,
             steps: int | None = None) -> dict:
    """Both rollouts of ``episodes`` episodes of ``split`` (module docstring)."""
    import jax

    from s2d_jax.configs import from_dict
    from s2d_jax.envs import actions
    from s2d_jax.envs import splits as env_splits
    from s2d_jax.experiment import restore_trained, stage_keys
    from s2d_jax.rl import rollout
    from s2d_jax.rl.train import make_train

    with open(os.path.join(run_dir, "config.json")) as f:
        saved = json.load(f)
    cfg = from_dict(saved)
    trainer = make_train(cfg)
    k_eval = stage_keys(cfg.seed)[4]
    det, state = restore_trained(run_dir, saved, trainer, stage)
    env, reset_batch = trainer.env_for(det)
    eps = env_splits.make_split(split, episodes, cfg.env)
    horizon = steps or cfg.env.max_steps
    preset = cfg.env.preset
    table = actions.action_table(preset)
    vertical = tuple(int(a) for a in np.nonzero(table[:, 2] != 0)[0])
    key = jax.random.fold_in(k_eval, env_splits.SPLITS.index(split))

    @jax.jit
    def flown(params, beta):
        agent = rollout.policy_agent(trainer.policy, params, "greedy", expert_preset=preset,
                                     beta=beta)
        k_reset, k_roll = jax.random.split(key)
        roll = rollout.unroll(env, agent, reset_batch(k_reset, eps), k_roll, horizon)
        tr = roll.transitions
        return tr.action, tr.label, tr.logits.argmax(-1), tr.mask, roll.num_steps

    out = {"run_dir": run_dir, "stage": stage, "split": split, "episodes": episodes,
           "steps": horizon, "vertical_actions": list(vertical)}
    for name, beta in (("teacher_forced", 0.0), ("free_flight", 1.0)):
        act, label, pred, mask, num = jax.device_get(flown(state.params, beta))
        rec = action_agreement(pred, label, mask, actions.num_actions(preset), vertical)
        last = act[np.maximum(num - 1, 0), np.arange(num.shape[0])]
        rec.update(episode_steps=num.tolist(), last_action=last.tolist())
        out[name] = rec
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.bc_diagnosis",
                                description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--stage", choices=("bc", "grpo"), default="bc")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--steps", type=int, default=None, help="default: the env's max_steps")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from s2d_jax.configs import SPLITS

    cfg_path = os.path.join(args.run_dir, "config.json")
    ckpt = os.path.join(args.run_dir, "ckpt", args.stage)
    for ok, msg in ((os.path.exists(cfg_path), f"{cfg_path}: no such file (is "
                     f"{args.run_dir} a run directory?)"),
                    (os.path.isdir(ckpt), f"{ckpt}: no checkpoint of stage {args.stage!r}"),
                    (args.split in SPLITS, f"--split {args.split!r}: expected one of {SPLITS}"),
                    (args.episodes >= 1, f"--episodes must be >= 1, got {args.episodes}")):
        if not ok:
            print(f"error: {msg}", file=sys.stderr)
            return 2
    out = diagnose(args.run_dir, args.stage, args.split, args.episodes, args.steps)
    for name in ("teacher_forced", "free_flight"):
        r = out[name]
        print(f"{name}: accuracy {r['accuracy']:.3f} over {r['live_steps']} steps; at label "
              f"changes {r['accuracy_at_changes']:.3f} ({r['changes']}), elsewhere "
              f"{r['accuracy_elsewhere']:.3f}; vertical labels {r['vertical_label_share']:.1%}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
