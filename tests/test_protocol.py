"""The evaluation follows the configured protocol: success radius and success definition."""

import jax
import numpy as np

from s2d_jax.configs import apply_overrides, preset
from s2d_jax.envs import splits
from s2d_jax.rl.train import make_train


def test_evaluation_reads_the_configured_success_radius():
    """With success_radius = 1 m the expert (which stops within about half a step of the
    goal, NE 1.3-1.5 m on average) succeeds exactly where NE < 1 m (OpenFly's strict test),
    not at the 20 m default."""
    cfg = apply_overrides(preset("smoke"), {"env.success_radius": 1.0})
    trainer = make_train(cfg)
    episodes = splits.make_split("val_unseen", cfg.eval.episodes, cfg.env)
    per = jax.device_get(trainer.evaluate_baselines(episodes, jax.random.PRNGKey(0)))["expert"]
    ne, success = np.asarray(per["ne"]), np.asarray(per["success"])
    np.testing.assert_array_equal(success, (ne < 1.0).astype(np.float32))
    assert np.all(ne < 20.0) and success.mean() < 1.0, ne  # the 20 m radius would give 100 %
