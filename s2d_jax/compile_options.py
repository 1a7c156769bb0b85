"""How this process compiles: XLA's CPU back end at LLVM optimisation level 1 (set before
JAX starts its backend), and, on request, a persistent compilation cache.

The programs here are loops of small kernels (a scan over 40 time steps of a policy at
batch 8, env steps, renders), whose machine code LLVM's heavier passes hardly speed up,
while compiling them is a large part of a 2-core run: the quick preset builds about 340 s
of CPU time of programs (docs/PERFORMANCE.md). Measured on machine D (AMD EPYC Zen 3,
2 vCPU), the quick preset's sizes, each program compiled cold:

* BC step: 90 -> 72-77 s of compile CPU; a step 0.549 / 0.536 s (median of 24 calls, the
  default / level 1, alternated in one process), the loss equal to 6 digits;
* GRPO step: 117 -> 96 s of compile CPU; an iteration 2.2-2.5 / 2.0-2.9 s.

Level 0 compiles faster still (the GRPO step in 77 s) but ran its iteration in 10 s instead
of 2.2 s.

The level is a debug option of every program the process compiles, so it is set once, in
``XLA_FLAGS``, before the backend starts (XLA reads the variable then): the entry points
under experiments/ call :func:`use_cpu_level` first (experiments/entry.py). Only a process that
will run on the CPU gets it (``JAX_PLATFORMS=cpu``, or no accelerator plugin installed):
on a GPU host the kernels keep XLA's defaults. A level the user sets in ``XLA_FLAGS`` wins,
and ``S2D_CPU_OPT_LEVEL=0`` leaves XLA's default everywhere.
"""

from __future__ import annotations

import importlib.util
import os
import pkgutil
import sys

FLAG = "--xla_backend_optimization_level=1"
OPT_OUT = "S2D_CPU_OPT_LEVEL"


def accelerator_plugins() -> list[str]:
    """Installed JAX accelerator backends: ``jax_plugins`` modules (CUDA, ROCm) and
    ``libtpu``; [] on a CPU-only install."""
    found = []
    spec = importlib.util.find_spec("jax_plugins")
    if spec is not None and spec.submodule_search_locations:
        found += [m.name for m in pkgutil.iter_modules(spec.submodule_search_locations)]
    if importlib.util.find_spec("libtpu") is not None:
        found.append("libtpu")
    return found


def cpu_xla_flags(environ: dict, plugins: list[str]) -> str | None:
    """The ``XLA_FLAGS`` to run with, or None where nothing should change: opted out, a
    level set already, or a process that may run on an accelerator (``JAX_PLATFORMS``
    naming another platform, or, unset, an accelerator plugin installed)."""
    if environ.get(OPT_OUT, "1") == "0":
        return None
    flags = environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" in flags:
        return None
    platforms = environ.get("JAX_PLATFORMS", "").strip().lower()
    cpu_only = platforms == "cpu" if platforms else not plugins
    if not cpu_only:
        return None
    return f"{flags} {FLAG}".strip()


def use_cpu_level() -> bool:
    """Add :data:`FLAG` to this process's ``XLA_FLAGS`` where :func:`cpu_xla_flags` says so;
    True if it did. Call it before the first JAX computation: once the backend has
    started, one ``RuntimeError`` says it is too late."""
    flags = cpu_xla_flags(dict(os.environ), accelerator_plugins())
    if flags is None:
        return False
    if "jax" in sys.modules:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            raise RuntimeError("compile_options.use_cpu_level: JAX's backend has started; "
                               "call it before the first JAX computation")
    os.environ["XLA_FLAGS"] = flags
    return True


def use_compile_cache(path: str, min_compile_s: float = 0.5) -> None:
    """Persistent XLA compilation cache in ``path`` (the ``--compile-cache`` option of the
    main job, ``experiments.grpo_from_bc`` and the sweeps): a process that compiles a
    program an earlier one compiled loads it instead, so a ``--resume`` after a lost machine,
    a repeated run of the same configuration, or a ``--workers`` sweep job skips those
    compiles (``grpo_from_bc``'s GRPO step is not the main job's program: it compiles its
    own, docs/PERFORMANCE.md). Programs that take under ``min_compile_s`` to compile are
    not stored."""
    if not path:
        raise ValueError("--compile-cache expects a directory")
    os.makedirs(path, exist_ok=True)
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
