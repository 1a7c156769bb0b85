"""XLA:CPU's LLVM level for the entry points (s2d_jax/compile_options.py): who gets the flag,
that a user's level and the opt-out win, that it is refused once the backend runs, and that
a process started with it computes what the default computes."""

import os
import subprocess
import sys

import pytest

from s2d_jax import compile_options as co

FLAG = "--xla_backend_optimization_level=1"


@pytest.mark.parametrize("environ, plugins, want", [
    ({}, [], FLAG),  # a CPU-only install
    ({"JAX_PLATFORMS": "cpu"}, ["xla_cuda13"], FLAG),  # CPU asked for on a GPU install
    ({}, ["xla_cuda13"], None),  # a GPU install: its kernels keep XLA's defaults
    ({"JAX_PLATFORMS": "cuda"}, [], None),
    ({"JAX_PLATFORMS": "cuda,cpu"}, [], None),
    ({"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}, [],
     "--xla_force_host_platform_device_count=4 " + FLAG),  # appended to the user's flags
    ({"XLA_FLAGS": "--xla_backend_optimization_level=3"}, [], None),  # the user's level wins
    ({"S2D_CPU_OPT_LEVEL": "0"}, [], None),  # opted out
    ({"S2D_CPU_OPT_LEVEL": "1"}, [], FLAG),
])
def test_who_gets_the_flag(environ, plugins, want):
    assert co.cpu_xla_flags(environ, plugins) == want


def test_too_late_once_the_backend_runs(monkeypatch):
    import jax

    jax.devices()  # the test process's backend has started
    monkeypatch.setenv("S2D_CPU_OPT_LEVEL", "1")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    with pytest.raises(RuntimeError, match="before the first JAX computation"):
        co.use_cpu_level()
    assert "XLA_FLAGS" not in os.environ


_CHILD = """
import sys
from s2d_jax.compile_options import use_cpu_level
applied = use_cpu_level()
import os, jax, jax.numpy as jnp, numpy as np
w = jnp.asarray(np.linspace(-0.5, 0.5, 16, dtype=np.float32).reshape(4, 4))
x = jnp.asarray(np.linspace(-1.0, 1.0, 40, dtype=np.float32).reshape(10, 4))
def step(h, xt):
    h = jnp.tanh(h @ w + xt)
    return h, h.sum()
_, s = jax.jit(lambda x: jax.lax.scan(step, jnp.zeros(4), x))(x)
print(applied, os.environ.get("XLA_FLAGS", ""), " ".join(f"{v:.6f}" for v in np.asarray(s)))
"""


def test_a_process_with_the_flag_computes_the_same():
    """Two fresh processes, with and without the flag: the flag reaches XLA_FLAGS before
    the backend starts, and a small scan gives the same numbers to float32 rounding."""
    def run(opt):
        env = dict(os.environ, S2D_CPU_OPT_LEVEL=opt, JAX_PLATFORMS="cpu")
        env.pop("XLA_FLAGS", None)
        out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                             text=True, timeout=300, check=True).stdout.split()
        return out[0], out[1:-10], [float(v) for v in out[-10:]]

    on, off = run("1"), run("0")
    assert on[0] == "True" and on[1] == [FLAG]
    assert off[0] == "False" and off[1] == []
    assert on[2] == pytest.approx(off[2], abs=1e-5)
