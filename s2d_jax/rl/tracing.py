"""Counting traces and compilations of jitted functions, by name.

A step that compiles once is what makes the Python loop thin (DESIGN.md §1.4). Two
things can break it: a new input signature (shape, dtype, weak type, static argument)
retraces the function, and other input placements (a committed or differently sharded
array) compile the same trace again. :class:`TraceCounter` counts the first,
:func:`count_compiles` both.
"""

from __future__ import annotations

import collections
import contextlib
import functools
from typing import Callable, Iterator

import jax.monitoring

# The event JAX records around every XLA compilation (persistent-cache hits included),
# with the program's name, e.g. ``jit(bc_step)``.
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


class TraceCounter:
    """How often each counted function's Python body ran: under ``jax.jit`` that is once
    per trace, so a count above 1 means the function was retraced."""

    def __init__(self):
        self._counts: collections.Counter = collections.Counter()

    def counted(self, name: str, fn: Callable) -> Callable:
        """``fn`` counting its calls under ``name`` (same signature and ``__name__``)."""

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            self._counts[name] += 1
            return fn(*args, **kwargs)

        return wrapper

    def __getitem__(self, name: str) -> int:
        return self._counts[name]

    def as_dict(self) -> dict[str, int]:
        return dict(self._counts)


@contextlib.contextmanager
def count_compiles() -> Iterator[collections.Counter]:
    """Count XLA compilations by program name while the context is open.

    ``with count_compiles() as n: step(state, key)`` leaves ``n["jit(bc_step)"] == 1`` if
    that call compiled (or loaded from the persistent cache) and 0 if it reused the
    in-memory executable.
    """
    counts: collections.Counter = collections.Counter()

    def listener(event: str, duration: float, **kwargs) -> None:
        if event == _COMPILE_EVENT:
            counts[kwargs.get("fun_name", "?")] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
