"""Data parallelism: the BC and GRPO steps sharded over a 4-device CPU mesh equal the
one-device steps."""

import json


def test_sharded_bc_and_grpo_steps_match_single_device(request):
    from conftest import start_sharded_step

    proc = getattr(request.config, "_sharded_step", None)  # started early by conftest.py
    if proc is None:
        proc = start_sharded_step()
    stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stderr[-3000:]
    res = json.loads(stdout.strip().splitlines()[-1])
    assert res["devices"] == 4
    # The batch axis is split over the mesh: each of the 4 devices holds 2 of 8 episodes.
    assert res["num_shards"] == 4 and res["shard_shapes"] == [[2, 4]]
    # The state starts replicated over the mesh, as the step returns it: one compilation.
    assert res["bc_step_compiles"] == 1 and res["bc_step_traces"] == 1, res
    assert abs(res["loss_single"] - res["loss_sharded"]) < 1e-4 * max(1.0, res["loss_single"])
    assert res["max_param_diff"] < 1e-4 * max(1.0, res["param_scale"]), res
    # GRPO: the same rollout (return, reward terms), the same gradient and the same update.
    one, four = res["grpo_metrics_single"], res["grpo_metrics_sharded"]
    assert set(one) == set(four)
    for name in ("train/return", "train/grad_norm", "grpo/entropy", "reward/progress",
                 "reward/path", "reward/semantic"):
        assert abs(one[name] - four[name]) <= 1e-4 * abs(one[name]) + 1e-6, (name, one, four)
    # The first update starts at π_θ = π_old = π_ref: ρ = 1 and KL = 0, so J = mean(A) = 0.
    for m in (one, four):
        assert abs(m["grpo/objective"]) < 1e-6 and abs(m["grpo/kl"]) < 1e-6, m
    assert one["train/grad_norm"] > 0.0 and res["grpo_skipped"] == [0, 0], res
    assert res["grpo_update_norm"] > 0.0
    assert res["grpo_update_diff_norm"] < 1e-2 * res["grpo_update_norm"], res
    assert res["grpo_step_compiles"] == 1 and res["grpo_step_traces"] == 1, res
