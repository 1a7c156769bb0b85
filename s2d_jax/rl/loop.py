"""The one training loop of every stage: jitted steps, logs, quick evaluations,
checkpoints and a progress bar, in Python around a compiled step.

Iteration ``i`` runs ``step_fn(state, fold_in(stage_key, i))``, so a loop resumed at the
checkpoint of iteration ``n`` replays exactly the steps an uninterrupted loop takes after
it. Checkpoints are numbered by iterations done (``rl/checkpoint.py``'s layout).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
from tqdm.auto import tqdm

from s2d_jax.configs import TrainConfig


class Cadence(NamedTuple):
    """Iterations between a stage's log records, quick evaluations and checkpoints; the
    last iteration does all three. An evaluation happens on logged iterations only (its
    metrics go into that record)."""

    log_every: int
    eval_every: int
    checkpoint_every: int


def cadence(config: TrainConfig, stage: str) -> Cadence:
    """BC: the run's cadences in steps; GRPO: a record every iteration, an evaluation every
    ``grpo.eval_every`` iterations, checkpoints on the run's cadence in iterations."""
    if stage == "grpo":
        return Cadence(1, config.grpo.eval_every, config.checkpoint_every)
    return Cadence(config.log_every, config.eval_every, config.checkpoint_every)


def _postfix(m: dict, keys: tuple[str, ...]) -> dict:
    return {k.split("/")[-1]: f"{float(m[k]):.3g}" for k in keys if k in m}


def train_loop(stage: str, step_fn: Callable, state, stage_key, start: int, total: int,
               ckpt, logger, every: Cadence, show: tuple[str, ...] = (),
               eval_fn: Callable | None = None, progress: bool = True):
    """Run iterations ``start .. total - 1`` of ``stage``; returns the final state.

    ``step_fn(state, key) -> (state, metrics)``; ``ckpt.save(done, state)``
    (:class:`~s2d_jax.rl.checkpoint.Checkpointer`); ``logger.log(stage, done, metrics)``;
    ``eval_fn(state) -> metrics`` merged into the record of an evaluated iteration;
    ``show``: the metrics on the progress bar.
    """
    bar = tqdm(total=total, initial=start, desc=stage, disable=not progress, dynamic_ncols=True)
    for i in range(start, total):
        state, m = step_fn(state, jax.random.fold_in(stage_key, i))
        done = i + 1
        if done % every.log_every == 0 or done == total:
            m = jax.device_get(m)
            if eval_fn is not None and (done % every.eval_every == 0 or done == total):
                m.update(eval_fn(state))
            logger.log(stage, done, m)
            bar.set_postfix(_postfix(m, show))
        if done % every.checkpoint_every == 0 or done == total:
            ckpt.save(done, state)
        bar.update(1)
    bar.close()
    return state
