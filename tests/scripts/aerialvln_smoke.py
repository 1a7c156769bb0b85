"""The aerialvln_smoke preset's whole pipeline (clip -> detect -> bc -> grpo -> eval), run in
one fresh process for tests/test_aerialvln.py.

    python tests/scripts/aerialvln_smoke.py OUT_DIR CACHE_DIR

``tests/conftest.py`` starts it when the session starts, so that it compiles on the second
core while the rest of the suite runs; the test waits for it and reads ``OUT_DIR``: the
run directory ``run/`` and ``summary.json`` (the trainer's trace counts and the wall
seconds). The environment's XLA settings are the suite's (conftest.py exports them).
"""

import json
import os
import sys
import time

os.environ["JAX_PLATFORMS"] = "cpu"
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

import jax  # noqa: E402

from s2d_jax.compile_options import use_compile_cache  # noqa: E402


def main(out: str, cache: str) -> None:
    use_compile_cache(cache)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from experiments.memory_plan import analyse, recorded_bytes
    from s2d_jax.configs import preset
    from s2d_jax.experiment import run
    from s2d_jax.rl.train import make_train

    cfg = preset("aerialvln_smoke")
    t0 = time.time()
    trainer = make_train(cfg)
    results = run(cfg, os.path.join(out, "run"), progress=False, trainer=trainer)
    wall = time.time() - t0
    traces = trainer.traces.as_dict()  # before the memory analysis below lowers the step
    g = cfg.grpo
    recorded = g.horizon * g.episodes_per_iter * g.group_size * sum(
        recorded_bytes(trainer).values())
    mem = analyse(trainer, "grpo")
    summary = {"traces": traces, "wall_s": wall,
               "results": json.loads(json.dumps(results)),
               "memory": {"recorded": int(recorded), "peak": int(mem["peak"]),
                          "temp": int(mem["temp"])}}
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
