"""Training state, the one optimiser of both stages, and the guarded update.

Behaviour cloning and GRPO share :class:`TrainState`, :func:`make_optimizer` (Adam with
global-norm clipping on :func:`lr_schedule`) and :func:`guarded_update`, which applies an
update only when its loss and gradient are finite.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec


@struct.dataclass
class TrainState:
    """Everything a stage needs to continue: params, optimiser, counters, RNG."""

    params: Any  # π_θ parameters (pytree)
    opt_state: Any  # optax state of make_optimizer
    ref_params: Any  # frozen π_ref (GRPO); None during BC
    clip_params: Any  # frozen ψ_I, ψ_T of the composite reward (GRPO); None during BC
    perception: Any  # frozen detector + grounding head (learned perception); None: oracle
    step: jnp.ndarray  # [] int32 updates attempted
    skipped: jnp.ndarray  # [] int32 updates skipped for non-finite loss/gradient
    rng: jnp.ndarray  # PRNG key carried across steps (checkpointed)
    # Streamed BC (BCConfig.chunk > 0): the envs and carries that go on into the next step
    # (rl/bc_step.py, BCStream); None otherwise, and the state has the same leaves as before.
    stream: Any = None


def lr_schedule(lr: float, total_steps: int) -> optax.Schedule:
    """Warm-up from lr/10 to ``lr`` over min(20, 10 %) of ``total_steps``, then cosine
    decay back to lr/10 at ``total_steps`` (and lr/10 after it)."""
    total = max(int(total_steps), 1)
    warmup = max(1, min(20, total // 10))
    return optax.warmup_cosine_decay_schedule(0.1 * lr, lr, warmup, max(total, warmup + 1),
                                              end_value=0.1 * lr)


def make_optimizer(lr: float, total_steps: int, max_grad_norm: float):
    """Adam on :func:`lr_schedule` after clipping the gradient's global norm."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm),
                       optax.adam(lr_schedule(lr, total_steps)))


def new_train_state(params, optimizer, key, ref_params=None, clip_params=None,
                    perception=None, mesh: Mesh | None = None, stream=None) -> TrainState:
    """A state at update 0 for ``params`` (taken as they are: copy what the caller keeps,
    since the steps donate their state).

    With a ``mesh`` every leaf is replicated over it, as the steps return it: otherwise the
    second call sees other input shardings than the first and compiles the step again.
    """
    state = TrainState(params=params, opt_state=optimizer.init(params),
                       ref_params=ref_params, clip_params=clip_params, perception=perception,
                       step=jnp.zeros((), jnp.int32), skipped=jnp.zeros((), jnp.int32),
                       rng=jnp.copy(key), stream=stream)
    if mesh is not None:
        state = jax.device_put(state, NamedSharding(mesh, PartitionSpec()))
    return state


def tree_finite(tree) -> jnp.ndarray:
    """[] bool: every leaf of ``tree`` is finite everywhere (True for an empty tree)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def guarded_update(optimizer, state: TrainState, loss, grads) -> tuple[TrainState, jnp.ndarray]:
    """Apply the update only when loss and gradients are finite; count skips.

    A skipped update leaves params and optimiser state as they were (the NaN never reaches
    Adam's moments) and increments ``state.skipped``. Returns (state, ok [] bool).
    """
    ok = jnp.isfinite(loss) & tree_finite(grads)
    safe_grads = jax.tree.map(lambda g: jnp.where(ok, g, jnp.zeros_like(g)), grads)
    updates, opt_state = optimizer.update(safe_grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
    state = state.replace(params=keep(params, state.params),
                          opt_state=keep(opt_state, state.opt_state),
                          skipped=state.skipped + (~ok).astype(jnp.int32))
    return state, ok
