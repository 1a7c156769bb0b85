"""Seeds (and traced knobs) vmapped inside one compiled program per variant.

:func:`make_programs` wraps a :class:`~s2d_jax.rl.train.Trainer`'s pure steps in
``jax.jit(jax.vmap(...))``: the leading axis N of every state, key and knob argument is a
batch of *members* (seeds, or variants × seeds of the reward sweep), so N members train as
one program, compiled once (``Programs.traces`` counts the traces). Nothing else changes:
member n runs exactly the computation the trainer runs for it alone (tests/test_sweep.py).

Keys follow the main job (``s2d_jax.experiment.stage_keys``): seed s uses the stage keys of
``PRNGKey(s)`` and step i of a stage ``fold_in(stage_key, i)``, so member "seed s" of a
sweep is the main job's seed s for the same configuration (and the same frozen encoders).

The frozen parameters every member shares — the detector of learned perception
(``TrainState.perception``, None in oracle mode) and the GRPO reward's ψ_I, ψ_T
(``TrainState.clip_params``) — are *not* stacked: they enter each program once, unbatched
(``in_axes=None``; :data:`STATE_AXES` for the train state), so the detector's convolutions
run over the N·B views with one kernel and the state holds one copy, not N.

Shapes: N members, B episodes, T iterations of a stage, L noise settings.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from s2d_jax.configs import NoiseParams
from s2d_jax.experiment import stage_keys
from s2d_jax.rl.grpo_step import GRPOKnobs
from s2d_jax.rl.tracing import TraceCounter
from s2d_jax.rl.train import Trainer
from s2d_jax.rl.train_state import TrainState

STAGE_INDEX = {"clip": 0, "init": 1, "bc": 2, "grpo": 3, "eval": 4, "detect": 5}
# vmap axes of a member-batched TrainState: the member axis 0 everywhere except the frozen
# encoders every member shares (one unbatched copy; module docstring).
STATE_AXES = TrainState(params=0, opt_state=0, ref_params=0, clip_params=None,
                        perception=None, step=0, skipped=0, rng=0, stream=0)


def seed_keys(seeds: Sequence[int], stage: str) -> jnp.ndarray:
    """[N, 2] the stage key of each seed, as the main job derives it."""
    i = STAGE_INDEX[stage]
    return jnp.stack([stage_keys(int(s))[i] for s in seeds])


_fold = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)))


def fold(keys: jnp.ndarray, i) -> jnp.ndarray:
    """[N, 2] ``fold_in(keys[n], i)`` for every member."""
    return _fold(keys, jnp.asarray(i, jnp.uint32))


def stack(trees: Sequence) -> object:
    """Stack pytrees along a new leading member axis."""
    return jax.tree.map(lambda *x: jnp.stack(x), *trees)


def take(tree, idx) -> object:
    """Members ``idx`` (an int array or slice) of a member-stacked pytree."""
    return jax.tree.map(lambda x: x[idx], tree)


def uncommitted(tree) -> object:
    """``tree`` with every leaf a fresh uncommitted array, as the steps' own inputs are:
    arrays restored by orbax are committed to a device, another signature to ``jit`` (the
    second call would compile the step again)."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)


def tile(tree, reps: int) -> object:
    """[N, ...] -> [reps·N, ...]: the N members repeated ``reps`` times (member-major)."""
    return jax.tree.map(lambda x: jnp.concatenate([x] * reps), tree)


class Programs(NamedTuple):
    """The vmapped, jitted programs of one trainer (one static configuration)."""

    trainer: Trainer
    # ``perception``: the shared frozen detector (unbatched), or None in oracle mode.
    init_params: Callable  # (keys [N]) -> params [N], the trainer's init per member
    bc_init: Callable  # (params [N], keys [N], perception) -> TrainState [N] (STATE_AXES)
    bc_step: Callable  # jitted (state [N], keys [N]) -> (state [N], metrics {name: [N]})
    grpo_init: Callable  # (params [N], clip_params, keys [N], perception) -> TrainState [N]
    grpo_step: Callable  # jitted (state [N], keys [N], knobs [N]) -> (state, metrics [N])
    # jitted (params [N], episodes [B], keys [N], perception) -> {name: [N, B]}
    evaluate: Callable
    # jitted (params [N], episodes [B], keys [N], noise [L], perception) -> {name: [L, N, B]}
    evaluate_noise: Callable
    traces: TraceCounter  # by program name: 1 after any number of calls of one shape


def make_programs(trainer: Trainer) -> Programs:
    """:class:`Programs` for ``trainer``; each compiles on first call."""
    traces = TraceCounter()

    def jit(name, fn, **kw):
        fn = traces.counted(name, fn)
        fn.__name__ = fn.__qualname__ = name  # the XLA program's name: jit(<name>)
        return jax.jit(fn, **kw)

    def init_params(keys):
        # The trainer's own jitted init, member by member: exactly the main job's θ_0.
        return stack([trainer.init_params(k) for k in keys])

    ev = jax.vmap(lambda p, e, k, det: trainer.evaluate(p, e, k, None, det),
                  in_axes=(0, None, 0, None))
    ev_noise = jax.vmap(jax.vmap(trainer.evaluate, in_axes=(0, None, 0, None, None)),
                        in_axes=(None, None, None, 0, None))
    ax = STATE_AXES
    return Programs(
        trainer=trainer, init_params=init_params,
        bc_init=jax.jit(jax.vmap(trainer.bc_init, in_axes=(0, 0, None), out_axes=ax)),
        bc_step=jit("bc_step", jax.vmap(trainer.bc_step, in_axes=(ax, 0), out_axes=(ax, 0)),
                    donate_argnums=0),
        grpo_init=jax.jit(jax.vmap(trainer.grpo_init, in_axes=(0, None, 0, None),
                                   out_axes=ax)),
        grpo_step=jit("grpo_step", jax.vmap(trainer.grpo_step, in_axes=(ax, 0, 0),
                                            out_axes=(ax, 0)), donate_argnums=0),
        evaluate=jit("evaluate", ev),
        evaluate_noise=jit("evaluate_noise", ev_noise),
        traces=traces)


def run_stage(step: Callable, state, keys, total: int, desc: str, progress: bool = True,
              args: tuple = (), show: str | None = None, clock: dict | None = None):
    """Iterations 0 .. total-1 of ``step(state, fold(keys, i), *args) -> (state, metrics)``
    with a progress bar. Returns (state, curves {name: [N, total]} numpy).

    ``clock``, if given, accumulates ``first_s`` (the first call, waited for: tracing and
    compilation included) and ``rest_s`` (the other ``total − 1`` calls, waited for): the
    steady cost of a stage apart from its compilation, which the stage's wall time mixes.
    """
    bar = tqdm(range(total), desc=desc, disable=not progress, dynamic_ncols=True, leave=True)
    every = max(1, total // 20)
    history = []
    t0 = time.perf_counter()
    for i in bar:
        state, m = step(state, fold(keys, i), *args)
        if i == 0 and clock is not None:
            jax.block_until_ready(state)
            t1 = time.perf_counter()
            clock["first_s"] = clock.get("first_s", 0.0) + (t1 - t0)
        history.append(m)
        if show is not None and show in m and ((i + 1) % every == 0 or i + 1 == total):
            bar.set_postfix({show.split("/")[-1]: f"{float(jnp.mean(m[show])):.3g}"})
    if clock is not None:
        jax.block_until_ready(state)
        clock["rest_s"] = clock.get("rest_s", 0.0) + (time.perf_counter() - t1)
    bar.close()
    curves = {k: np.stack([np.asarray(h[k]) for h in history], axis=1) for k in history[0]}
    return state, curves


def map_chunks(fn: Callable, n: int, chunk: int, *trees):
    """``fn(*trees)`` over the member axis in chunks of ``chunk`` members (0: all at once).

    The last chunk is padded with copies of its first member (results dropped), so every
    call has one shape and reuses one compiled program. Outputs: pytrees whose leaves have
    the member axis first, concatenated.
    """
    if chunk <= 0 or chunk >= n:
        return fn(*trees)
    outs = []
    for lo in range(0, n, chunk):
        idx = np.arange(lo, lo + chunk)
        real = idx < n
        idx = np.where(real, idx, lo)
        out = fn(*(take(t, jnp.asarray(idx)) for t in trees))
        outs.append(jax.tree.map(lambda x, r=real: np.asarray(x)[r], out))
    return jax.tree.map(lambda *x: np.concatenate(x), *outs)


def is_device_oom(err: BaseException) -> bool:
    """Whether ``err`` is XLA running out of device memory. On a GPU it surfaces at the
    first host read of a result (``float(...)``, ``device_get``), not at the call."""
    return isinstance(err, jax.errors.JaxRuntimeError) and "RESOURCE_EXHAUSTED" in str(err)


def map_chunks_fitting(fn: Callable, n: int, chunk: int, *trees, on_shrink=None):
    """:func:`map_chunks`, halving the chunk (``chunk`` 0: all ``n`` members) each time a
    call runs out of device memory, down to one member a call, which re-raises.

    Measured need (one H100, `full` preset): the reward sweep's 15 GRPO members in one
    call asked for a 140 GiB buffer. A retry recomputes every chunk from the start
    (results are identical: member m's computation does not depend on its chunk) and
    compiles one program for the new chunk shape. Returns (outputs, chunk used)."""
    size = chunk if 0 < chunk < n else n
    while True:
        try:
            # Wait here: an asynchronous failure must surface inside this try.
            return jax.block_until_ready(map_chunks(fn, n, size, *trees)), size
        except jax.errors.JaxRuntimeError as err:
            if not is_device_oom(err) or size <= 1:
                raise
            size = (size + 1) // 2
            if on_shrink is not None:
                on_shrink(size, err)


def knobs_for(trainer: Trainer, rewards: Sequence[dict]) -> GRPOKnobs:
    """[N] GRPO knobs: the trainer's configured knobs with each member's reward overrides."""
    base = trainer.grpo_knobs
    members = [base.replace(reward=base.reward.replace(
        **{k: jnp.asarray(v, jnp.float32) for k, v in r.items()})) for r in rewards]
    return stack(members)


def noise_batch(settings) -> NoiseParams:
    """[L] stacked :class:`NoiseParams` (float32 leaves) of the grid's settings."""
    return stack([jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), s.params())
                  for s in settings])
