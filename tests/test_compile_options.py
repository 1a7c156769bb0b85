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


_CACHE_CHILD = """
import sys
from s2d_jax.compile_options import use_compile_cache
use_compile_cache(sys.argv[1], min_compile_s=0.0)
import jax, jax.numpy as jnp
from jax._src import monitoring
hits = []
monitoring.register_event_listener(lambda name, **kw: hits.append(name))
print(float(jax.jit(lambda x: jnp.sin(x) * 3.0 + 1.0)(jnp.float32(0.5))))
print(sum("cache_hits" in h for h in hits))
"""


def test_the_compile_cache_stores_a_program_that_a_second_process_loads(tmp_path):
    """use_compile_cache (the --compile-cache of the main job, grpo_from_bc and the
    sweeps): the first process writes its program into the directory, a second process
    with the same program loads it from there (JAX's cache-hit event) and computes the
    same value, sin(0.5)·3 + 1 = 2.438277."""
    cache = str(tmp_path / "xla")

    def run():
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        return subprocess.run([sys.executable, "-c", _CACHE_CHILD, cache], env=env,
                              capture_output=True, text=True, timeout=300,
                              check=True).stdout.split()

    first = run()
    assert os.listdir(cache), "the first process stored nothing"
    second = run()
    assert float(first[0]) == pytest.approx(2.438277, abs=1e-5) == float(second[0])
    assert int(first[1]) == 0 and int(second[1]) >= 1, (first, second)


def test_the_entry_points_pass_compile_cache_on(monkeypatch, tmp_path):
    """--compile-cache DIR of the main job and of grpo_from_bc reaches use_compile_cache
    before any work starts; without it nothing is set."""
    from experiments import grpo_from_bc, grpo_openfly
    from s2d_jax import experiment

    seen, ran = [], []
    monkeypatch.setattr(co, "use_compile_cache", seen.append)
    monkeypatch.setattr(experiment, "run", lambda *a, **k: ran.append(a[1]) or {})
    run_dir = str(tmp_path / "run")
    assert grpo_openfly.main(["--preset", "smoke", "--run-dir", run_dir,
                              "--compile-cache", str(tmp_path / "c1")]) == 0
    assert seen == [str(tmp_path / "c1")] and ran == [run_dir]
    assert grpo_openfly.main(["--preset", "smoke", "--run-dir", run_dir]) == 0
    assert seen == [str(tmp_path / "c1")] and len(ran) == 2
    # grpo_from_bc: a directory without config.json stops at its check, before the option
    # touches anything; with one, the cache is set before the trainer is built.
    assert grpo_from_bc.main([run_dir, "--variant", "a", "--compile-cache",
                              str(tmp_path / "c2")]) == 2
    assert seen == [str(tmp_path / "c1")]
    import json

    from s2d_jax.configs import preset, to_dict
    from s2d_jax.rl import train

    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(to_dict(preset("smoke")), f)

    class Built(Exception):
        pass

    def make_train(cfg):
        raise Built

    monkeypatch.setattr(train, "make_train", make_train)
    with pytest.raises(Built):
        grpo_from_bc.main([run_dir, "--variant", "a", "--compile-cache", str(tmp_path / "c2")])
    assert seen == [str(tmp_path / "c1"), str(tmp_path / "c2")]
