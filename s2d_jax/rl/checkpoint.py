"""Orbax checkpoints of training state (params, optimiser state, RNG, counters).

One layout for every stage: ``<run_dir>/ckpt/<stage>/<n>/`` (:func:`stage_checkpointer`),
where ``n`` counts the stage's finished loop iterations (CLIP steps, BC steps, GRPO
iterations; not optimiser updates, of which a GRPO iteration takes E × minibatches), and
each holds ``state`` (the stage's pytree) and ``meta`` (the configuration's JSON and any
extra record). A resumed loop restarts at iteration ``n`` (:func:`restore_latest`).

Each stage writes into its own directory with a ``CheckpointManager``; writes
are atomic (orbax finalises a step directory only when it is complete), so a
run killed at any moment resumes from its last finished checkpoint. Every
checkpoint carries the JSON of the configuration that produced it, and a
restore under another configuration stops with one clear message. A field added to the
configuration since the checkpoint was written reads as its default there (the code before
the field behaved as its default does), so adding a field keeps earlier run directories
resumable while they are run with that default.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from s2d_jax.configs import TrainConfig, to_dict


class Checkpointer:
    """Thin wrapper over ``ocp.CheckpointManager`` for one training stage."""

    def __init__(self, directory: str, config_json: dict, max_to_keep: int = 2,
                 defaults: dict | None = None):
        self.directory = os.path.abspath(directory)
        # The configuration's field defaults (same layout): what a saved JSON that lacks a
        # key, written before that field existed, ran with. They fill the checkpoint's saved
        # configuration and this one alike: a tool that reads an older run's config.json
        # (experiments.grpo_from_bc, bc_diagnosis) asks for what that run ran with.
        self._defaults = (json.loads(json.dumps(defaults, default=float))
                          if defaults is not None else None)
        self._config = with_defaults(json.loads(json.dumps(config_json)), self._defaults)
        self._mngr = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True))

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def save(self, step: int, state: Any, extra: dict | None = None) -> None:
        meta = {"config": self._config, "extra": extra or {}}
        self._mngr.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))
        self._mngr.wait_until_finished()

    def _meta(self, step: int) -> dict:
        """The ``meta`` record saved at ``step``; ValueError naming the first entry of the
        configuration that differs from this checkpointer's."""
        meta = self._mngr.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))["meta"]
        saved = with_defaults(meta.get("config"), self._defaults)
        if saved != self._config:
            diff = _first_difference(saved, self._config)
            raise ValueError(f"checkpoint {self.directory} (step {step}) was written by another "
                             f"configuration: {diff}")
        return meta

    def check_config(self) -> None:
        """Raise restore's ValueError now if the latest checkpoint (if any) was written by
        another configuration: a resumed run checks every stage before it compiles or
        trains anything, instead of failing at the stage that restores it."""
        step = self.latest_step()
        if step is not None:
            self._meta(step)

    def restore(self, like: Any, step: int | None = None) -> tuple[Any, dict]:
        """Restore the state saved at ``step`` (default latest) into the structure of ``like``."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise ValueError(f"no checkpoint found in {self.directory}")
        meta = self._meta(step)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        try:
            restored = self._mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))["state"]
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"checkpoint {self.directory} (step {step}) does not match the "
                             f"expected state structure: {str(err).splitlines()[0]}") from None
        return jax.tree.map(_place_like, restored, like), meta.get("extra", {})

    def close(self) -> None:
        self._mngr.close()


def stage_checkpointer(run_dir: str, stage: str, config_json: dict) -> Checkpointer:
    """The checkpoints of ``stage`` in the run directory ``run_dir`` (module docstring);
    ``config_json`` is a ``TrainConfig``'s :func:`~s2d_jax.configs.to_dict`."""
    return Checkpointer(os.path.join(run_dir, "ckpt", stage), config_json,
                        defaults=to_dict(TrainConfig()))


def with_defaults(saved, defaults):
    """``saved`` (a configuration's JSON) with every key of ``defaults`` it lacks, at any
    depth, filled in from ``defaults``; keys only ``saved`` has stay (a removed field is a
    difference). Non-dict values are returned as they are."""
    if not (isinstance(saved, dict) and isinstance(defaults, dict)):
        return saved
    out = {k: with_defaults(v, defaults.get(k)) for k, v in saved.items()}
    out.update({k: v for k, v in defaults.items() if k not in saved})
    return out


def restore_latest(ckpt: Checkpointer, like: Any) -> tuple[Any, int]:
    """(state, n): the latest checkpoint and the iterations it had finished, or (like, 0)
    when there is none."""
    step = ckpt.latest_step()
    if step is None:
        return like, 0
    return ckpt.restore(like, step)[0], int(step)


def _place_like(restored, like):
    """Place a restored leaf as the training steps' own arrays are placed.

    Orbax returns arrays committed to a device; the jitted steps see uncommitted ones on a
    single device, and a committed argument is another signature to ``jit``: the first step
    after a resume would compile again. Leaves sharded over several devices keep the
    sharding of ``like``."""
    if isinstance(like, jax.Array) and len(like.sharding.device_set) > 1:
        return jax.device_put(restored, like.sharding)
    return jnp.asarray(np.asarray(restored))


def _first_difference(a, b, path: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
    return f"key {path!r}: saved {a!r}, current {b!r}"


# ----------------------------------------------------------------------------- frozen parameters


def save_params(path: str, tree: dict) -> str:
    """Write a parameter tree to ``path`` (atomic, overwrites): an orbax directory, or one
    msgpack file when ``path`` ends in ``.msgpack`` (:data:`PARAMS_FILE_SUFFIX`: the
    shipped pretrained perception, ``s2d_jax/assets``, one small file a model).

    ``tree`` holds the parameters and, under ``"meta"``, the static sizes (int scalars)
    that :func:`load_params` checks first. Used for the frozen models (ψ_I/ψ_T, detector).
    """
    path = os.path.abspath(path)
    if path.endswith(PARAMS_FILE_SUFFIX):
        from flax import serialization

        data = serialization.msgpack_serialize(jax.tree.map(np.asarray, jax.device_get(tree)))
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
        return path
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(path, tree, force=True)
        ckptr.wait_until_finished()
    return path


PARAMS_FILE_SUFFIX = ".msgpack"


def _on_this_device(saved) -> Any:
    """The saved tree's shapes and dtypes as restore targets on this process's first device.

    Restored without a target, orbax places each array where it was saved and refuses a
    checkpoint written on another machine ("Topology mismatch": parameters trained on a
    GPU, read on a laptop's CPU). The saved shapes are kept, so a checkpoint of another
    configuration still gets :func:`load_params`'s own message."""
    here = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=here), saved)


def _read_params_file(path: str, what: str) -> dict:
    """The nested dict of numpy arrays in a :func:`save_params` msgpack file."""
    from flax import serialization

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} parameter file {path!r} does not exist")
    try:
        with open(path, "rb") as f:
            return serialization.msgpack_restore(f.read())
    except Exception as err:  # noqa: BLE001 - re-raised with the path named
        raise ValueError(f"{what} parameter file {path!r} could not be read: {err}") from None


def load_params(path: str, want: dict, what: str) -> dict:
    """Restore a :func:`save_params` checkpoint into the structure and dtypes of ``want``.

    Raises FileNotFoundError naming ``path`` if it is missing; ValueError naming ``what``,
    the path and the first differing entry if it was written for another configuration:
    the static sizes under ``"meta"`` first (the clearest message), then the shapes.
    """
    path = os.path.abspath(path)
    if path.endswith(PARAMS_FILE_SUFFIX):
        restored = _read_params_file(path, what)
    else:
        if not os.path.isdir(path):
            raise FileNotFoundError(f"{what} checkpoint {path!r} does not exist")
        with ocp.StandardCheckpointer() as ckptr:
            try:
                restored = ckptr.restore(path,
                                         _on_this_device(ckptr.metadata(path).item_metadata))
            except Exception as err:  # noqa: BLE001 - re-raised with the path named
                raise ValueError(f"{what} checkpoint {path!r} could not be read: {err}") \
                    from None
    flat_want = dict(jax.tree_util.tree_flatten_with_path(want)[0])
    flat_got = dict(jax.tree_util.tree_flatten_with_path(restored)[0])
    if set(flat_want) != set(flat_got):
        missing = sorted(map(jax.tree_util.keystr, set(flat_want) ^ set(flat_got)))
        raise ValueError(f"{what} checkpoint {path!r} does not match the expected parameter "
                         f"structure; differing entries: {missing[:4]}")
    is_meta = lambda kp: jax.tree_util.keystr(kp[:1]) == "['meta']"
    for kp in sorted(flat_want, key=lambda kp: not is_meta(kp)):
        ref, got = flat_want[kp], flat_got[kp]
        if is_meta(kp):
            name = kp[-1].key  # a size by its field name
            if np.shape(got) != () or int(got) != int(ref):
                raise ValueError(f"{what} checkpoint {path!r} was written for another "
                                 f"configuration: {name} is {got}, expected {ref}")
        elif np.shape(got) != np.shape(ref):
            raise ValueError(f"{what} checkpoint {path!r}: {jax.tree_util.keystr(kp)} has "
                             f"shape {np.shape(got)}, expected {np.shape(ref)}")
    leaves = [jnp.asarray(flat_got[k], jnp.asarray(flat_want[k]).dtype) for k in flat_want]
    return jax.tree.unflatten(jax.tree.structure(want), leaves)
