"""Where a compiled program spends its time: device time per named scope and per kernel.

``experiments/bench.py --profile DIR`` calls ``profile_breakdown`` after timing the
policy and GRPO sections: one more run under ``jax.profiler.trace``, then every device
event that carries an ``hlo_op`` is charged to the first scope of ``SCOPES`` found in its
HLO instruction's ``op_name`` (the JAX name stack: the policy's parts, the rollout's
agent / env / reward, the update). The trace itself stays in DIR for TensorBoard or
Perfetto; the breakdown is returned and written as ``DIR/<name>_breakdown.json``.

Kernels XLA fuses across scopes are charged to the scope of the fusion's root
instruction, so the split is indicative at fusion boundaries. On a GPU, XLA replays runs of
kernels as command buffers (CUDA graphs) that appear as one ``command_buffer_N`` event
without a name stack (charged to "other"); ``bench.py --profile`` therefore switches them
off (``--xla_gpu_enable_command_buffer=``), which also applies to the figures it times.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import re

import jax

# Innermost first: an op under .../agent/.../vision is charged to "vision".
SCOPES = ("vision", "spatial_encoding", "grounding", "graph_update", "topology", "dta", "loc",
          "decoder", "history_push", "env_step", "reward", "agent", "update")
# The phases of a training iteration (rollout: agent, env, reward; then the update).
PHASES = ("update", "agent", "env_step", "reward")

_INSTR = re.compile(r'^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?op_name="([^"]*)"', re.M)


def op_names(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its ``op_name`` metadata (the JAX name stack)."""
    return {m.group(1): m.group(2) for m in _INSTR.finditer(hlo_text)}


def scope_of(op_name: str, scopes=SCOPES) -> str:
    parts = set(re.split(r"[/()]", op_name))
    for s in scopes:
        if s in parts:
            return s
    return "other"


def _device_events(xplane_path: str):
    """(hlo_op, duration_ns) of every accelerator event; host-thread events on CPU."""
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(xplane_path)
    planes = [p for p in pd.planes if p.name.startswith("/device:")]
    if not planes:  # CPU backend: XLA's thunks run on host threads
        planes = [p for p in pd.planes if p.name == "/host:CPU"]
    for plane in planes:
        for line in plane.lines:
            for ev in line.events:
                stats = dict(ev.stats)
                if "hlo_op" in stats:
                    yield str(stats["hlo_op"]), float(ev.duration_ns)


def profile_breakdown(name: str, fn, make_args, out_dir: str, runs: int = 1,
                      top: int = 30) -> dict:
    """Trace ``runs`` calls of jitted ``fn(*make_args())`` and summarise.

    ``fn`` should already be compiled and warm (bench timed it); ``make_args`` returns
    fresh arguments per call, so ``fn`` may donate them. Returns ``{"device_ms": total per
    call, "scopes": {scope: ms per call}, "phases": {...}, "scopes_by_phase": {phase:
    {scope: ms}}, "top_kernels": [...]}``.
    """
    names = op_names(fn.lower(*make_args()).compile().as_text())
    trace_dir = os.path.join(out_dir, name)
    calls = [make_args() for _ in range(runs)]
    jax.block_until_ready(calls)
    with jax.profiler.trace(trace_dir):
        for args in calls:
            jax.block_until_ready(fn(*args))
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))
    if not paths:
        raise RuntimeError(f"profile {name}: no .xplane.pb written under {trace_dir}")
    by_scope: dict[str, float] = collections.defaultdict(float)
    by_phase: dict[str, float] = collections.defaultdict(float)
    by_op: dict[str, float] = collections.defaultdict(float)
    count: dict[str, int] = collections.defaultdict(int)
    cross: dict = collections.defaultdict(lambda: collections.defaultdict(float))
    for op, ns in _device_events(paths[-1]):
        scope, phase = scope_of(names.get(op, "")), scope_of(names.get(op, ""), PHASES)
        by_scope[scope] += ns
        by_phase[phase] += ns
        cross[phase][scope] += ns
        by_op[op] += ns
        count[op] += 1
    total = sum(by_scope.values())
    ms = lambda ns: round(ns / 1e6 / runs, 3)
    out = {
        "device_ms": ms(total),
        "kernels_per_call": round(sum(count.values()) / runs),
        "scopes": {s: ms(v) for s, v in sorted(by_scope.items(), key=lambda kv: -kv[1])},
        "phases": {s: ms(v) for s, v in sorted(by_phase.items(), key=lambda kv: -kv[1])},
        # the policy's parts within each phase (rollout agent vs update, say)
        "scopes_by_phase": {p: {s: ms(v) for s, v in sorted(d.items(), key=lambda kv: -kv[1])}
                            for p, d in cross.items()},
        "top_kernels": [
            {"hlo_op": op, "ms": ms(ns), "launches": count[op] // runs,
             "scope": scope_of(names.get(op, "")), "op_name": names.get(op, "")[-160:]}
            for op, ns in sorted(by_op.items(), key=lambda kv: -kv[1])[:top]],
    }
    with open(os.path.join(out_dir, f"{name}_breakdown.json"), "w") as f:
        json.dump(out, f, indent=2)
    return out


__all__ = ["SCOPES", "PHASES", "op_names", "scope_of", "profile_breakdown"]
