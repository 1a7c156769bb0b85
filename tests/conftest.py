"""Test-session settings: CPU backend and a persistent XLA compilation cache.

The cache lets the subprocess tests (sharding, the main job's CLI) and modules
that build identical programs reuse compiled executables instead of compiling
them again on a 2-core machine. Within the session, modules share one smoke-preset
trainer (``smoke_trainer``), its compiled steps included.
"""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

CACHE_DIR = os.environ.setdefault(
    "S2D_TEST_COMPILE_CACHE", os.path.join(tempfile.gettempdir(), "s2d_jax_test_xla_cache"))
jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_configure(config):
    """Start the sharded-step subprocess at once: it compiles on the second core while the
    rest of the suite runs, and ``tests/test_sharding.py`` collects its result."""
    import subprocess
    import sys

    if not any("test_sharding" in str(a) for a in config.args) and config.args not in (
            [], [os.getcwd()], ["tests"]):
        return
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
    script = os.path.join(root, "tests", "scripts", "sharded_step.py")
    config._sharded_step = subprocess.Popen(
        [sys.executable, script, CACHE_DIR], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, cwd=root, env=env)


def pytest_unconfigure(config):
    proc = getattr(config, "_sharded_step", None)
    if proc is not None and proc.poll() is None:
        proc.kill()


# The smoke preset with one evaluation split: the configuration of tests/test_main_job.py and
# tests/test_train.py. One trainer for the session, so both modules run the same compiled
# steps (compiling the BC or GRPO step takes about a minute on 2 cores).
SMOKE_OVERRIDES = {"eval.splits": "val_unseen"}


@pytest.fixture(scope="session")
def smoke_config():
    from s2d_jax.configs import apply_overrides, preset

    return apply_overrides(preset("smoke"), SMOKE_OVERRIDES)


# The detector of the smoke preset's architecture (16x16 views), trained longer than the
# preset's 10 steps so that it detects: tests/test_detector.py measures it, the trainer
# tests run learned perception with it (every preset's default).
SMOKE_DETECT_TRAINING = {"steps": 200, "batch": 16, "lr": 1e-2, "episodes": 16}


@pytest.fixture(scope="session")
def smoke_detector_config(smoke_config):
    import dataclasses

    return dataclasses.replace(smoke_config.detect, **SMOKE_DETECT_TRAINING)


@pytest.fixture(scope="session")
def smoke_detector_run(smoke_config, smoke_detector_config):
    """(params, training metrics) of the smoke-sized detector trained from PRNGKey(0)."""
    from s2d_jax.rl import detect

    return detect.train_detector(jax.random.PRNGKey(0), smoke_config.env, smoke_detector_config)


@pytest.fixture(scope="session")
def smoke_detector(smoke_detector_run):
    return smoke_detector_run[0]


@pytest.fixture(scope="session")
def smoke_trainer(smoke_config):
    from s2d_jax.rl.train import make_train

    return make_train(smoke_config)
