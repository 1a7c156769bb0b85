"""Test-session settings: CPU backend and a persistent XLA compilation cache.

The cache lets the subprocess tests (sharding, the main job's CLI) and modules
that build identical programs reuse compiled executables instead of compiling
them again on a 2-core machine.
"""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

CACHE_DIR = os.environ.setdefault(
    "S2D_TEST_COMPILE_CACHE", os.path.join(tempfile.gettempdir(), "s2d_jax_test_xla_cache"))
jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
