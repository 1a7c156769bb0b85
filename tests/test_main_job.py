"""The main job: CLI errors, a smoke run with every output, and resume after a stop."""

import json
import os
import shutil

import jax
import numpy as np
import pytest

from experiments import grpo_openfly
from s2d_jax.configs import apply_overrides, preset
from s2d_jax.envs import splits as env_splits
from s2d_jax.experiment import BASELINES, run
from s2d_jax.rl.tracing import count_compiles

# The smoke preset as it is, one eval split: the session's trainer (conftest.py), whose
# compiled steps the trainer tests reuse.
SMOKE = {"eval.splits": "val_unseen"}


@pytest.mark.parametrize("argv, message", [
    (["--set", "bc.stpes=3"], "unknown config key 'bc.stpes'"),
    (["--set", "bc.steps=many"], "config key 'bc.steps': expected int"),
    (["--set", "bc.steps"], "--set expects KEY=VALUE"),
    (["--stages", "bc,dance"], "unknown stage(s) ['dance']"),
])
def test_cli_errors_are_one_clear_line(argv, message, capsys):
    assert grpo_openfly.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "Traceback" not in err


def test_cli_rejects_unknown_preset(capsys):
    with pytest.raises(SystemExit):
        grpo_openfly.main(["--preset", "huge"])
    assert "invalid choice: 'huge'" in capsys.readouterr().err


def test_cli_help_lists_presets(capsys):
    with pytest.raises(SystemExit):
        grpo_openfly.main(["--help"])
    out = capsys.readouterr().out
    for word in ("quick", "full", "--set", "--resume", "--stages"):
        assert word in out
    full = preset("full")  # the preset lines are generated from the presets themselves
    assert f"BC {full.bc.steps} x {full.bc.batch} expert" in " ".join(out.split())


@pytest.fixture(scope="module")
def config():
    return apply_overrides(preset("smoke"), SMOKE)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, config, smoke_trainer):
    run_dir = str(tmp_path_factory.mktemp("full"))
    # Background compilation and overlap on (overlap's default is off on a 2-core host): the
    # BC and GRPO steps and the evaluation rollouts compile in a thread, the initial
    # parameters and episodes are built in four, and the encoder trains in a thread beside
    # the detector; the resumed run below does each in the main thread, one after another,
    # and both must end with the same results.
    results = run(config, run_dir, progress=False, precompile=True, trainer=smoke_trainer,
                  overlap=True)
    return run_dir, results


def test_smoke_run_writes_every_output(full_run):
    run_dir, results = full_run
    for name in ("config.json", "metrics.jsonl", "results.json", "results.md",
                 "plots/curves_bc.png", "plots/curves_grpo.png",
                 "plots/birdseye_val_unseen.png", "plots/frames_dta.png"):
        assert os.path.getsize(os.path.join(run_dir, name)) > 0, name
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(os.path.join(run_dir, "tb")))
    for stage in ("clip", "detect", "bc", "grpo"):
        assert os.listdir(os.path.join(run_dir, "ckpt", stage)), stage
    with open(os.path.join(run_dir, "results.json")) as f:
        saved = json.load(f)
    assert saved == results
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        recs = [json.loads(line) for line in f]
    stages = {r["stage"] for r in recs}
    assert {"clip", "detect", "bc", "grpo"} <= stages
    (det,) = [r for r in recs if r["stage"] == "detect"]  # the detector's losses and quality
    assert det["detect/loss"] < det["detect/loss_first"] and "detect/ap50" in det, det
    grpo = [r for r in recs if r["stage"] == "grpo"]
    for key in ("reward/progress", "reward/goal", "reward/semantic", "reward/path", "grpo/kl",
                "train/return", "eval/sr"):
        assert key in grpo[-1], key
    (times,) = [r for r in recs if r["stage"] == "time"]  # stage wall times, one record
    assert all(times[f"time/{s}_s"] > 0.0 for s in ("setup", "clip", "detect", "bc", "grpo",
                                                    "eval", "overlap"))
    # clip and detect side by side: together they took at least the longer one's time
    assert times["time/overlap_s"] >= max(times["time/clip_s"], times["time/detect_s"]) - 0.2
    with open(os.path.join(run_dir, "config.json")) as f:
        assert json.load(f)["bc"]["steps"] == 4


def test_smoke_results_are_what_the_configuration_implies(full_run, config):
    """The splits and episode counts are the configured ones; the scripted baselines'
    rows are known in advance from the episodes alone."""
    saved = full_run[1]
    splits = set(config.eval.splits)
    assert splits == {"val_unseen"} and set(saved) == splits | {"baselines", "perception",
                                                                 "oracle_perception"}
    # The same policy on the simulator's exact detections (eval.oracle_row, on in smoke): a
    # row per split, on the same episodes, and in the table beside the learned row.
    assert config.eval.oracle_row and set(saved["oracle_perception"]) == splits
    with open(os.path.join(full_run[0], "results.md")) as f:
        table = f.read()
    assert "| val_unseen | S2D, oracle perception (same policy) |" in table
    # The rows were measured with learned perception (every preset's default); the detector's
    # held-out quality travels with them.
    per = saved["perception"]
    assert per["mode"] == "learned"
    for k in ("ap50", "map50", "recall", "precision", "ground_recall", "ground_precision"):
        assert 0.0 <= per[k] <= 1.0, (k, per)
    assert set(saved["baselines"]) == set(BASELINES)
    rows = [saved[s] for s in splits] + [saved["baselines"][b][s] for b in BASELINES
                                         for s in splits]
    rows += [saved["oracle_perception"][s] for s in splits]
    assert all(set(saved["baselines"][b]) == splits for b in BASELINES)
    for row in rows:
        assert {"ne", "sr", "osr", "spl", "episodes"} <= set(row)
        assert row["episodes"] == config.eval.episodes == 8, row
        # the final position is one of the visited ones: success implies oracle success
        assert row["sr"] <= row["osr"], row
        assert 1.0 <= row["steps"] <= config.env.max_steps, row
    for split in splits:
        episodes = env_splits.make_split(split, config.eval.episodes, config.env)
        d0 = np.linalg.norm(np.asarray(episodes.start_pose)[:, :3]
                            - np.asarray(episodes.goal), axis=-1)  # start–goal distance
        assert d0.min() > config.env.success_radius  # no episode starts inside the radius
        # The route expert reaches every goal and stops there.
        expert = saved["baselines"]["expert"][split]
        assert expert["sr"] == 100.0 and expert["osr"] == 100.0, expert
        assert expert["ne"] < config.env.success_radius, expert
        # STOP at once: one action, the final position is the start, so NE is the mean
        # start–goal distance and neither success nor oracle success (d0 > 20 m).
        stop = saved["baselines"]["stop"][split]
        assert stop["sr"] == stop["osr"] == stop["spl"] == 0.0 and stop["steps"] == 1.0, stop
        assert stop["ne"] == pytest.approx(float(d0.mean()), abs=2e-3), (stop, d0)


def test_stop_then_resume_gives_the_same_results(tmp_path, full_run, config, smoke_trainer):
    """A run stopped after BC: its directory holds what the full run had written by then
    (config, the CLIP and BC checkpoints, their metrics lines). Resuming must end with the
    same results.json as the uninterrupted run."""
    full_dir, results = full_run
    run_dir = tmp_path / "resumed"
    (run_dir / "ckpt").mkdir(parents=True)
    for stage in ("clip", "bc"):
        shutil.copytree(os.path.join(full_dir, "ckpt", stage), run_dir / "ckpt" / stage)
    shutil.copy(os.path.join(full_dir, "config.json"), run_dir / "config.json")
    with open(os.path.join(full_dir, "metrics.jsonl")) as f:
        early = [line for line in f if json.loads(line)["stage"] in ("clip", "bc")]
    (run_dir / "metrics.jsonl").write_text("".join(early))
    with pytest.raises(ValueError, match="already holds checkpoints"):
        run(config, str(run_dir), progress=False, trainer=smoke_trainer)
    # Resumed under another configuration (a traced knob: the same compiled trainer), the
    # run stops at once with the first differing key, before it compiles or writes
    # anything: the run's config.json still describes its checkpoints.
    saved_config = (run_dir / "config.json").read_bytes()
    other = apply_overrides(config, {"grpo.beta": config.grpo.beta * 2})
    with count_compiles() as compiles, pytest.raises(
            ValueError, match=r"ckpt/clip \(step \d+\) was written by another configuration: "
                              r"key 'grpo.beta'"):
        run(other, str(run_dir), resume=True, progress=False, trainer=smoke_trainer)
    assert not compiles, dict(compiles)
    assert (run_dir / "config.json").read_bytes() == saved_config
    resumed = run(config, str(run_dir), resume=True, progress=False, precompile=False,
                  overlap=False, trainer=smoke_trainer)
    assert resumed == results
    # the same compiled steps served both runs: none was traced twice
    assert smoke_trainer.traces["bc_step"] == smoke_trainer.traces["grpo_step"] == 1
    with open(run_dir / "metrics.jsonl") as f:
        stages = [json.loads(line)["stage"] for line in f]
    assert stages.count("grpo") == config.grpo.iterations  # GRPO replayed once, BC not at all


def test_wall_times_line_names_the_stages_that_ran_side_by_side():
    from s2d_jax.experiment import wall_times_line

    clock = {"setup": 9.2, "clip": 40.4, "detect": 50.0, "bc": 127.0, "grpo": 44.0, "eval": 7.0}
    assert wall_times_line(clock) == ("stage wall times: setup 9 s, clip 40 s, detect 50 s, "
                                      "bc 127 s, grpo 44 s, eval 7 s")
    assert wall_times_line(dict(clock, overlap=52.3)) == (
        "stage wall times: setup 9 s, clip 40 s beside detect 50 s (both 52 s), bc 127 s, "
        "grpo 44 s, eval 7 s")


def test_precompiler_compiles_ahead_and_reraises_in_the_caller(caplog):
    import jax
    import jax.numpy as jnp

    from s2d_jax.experiment import Precompiler

    f = jax.jit(lambda x: jnp.tanh(x) * 3.0 - 1.0)
    h = jax.jit(lambda x: jnp.sin(x) + 1.0)
    bad = jax.jit(lambda x: x @ x)
    pre = Precompiler(True)
    pre.submit("f", f, lambda: (jnp.ones(5),))
    # shapes alone, as the main job's BC step is compiled before its arguments exist
    pre.submit("h", h, lambda: (jax.ShapeDtypeStruct((5,), jnp.float32),))
    pre.submit("bad", bad, lambda: (jnp.ones((2, 3)),))  # [2, 3] @ [2, 3]: shapes mismatch
    pre.wait("f")
    pre.wait("h")
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        f(jnp.ones(5)).block_until_ready()  # compiled in the thread: this call reuses it
        h(jax.jit(jnp.cos)(jnp.ones(5))).block_until_ready()  # so does this (the cos compiles)
        g = jax.jit(lambda x: x + 2.0)
        g(jnp.ones(5)).block_until_ready()  # a control that does compile
    compiled = [r.getMessage() for r in caplog.records if "Finished XLA compilation" in
                r.getMessage()]
    assert len(compiled) == 2 and "cos" in compiled[0] and "<lambda>" in compiled[1], compiled
    with pytest.raises(TypeError, match="dot_general"):
        pre.wait("bad")
    pre.wait("bad")  # already collected: a no-op
    pre.close()
    off = Precompiler(False)
    off.submit("f", f, lambda: pytest.fail("a disabled precompiler builds no arguments"))
    off.wait("f")


def test_bc_diagnosis_of_the_smoke_run(full_run, tmp_path):
    """experiments.bc_diagnosis reads the run's BC checkpoint and flies both rollouts."""
    from experiments import bc_diagnosis

    run_dir, _ = full_run
    out = tmp_path / "diag.json"
    assert bc_diagnosis.main([run_dir, "--episodes", "3", "--steps", "8", "--json",
                              str(out)]) == 0
    rec = json.loads(out.read_text())
    for name in ("teacher_forced", "free_flight"):
        r = rec[name]
        assert 1 <= r["live_steps"] <= 3 * 8
        assert np.array(r["confusion"]).sum() == r["live_steps"]
        assert len(r["first_disagreement"]) == 3 and len(r["last_action"]) == 3
    # --stage grpo reads the GRPO checkpoint of the same run (the policy after GRPO)
    out_grpo = tmp_path / "diag_grpo.json"
    assert bc_diagnosis.main([run_dir, "--stage", "grpo", "--episodes", "3", "--steps", "8",
                              "--json", str(out_grpo)]) == 0
    rec_grpo = json.loads(out_grpo.read_text())
    assert rec_grpo["stage"] == "grpo" and rec["stage"] == "bc"
    # teacher forcing flies the expert: both stages' rollouts see the same labels (the
    # confusion matrices' row sums count each expert label)
    tf, tf_grpo = rec["teacher_forced"], rec_grpo["teacher_forced"]
    assert tf_grpo["live_steps"] == tf["live_steps"]
    np.testing.assert_array_equal(np.array(tf_grpo["confusion"]).sum(1),
                                  np.array(tf["confusion"]).sum(1))
    assert bc_diagnosis.main([str(tmp_path), "--episodes", "3"]) == 2  # not a run dir
    assert bc_diagnosis.main([run_dir, "--split", "nosuch"]) == 2


def test_restore_trained_reads_the_stage_it_names(full_run, config, smoke_trainer):
    """The restore helper of the run-reading tools (bc_diagnosis, grpo_from_bc) returns each
    stage's last checkpoint: BC after ``bc.steps`` updates, GRPO after ``grpo.iterations``
    with π_ref = the BC policy it started from, and the detect stage's detector, the one
    frozen inside both stages' checkpoints."""
    from s2d_jax.experiment import restore_trained

    run_dir, _ = full_run
    with open(os.path.join(run_dir, "config.json")) as f:
        saved = json.load(f)
    det_bc, bc = restore_trained(run_dir, saved, smoke_trainer, "bc")
    det_g, grpo = restore_trained(run_dir, saved, smoke_trainer, "grpo")
    assert int(bc.step) == config.bc.steps and int(grpo.step) == config.grpo.iterations
    assert (det_bc is None) == (config.perception == "oracle")
    leaves = lambda t: [np.asarray(x) for x in jax.tree.leaves(t)]
    for a, b in zip(leaves(grpo.ref_params), leaves(bc.params)):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(leaves(grpo.params), leaves(bc.params)))
    assert leaves(det_bc) and len(leaves(det_g)) == len(leaves(det_bc))
    for frozen in (bc.perception, grpo.perception):  # read from the bc and grpo checkpoints
        for a, b in zip(leaves(frozen), leaves(det_bc), strict=True):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="stage"):
        restore_trained(run_dir, saved, smoke_trainer, "eval")


def test_grpo_from_bc_reproduces_the_runs_grpo_and_evaluation(full_run, tmp_path):
    """experiments.grpo_from_bc with no overrides reruns the run's GRPO stage from its BC and
    CLIP checkpoints with the run's keys, so its evaluation equals the run's results.json;
    a variant that changes a reward weight is accepted, an unknown key is one error."""
    from experiments import grpo_from_bc

    run_dir, results = full_run
    out = tmp_path / "variants.json"
    assert grpo_from_bc.main([run_dir, "--variant", "same", "--splits", "val_unseen",
                              "--json", str(out)]) == 0
    rec = json.loads(out.read_text())["same"]
    for k in ("ne", "sr", "osr", "spl", "episodes"):
        assert rec["eval"]["val_unseen"][k] == pytest.approx(results["val_unseen"][k],
                                                             abs=1e-3), k
        assert rec["bc_eval"]["val_unseen"][k] == pytest.approx(
            results["baselines"]["bc"]["val_unseen"][k], abs=1e-3), k
    assert grpo_from_bc.main([run_dir, "--variant", "bad:reward.lam_x=1"]) == 2


def test_oracle_row_is_the_policy_under_oracle_perception(full_run, config, smoke_trainer):
    """The results' "S2D, oracle perception (same policy)" row: the run's final (GRPO)
    parameters evaluated by a trainer built for ``perception=oracle``, which acts on the
    simulator's exact proposals and Γ, give the row the learned-perception run wrote."""
    from s2d_jax.envs.metrics import summarize
    from s2d_jax.experiment import restore_trained, stage_keys
    from s2d_jax.rl.train import make_train

    run_dir, results = full_run
    with open(os.path.join(run_dir, "config.json")) as f:
        saved = json.load(f)
    _, grpo = restore_trained(run_dir, saved, smoke_trainer, "grpo")
    oracle = make_train(apply_overrides(config, {"perception": "oracle"}))
    split = config.eval.splits[0]
    episodes = env_splits.make_split(split, config.eval.episodes, config.env)
    k = jax.random.fold_in(stage_keys(config.seed)[4], env_splits.SPLITS.index(split))
    want = summarize(jax.device_get(oracle.evaluate(grpo.params, episodes, k)))
    got = results["oracle_perception"][split]
    for m in ("sr", "osr", "steps", "episodes"):
        assert got[m] == want[m], (m, got, want)
    assert got["ne"] == pytest.approx(want["ne"], abs=2e-3)


def test_the_bc_step_is_compiled_for_the_shapes_of_its_first_call(smoke_trainer, config):
    """The main job compiles the BC step from ``jax.eval_shape`` shapes before the initial
    parameters exist; a shape, dtype or weak type that differed from the first call's
    arguments would compile the step a second time in the stage."""
    from s2d_jax.experiment import _bc_step_shapes, stage_keys
    from s2d_jax.rl import detect

    _, k_init, k_bc, *_ = stage_keys(0)
    shapes = _bc_step_shapes(smoke_trainer, config, k_init, k_bc)
    det = detect.init_params(jax.random.PRNGKey(0), config.env, config.detect)
    real = (smoke_trainer.bc_init(smoke_trainer.init_params(k_init), k_bc, det),
            jax.random.fold_in(k_bc, 0))
    avals = lambda tree: [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(tree)]
    assert jax.tree.structure(shapes) == jax.tree.structure(real)
    assert avals(shapes) == avals(jax.tree.map(jax.typeof, real))
    assert len(avals(real)) > 50  # the whole train state: parameters, optimiser, detector
