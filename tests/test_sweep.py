"""The sweeps (s2d_jax/sweep, experiments/sweep.py) on the smoke preset, learned perception.

One tiny reward sweep for the session (tests/scripts/sweep_runs.py, a fresh process that
tests/conftest.py starts when the session starts, so that it compiles while the rest of
the suite runs): the BC policy "bc" (2 seeds, one vmapped BC program), then "basic" and
"composite" GRPO side by side (2 variants × 2 seeds, one vmapped GRPO program), all through
the sweep's one frozen detector; then the robustness grid on its "composite" variant, and
the trainer's own steps and evaluation for each seed alone (tests/scripts/sweep_reference.py).
The tests read what it wrote.

It compiles with XLA's CPU backend optimisation at level 1 (level 0's programs run slower
than they compile faster; the default level 3 took over 300 s for the GRPO step alone on 2
cores) and shares the session's persistent compilation cache. `pytest tests/test_sweep.py`
alone on 2 shared cores (load 4-7 from other work): 6.5-7.6 min from an empty cache (the
sweep 275 s, robust 31 s, reference 124 s), 1.9 min from a warm one; in the whole suite
that time overlaps with the other modules.
"""

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep as cli
from s2d_jax.rl.tracing import count_compiles
from s2d_jax.sweep import programs as P
from s2d_jax.sweep import variants as V

SEEDS = (0, 1)
EPISODES = 4  # eval.episodes of tests/scripts/sweep_runs.py


def _json(path):
    with open(path) as f:
        return json.load(f)


@pytest.fixture(scope="session")
def runs(request):
    """The output directory of tests/scripts/sweep_runs.py once it has finished (started by
    tests/conftest.py at session start, or here when the session did not select this
    module by name)."""
    from conftest import start_sweep_runs

    started = getattr(request.config, "_sweep_runs", None)
    if started is None:
        request.config._sweep_runs = started = start_sweep_runs()  # unconfigure cleans up
    proc, out = started
    rc = proc.wait(timeout=1200)
    if rc != 0:
        with open(os.path.join(out, "stderr.txt")) as f:
            pytest.fail(f"tests/scripts/sweep_runs.py exited {rc}:\n{f.read()[-4000:]}")
    print(f"sweep runs (wall s): {_json(os.path.join(out, 'timings.json'))}")
    return out


@pytest.fixture(scope="session")
def tiny(runs):
    """The tiny reward sweep's run directory."""
    return os.path.join(runs, "reward")


@pytest.fixture(scope="session")
def robust(runs):
    return os.path.join(runs, "robust")


@pytest.fixture(scope="session")
def reference(runs):
    """tests/scripts/sweep_reference.py's seeds one by one (a dict of arrays)."""
    return dict(np.load(os.path.join(runs, "reference.npz")))


def test_tiny_sweep_writes_every_output(tiny):
    run_dir = tiny
    for f in ("sweep.json", "sweep.md", "config.json", "plots/sr_bars.png", "clip", "detect",
              "detect.json", "variants/bc.json", "variants/basic.json",
              "variants/composite.json", "variants/bc/params", "variants/composite/params",
              "logs/bc+basic+composite.log",  # --workers 2: the job's child process
              "logs/encoder_detect.log", "logs/encoder_clip.log"):  # and the encoders
        assert os.path.exists(os.path.join(run_dir, f)), f
    res = _json(os.path.join(run_dir, "sweep.json"))
    assert res["kind"] == "reward" and res["seeds"] == list(SEEDS)
    assert [r["name"] for r in res["rows"]] == ["bc", "basic", "composite"]
    per = res["perception"]  # learned perception, the smoke preset's default
    assert per["mode"] == "learned" and per["trained_by"] == "sweep" and per["seed"] == 0
    assert per["detector"].endswith("detect") and 0.0 <= per["ap50"] <= 1.0
    for r in res["rows"]:
        for s in SEEDS:
            got = r["per_seed"][str(s)]["val_unseen"]
            assert {"ne", "sr", "osr", "spl"} <= set(got) and got["episodes"] == EPISODES
        assert set(r["std"]["val_unseen"]) >= {"ne", "sr", "osr", "spl"}
    md = open(os.path.join(run_dir, "sweep.md")).read()
    assert "a different, real-image benchmark" in md and "| Full composite |" in md
    assert "57.42" in md and " ± " in md and "Perception: learned" in md
    # the detector was trained once (by its own child process, before the job), and restored
    # once by the job, in its first unit (the BC row)
    walls = [_json(os.path.join(run_dir, "variants", f"{n}.json"))["wall_s"]
             for n in ("bc", "basic")]
    assert "detect" in walls[0] and "detect" not in walls[1]
    # each trained stage's first step call (compilation included) apart from the others
    calls = [_json(os.path.join(run_dir, "variants", f"{n}.json"))["calls_s"]
             for n in ("bc", "basic")]
    assert set(calls[0]) == {"bc"} and set(calls[1]) == {"grpo"}
    for c, wall, st in zip(calls, walls, ("bc", "grpo")):
        assert c[st]["first_s"] > 0.0 and c[st]["rest_s"] >= 0.0
        assert c[st]["first_s"] + c[st]["rest_s"] <= wall[st] + 0.05
    assert "first step call / the other calls" in md and "| grpo " in md.split("## Cost")[1]


def test_sweep_diff_reproduces_the_records_and_counts_the_changes(runs, tiny):
    """experiments.sweep_diff (run by tests/scripts/sweep_runs.py) re-evaluates two finished
    rows with the sweep's own episodes and keys: each seed's SR must be its record's, and
    the counts must add up."""
    from experiments import sweep_diff

    out = os.path.join(runs, "diff")
    res = _json(out + ".json")
    for tag in ("a", "b"):
        np.testing.assert_allclose(res["recomputed_sr"][tag], res["record_sr"][tag],
                                   atol=0.01)
    for p in res["per_seed"]:  # SR b - SR a = (fixed - broken) / episodes
        assert p["sr_b"] - p["sr_a"] == pytest.approx(
            100.0 * (p["fixed"] - p["broken"]) / res["episodes"])
    assert res["episodes"] == EPISODES and res["seeds"] == len(SEEDS)
    assert "## By route_m" in open(out + ".md").read()
    assert sweep_diff.main([tiny, "bc", "nosuch"]) == 2


def test_one_compile_per_variant(tiny):
    """BC: one trace and one XLA compile of the vmapped step for 2 seeds × 2 steps; GRPO:
    one for 2 reward variants × 2 seeds × 2 iterations; evaluation: one for both units."""
    vdir = os.path.join(tiny, "variants")
    bc, basic, comp = (_json(os.path.join(vdir, f"{n}.json")) for n in ("bc", "basic",
                                                                           "composite"))
    assert bc["traces"]["bc_step"] == 1 and bc["compiles"]["jit(bc_step)"] == 1
    assert basic["group"] == comp["group"] == ["basic", "composite"]
    assert basic["members"] == 4
    assert comp["traces"]["grpo_step"] == 1 and comp["compiles"]["jit(grpo_step)"] == 1
    assert "jit(bc_step)" not in comp["compiles"]  # GRPO starts from bc's saved policy
    # the group's 4 members are evaluated a seed list at a time: bc's evaluation program
    assert bc["compiles"]["jit(evaluate)"] == 1 and "jit(evaluate)" not in comp["compiles"]


def test_zero_weights_remove_exactly_their_terms(tiny):
    """Iteration 0 of both GRPO variants rolls out the same BC policy with the same keys, so
    basic's return (λ_p = λ_s = λ_r = λ_c = 0) must be the composite's goal term alone, and
    the composite's return the sum of its four terms."""
    vdir = os.path.join(tiny, "variants")
    basic = _json(os.path.join(vdir, "basic.json"))["curves"]["grpo"]
    comp = _json(os.path.join(vdir, "composite.json"))["curves"]["grpo"]
    first = lambda c, k: np.asarray(c[k])[:, 0]  # [S] at iteration 0
    terms = ("progress", "goal", "semantic", "path")
    np.testing.assert_allclose(first(comp, "train/return"),
                               sum(first(comp, f"reward/{t}") for t in terms), atol=1e-4)
    np.testing.assert_allclose(first(basic, "train/return"), first(comp, "reward/goal"),
                               atol=1e-5)
    for t in ("progress", "semantic", "path"):
        np.testing.assert_array_equal(first(basic, f"reward/{t}"), 0.0)
    assert np.abs(first(comp, "reward/progress")).max() > 0  # the removed term was there


def test_vmapped_seeds_equal_seeds_one_by_one(tiny, reference):
    """The BC policy of each seed, trained inside the vmapped program with the shared
    (unbatched) detector, equals the trainer's own step run for that seed alone with the
    main job's keys and that detector; and the sweep's evaluation, vmapped over seeds,
    equals the plain evaluation of that seed's parameters. The detector is the one the first
    seed's detect key trains."""
    assert float(reference["detector_max_diff"]) <= 1e-6
    rec = _json(os.path.join(tiny, "variants", "bc.json"))
    for n, seed in enumerate(SEEDS):
        np.testing.assert_allclose(rec["curves"]["bc"]["bc/loss"][n], reference[f"bc_loss_{n}"],
                                   rtol=1e-5)
        leaves = sorted(k for k in reference if k.startswith(f"one_{n}_"))
        assert leaves
        # Adam divides by √v: a float-rounding difference in a near-zero gradient (the two
        # programs reduce in other orders) moves that parameter by up to ~lr, so parameters
        # agree to the update scale (lr 3e-3 at a tenth during warm-up, 2 steps).
        for k in leaves:
            np.testing.assert_allclose(reference["swept" + k[3:]], reference[k], rtol=1e-3,
                                       atol=2e-4)
        _same_summary(rec["eval"][str(seed)]["val_unseen"],
                      json.loads(str(reference[f"eval_bc_{n}"])))


def _same_summary(got: dict, want: dict) -> None:
    """Two evaluations of the same parameters, batched differently: every greedy action the
    same (the rollouts' positions agree to float rounding), so every rate exactly and the
    means to the summaries' 3-decimal rounding. Before key frames broke α's near-ties by
    recency (models/dta.py) the near-uniform α of a 2-step policy let rounding pick them, and
    on a Zen 4 CPU the mean NE differed by 0.07 and 0.55 m."""
    assert got["episodes"] == want["episodes"] == EPISODES
    for k in ("sr", "osr", "spl", "spl_clipped", "sdtw"):
        assert got[k] == pytest.approx(want[k], abs=1e-6), k
    for k in ("ne", "ndtw", "steps", "collisions"):
        assert got[k] == pytest.approx(want[k], abs=2e-3), k


def test_robustness_clean_equals_plain_evaluation(tiny, robust, reference):
    res = _json(os.path.join(robust, "sweep.json"))
    assert len(res["rows"]) == len(V.NOISE_GRID) >= 12 and res["kind"] == "robust"
    assert os.path.exists(os.path.join(robust, "plots", "noise.png"))
    md = open(os.path.join(robust, "sweep.md")).read()
    assert "image_sigma=0.2" in md
    # the grid runs the source's configuration: the header names that run, not --preset's
    # default (a `full` source was once labelled "preset `quick`")
    assert "preset `" not in md and "preset" not in res
    assert f"trained as {res['source']} variant composite (" in md
    clean = res["rows"][0]
    assert clean["name"] == "clean" and clean["compiles"]["jit(evaluate_noise)"] == 1
    assert clean["traces"]["evaluate_noise"] == 1
    # the sweep's detector: the noise degrades the learned detections (the note says so)
    assert res["perception"]["mode"] == "learned" and res["perception"]["trained_by"] == "sweep"
    assert "degrades the learned detections" in res["note"]
    # the sweep's own evaluation of the variant (vmapped over seeds, no noise argument)
    swept = _json(os.path.join(tiny, "variants", "composite.json"))["eval"]
    assert clean["per_seed"] == swept
    # the trainer's plain evaluation, one seed at a time
    for n, seed in enumerate(SEEDS):
        _same_summary(clean["per_seed"][str(seed)]["val_unseen"],
                      json.loads(str(reference[f"eval_composite_{n}"])))


def test_resume_recomputes_nothing(runs, tiny):
    run_dir = tiny
    before = {f: os.path.getmtime(os.path.join(run_dir, "variants", f))
              for f in ("bc.json", "basic.json", "composite.json")}
    argv = _json(os.path.join(runs, "args.json"))["reward"]  # the finished sweep's command
    assert cli.main(argv) == 2  # finished variants and no --resume: refused
    with count_compiles() as n:
        assert cli.main(argv + ["--resume"]) == 0
    assert not {"jit(bc_step)", "jit(grpo_step)", "jit(evaluate)", "jit(step)"} & set(n)
    assert _json(os.path.join(run_dir, "sweep.json"))["perception"]["seed"] == 0
    assert before == {f: os.path.getmtime(os.path.join(run_dir, "variants", f))
                      for f in before}


def test_sweep_definitions():
    ladder = V.SWEEPS["ladder"]
    assert [v.name for v in ladder.variants] == ["baseline", "semantic", "dta", "sparse",
                                                  "loc", "full"]
    on = lambda v: tuple(k for k, x in v.switches if x)
    assert on(ladder.variants[0]) == () and on(ladder.variant("loc")) == V.SWITCHES
    assert ladder.variant("full").bc_from == "loc" and ladder.variant("full").grpo
    assert [v.name for v in V.SWEEPS["reward"].select(("basic",)).variants] == ["bc", "basic"]
    loo = V.SWEEPS["loo"]
    assert dict(loo.variant("no_dta").switches) == {"dta": False, "history_agg": "none"}
    assert dict(loo.variant("mean_history").switches) == {"dta": False}
    with pytest.raises(ValueError, match="unknown reward weight"):
        V.Variant("x", "x", grpo=True, reward=(("lam_q", 0.0),))
    with pytest.raises(ValueError, match="earlier variant"):
        V.Sweep("s", "s", (V.Variant("a", "a", bc=False, bc_from="b"),))
    # independent jobs (--workers): a BC row with the GRPO rows that start from it
    assert ladder.jobs() == (("baseline",), ("semantic",), ("dta",), ("sparse",),
                             ("loc", "full"))
    assert loo.jobs() == (("full_bc", "full"), ("no_dta_bc", "no_dta"),
                          ("no_loc_bc", "no_loc"), ("mean_history_bc", "mean_history"))
    # the ablation run: the ladder, then the loo rows that are not ladder rows; "- LOC"
    # fine-tunes the ladder's "+ sparse grounding" BC (the full model without LOC)
    abl = V.SWEEPS["ablation"]
    assert [v.name for v in abl.variants] == [v.name for v in ladder.variants] + [
        "no_dta_bc", "no_dta", "no_loc", "mean_history_bc", "mean_history"]
    assert abl.variant("no_loc").bc_from == "sparse"
    assert abl.jobs() == (("baseline",), ("semantic",), ("dta",), ("sparse", "no_loc"),
                          ("loc", "full"), ("no_dta_bc", "no_dta"),
                          ("mean_history_bc", "mean_history"))
    assert V.SWEEPS["reward"].jobs() == (("bc", "basic", "semantic", "progress", "path",
                                          "composite"),)
    # same computation, same fingerprint: the ladder's rows are the other sweeps' rows
    from s2d_jax.configs import preset
    from s2d_jax.sweep.runner import fingerprints

    base = preset("smoke")
    fl, fo, fr, fa = (fingerprints(V.SWEEPS[k], base, SEEDS)
                      for k in ("ladder", "loo", "reward", "ablation"))
    assert fl["loc"] == fr["bc"] == fo["full_bc"]
    assert fl["full"] == fo["full"] == fr["composite"]
    assert fl["sparse"] == fo["no_loc_bc"]  # the full model without LOC, BC only
    assert {n: fa[n] for n in fl} == fl and {n: fa[n] for n in fo if n in fa} == {
        n: fo[n] for n in fo if n in fa}
    assert fa["no_loc"] == fo["no_loc"]  # the same GRPO from the same BC, by another name
    assert len(set(fl.values())) == len(fl) and len(set(fa.values())) == len(fa)


def test_a_bc_row_is_the_same_computation_whatever_grpo_is_set_to(tmp_path):
    """A sweep that changes only GRPO's settings shares the BC row (--reuse copies it); one
    that changes BC's, or the seeds, does not; records of the earlier fingerprint form (the
    whole configuration in the BC part) still load."""
    from s2d_jax.configs import apply_overrides, preset, to_dict
    from s2d_jax.sweep.runner import Runner, _hash, fingerprints

    reward = V.SWEEPS["reward"]
    base = preset("smoke")
    fp = fingerprints(reward, base, SEEDS)
    for key, value in (("grpo.temperature", "1.5"), ("grpo.iterations", "7"),
                       ("reward.lam_col", "0.05"), ("path_reward", "episode")):
        other = fingerprints(reward, apply_overrides(base, {key: value}), SEEDS)
        assert other["bc"] == fp["bc"], key
        assert all(other[n] != fp[n] for n in ("basic", "composite")), key
    for key, value in (("bc.steps", "5"), ("model.d_h", "48"), ("detect.steps", "11"),
                       ("clip.steps", "11"), ("eval.episodes", "4")):
        assert fingerprints(reward, apply_overrides(base, {key: value}), SEEDS)["bc"] \
            != fp["bc"], key
    assert fingerprints(reward, base, [0, 2])["bc"] != fp["bc"]
    # The earlier form: the BC part hashed the whole configuration, and a BC-only row
    # hashed it again with its (empty) stage and reward.
    cfg = to_dict(base)
    earlier = _hash([_hash(["bc", cfg, list(SEEDS)]), False, [], cfg, list(SEEDS)])
    assert earlier != fp["bc"]
    run = Runner(reward.select(("bc",)), base, str(tmp_path / "r"), SEEDS, resume=False,
                 progress=False)
    (tmp_path / "r" / "variants" / "bc.json").write_text(json.dumps(
        {"fingerprint": earlier, "eval": {}}))
    assert run.load("bc")["fingerprint"] == earlier


def test_default_run_dirs_name_what_was_swept():
    assert cli.default_run_dir("ladder", "full") == os.path.join("runs", "sweep-ladder-full")
    # robust: named after its source (a main-job run, or a sweep's variant), not a preset
    assert cli.default_run_dir("robust", None, "/tmp/runs/full_s2/", "full") == os.path.join(
        "runs", "sweep-robust-full_s2")
    assert cli.default_run_dir("robust", None, "runs/reward", "composite") == os.path.join(
        "runs", "sweep-robust-reward-composite")


def test_cli_rejects_bad_input(capsys):
    assert cli.main(["ladder", "--seeds", "0,0", "--preset", "smoke"]) == 2
    assert cli.main(["ladder", "--rows", "nosuch", "--preset", "smoke"]) == 2
    assert cli.main(["robust"]) == 2
    assert cli.main(["ladder", "--set", "grpo.group_size=0", "--preset", "smoke"]) == 2
    assert cli.main(["ladder", "--workers", "0", "--preset", "smoke"]) == 2
    assert cli.main(["ladder", "--stop-after", "0", "--preset", "smoke"]) == 2
    err = capsys.readouterr().err
    assert "--seeds" in err and "nosuch" in err and "--source" in err and "group_size" in err
    assert "--stop-after 0.0: expected seconds > 0" in err
    # robust takes the source's configuration and seeds: options that would be ignored are
    # refused by name, before any work
    for extra in (["--preset", "full"], ["--seeds", "2"], ["--set", "eval.episodes=8"],
                  ["--workers", "2"], ["--stop-after", "60"]):
        assert cli.main(["robust", "--source", "runs/nowhere"] + extra) == 2
        err = capsys.readouterr().err
        assert f"{extra[0]} does not apply" in err, err
    assert cli.parse_seeds("3") == [0, 1, 2] and cli.parse_seeds("4,7") == [4, 7]
    assert cli.parse_seeds("0,") == [0]
    # "0" is a count of none: the error says how to ask for seed 0 alone
    with pytest.raises(ValueError, match=r"--seeds 1 \(a count\) or --seeds 0, \(a list\)"):
        cli.parse_seeds("0")


def test_map_chunks_pads_to_one_shape():
    shapes = []

    def fn(x):
        shapes.append(x.shape)
        return {"y": x * 2}

    out = P.map_chunks(fn, 5, 2, jnp.arange(5.0))
    np.testing.assert_array_equal(out["y"], np.arange(5.0) * 2)
    assert set(shapes) == {(2,)}


def test_map_chunks_fitting_halves_the_chunk_on_device_oom():
    oom = jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to "
                                     "allocate 140.36GiB")
    sizes, shrinks = [], []

    def fn(x):  # a "device" that holds two members a call
        sizes.append(x.shape[0])
        if x.shape[0] > 2:
            raise oom
        return {"y": x + 1}

    out, used = P.map_chunks_fitting(fn, 5, 0, jnp.arange(5.0),
                                     on_shrink=lambda n, e: shrinks.append(n))
    # 5 members fail, ceil(5/2) = 3 fail, ceil(3/2) = 2 run: chunks [0,1] [2,3] [4,pad]
    assert sizes == [5, 3, 2, 2, 2] and shrinks == [3, 2] and used == 2
    np.testing.assert_array_equal(out["y"], [1.0, 2.0, 3.0, 4.0, 5.0])
    # an explicit chunk that fits is kept; one member that does not fit, and any other
    # error, are raised as they are
    sizes.clear()
    assert P.map_chunks_fitting(fn, 5, 2, jnp.arange(5.0))[1] == 2 and sizes == [2, 2, 2]

    def never(x):
        raise oom

    with pytest.raises(jax.errors.JaxRuntimeError, match="RESOURCE_EXHAUSTED"):
        P.map_chunks_fitting(never, 4, 0, jnp.arange(4.0))

    def broken(x):
        sizes.append(-1)
        raise jax.errors.JaxRuntimeError("INTERNAL: something else")

    sizes.clear()
    with pytest.raises(jax.errors.JaxRuntimeError, match="INTERNAL"):
        P.map_chunks_fitting(broken, 4, 0, jnp.arange(4.0))
    assert sizes == [-1]  # not retried


# A stand-in for the worker process: it "allocates" by creating a file in DEV, waits, and
# runs out of memory if more than CAP jobs hold memory then (the XLA error's words), else
# writes the variant's record as a worker does.
_FAKE_WORKER = """
import json, os, sys, time
run_dir, name, fp, dev, cap = sys.argv[1:6]
os.makedirs(dev, exist_ok=True)
mine = os.path.join(dev, name)
open(mine, "w").close()
time.sleep(0.6)
held = len(os.listdir(dev))
time.sleep(0.3)
os.remove(mine)
if held > int(cap):
    print("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 17.05GiB")
    sys.exit(1)
with open(os.path.join(run_dir, "variants", name + ".json"), "w") as f:
    json.dump({"fingerprint": fp, "eval": {}}, f)
print("done")
"""


def _fake_runner(tmp_path, cap):
    from s2d_jax.configs import apply_overrides, preset
    from s2d_jax.sweep.runner import Runner

    class FakeRunner(Runner):
        def worker_command(self, job, compile_cache):
            (name,) = job
            return [sys.executable, "-c", _FAKE_WORKER, self.run_dir, name, self.fp[name],
                    str(tmp_path / "dev"), str(cap)]

    base = apply_overrides(preset("smoke"), {"perception": "oracle"})  # no encoders to train
    sweep = V.SWEEPS["ladder"].select(("baseline", "semantic", "dta"))
    return FakeRunner(sweep, base, str(tmp_path / "run"), [0], resume=True, progress=False)


def test_run_parallel_queues_out_of_memory_jobs_again_with_fewer_at_once(tmp_path, capsys):
    runner = _fake_runner(tmp_path, cap=1)
    runner.run_parallel(workers=3)
    # three started together on a device that holds one: all three ran out, the limit
    # went 3 -> 1, and each then ran alone
    for name in ("baseline", "semantic", "dta"):
        assert runner.load(name) is not None
        log = (tmp_path / "run" / "logs" / f"{name}.log").read_text()
        assert log.count("RESOURCE_EXHAUSTED") == 1 and log.endswith("done\n"), log
    assert "at most 1 job(s) at once" in capsys.readouterr().out
    assert runner.pending_jobs() == []


def test_run_parallel_fails_a_job_that_runs_out_of_memory_alone(tmp_path):
    runner = _fake_runner(tmp_path, cap=0)
    with pytest.raises(RuntimeError, match="3 sweep job"):
        runner.run_parallel(workers=2)
    log = (tmp_path / "run" / "logs" / "baseline.log").read_text()
    assert log.count("RESOURCE_EXHAUSTED") == 2  # beside another, then alone


def test_stop_after_starts_no_job_past_its_deadline_and_reports_the_rest(tmp_path):
    import time

    from s2d_jax.sweep import report

    runner = _fake_runner(tmp_path, cap=1)
    runner.deadline = time.perf_counter() + 0.4  # the first job (0.9 s) outlasts it
    runner.run_parallel(workers=1)
    assert runner.load("baseline") is not None
    assert runner.load("semantic") is None and runner.load("dta") is None
    # the sequential pass starts nothing past the deadline either: no training here
    records = runner.run()
    assert list(records) == ["baseline"] and runner.unfinished == ["semantic", "dta"]
    res = report.sweep_record("ladder", "t", "", runner.base, [0], [], wall_s=1.0,
                              unfinished=runner.unfinished)
    report.write_outputs(str(tmp_path / "out"), res)  # no row: no plot, no failure
    md = (tmp_path / "out" / "sweep.md").read_text()
    assert "Not run yet" in md and "`semantic`, `dta`" in md
    assert _json(str(tmp_path / "out" / "sweep.json"))["unfinished"] == ["semantic", "dta"]
    assert not (tmp_path / "out" / "plots" / "sr_bars.png").exists()


def test_reuse_copies_the_same_computation_and_resume_refuses_another(tmp_path):
    from s2d_jax.configs import preset
    from s2d_jax.sweep.runner import Runner, fingerprints

    base = preset("smoke")
    other = tmp_path / "ladder" / "variants"
    (other / "loc" / "params").mkdir(parents=True)
    (other / "loc" / "params" / "leaf").write_text("x")
    fp = fingerprints(V.SWEEPS["ladder"], base, SEEDS)["loc"]
    (other / "loc.json").write_text(json.dumps({"fingerprint": fp, "eval": {}}))
    run = Runner(V.SWEEPS["reward"].select(("basic",)), base, str(tmp_path / "r"), SEEDS,
                 resume=False, reuse=[str(tmp_path / "ladder")], progress=False)
    rec = run._try_reuse("bc")
    assert rec["name"] == "bc" and rec["reused_from"].endswith("loc")
    assert (tmp_path / "r" / "variants" / "bc" / "params" / "leaf").read_text() == "x"
    assert run.load("bc")["fingerprint"] == fp and run._try_reuse("basic") is None
    (tmp_path / "r" / "variants" / "basic.json").write_text(json.dumps({"fingerprint": "0"}))
    with pytest.raises(ValueError, match="another configuration"):
        run.load("basic")


@pytest.mark.parametrize("mode", ["learned", "oracle"])
def test_robust_source_of_a_main_job_run_dir(tmp_path, mode):
    """A main-job run directory's policy comes with its own detector (ckpt/detect) and its
    record from results.json; with oracle perception there is none. Shapes only: the
    parameters are built eagerly, nothing is compiled."""
    import jax

    from s2d_jax.configs import apply_overrides, preset, to_dict
    from s2d_jax.rl import checkpoint, detect
    from s2d_jax.rl.train import make_train
    from s2d_jax.sweep import robust

    cfg = apply_overrides(preset("smoke"), {"perception": mode, "seed": 3})
    run_dir = str(tmp_path / "main")
    os.makedirs(run_dir)
    cfg_json = json.loads(json.dumps(to_dict(cfg), default=float))
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(cfg_json, f)
    trainer = make_train(cfg)
    key = jax.random.PRNGKey(3)
    shapes = jax.eval_shape(trainer.init_params, key)
    params = jax.tree.map(lambda x: jnp.full(x.shape, 0.5, x.dtype), shapes)
    det = (detect.init_params(jax.random.PRNGKey(7), cfg.env, cfg.detect)
           if mode == "learned" else None)
    for stage, state in (("detect", det), ("bc", trainer.bc_init(params, key, det))):
        if state is not None:
            ck = checkpoint.stage_checkpointer(run_dir, stage, cfg_json)
            ck.save(1, state)
            ck.close()
    with open(os.path.join(run_dir, "results.json"), "w") as f:
        json.dump({"perception": {"mode": mode, "ap50": 0.25}}, f)
    src = robust.load_source(run_dir)
    assert src.seeds == [3] and src.desc.endswith("(bc checkpoint)")
    np.testing.assert_array_equal(jax.tree.leaves(src.params)[0],
                                  np.asarray(jax.tree.leaves(params)[0])[None])
    if mode == "oracle":
        assert src.perception is None and src.perception_record == {"mode": "oracle"}
        return
    for a, b in zip(jax.tree.leaves(src.perception), jax.tree.leaves(det)):
        np.testing.assert_array_equal(a, b)
    rec = src.perception_record
    assert rec["mode"] == "learned" and rec["ap50"] == 0.25
    assert rec["detector"] == os.path.join(run_dir, "ckpt", "detect")
    os.makedirs(str(tmp_path / "bare"))
    with open(os.path.join(str(tmp_path / "bare"), "config.json"), "w") as f:
        json.dump(cfg_json, f)
    with pytest.raises(ValueError, match="no ckpt/detect"):
        robust.load_source(str(tmp_path / "bare"))


def test_a_one_seed_report_shows_no_spread():
    """A main-job source has one seed: the table prints its figures alone (no "± 0.0", a
    sample std needs two seeds) and the header says so; two seeds print mean ± std, here
    by hand: SR 60 and 64 -> mean 62.0, sample std sqrt(((60-62)^2 + (64-62)^2) / 1) = 2.8."""
    from s2d_jax.configs import apply_overrides, preset
    from s2d_jax.sweep import report

    base = apply_overrides(preset("smoke"), {"eval.splits": "val_unseen"})
    summary = lambda sr: {"val_unseen": {"ne": 40.0, "sr": sr, "osr": 70.0, "spl": 30.0,
                                         "spl_clipped": 30.0, "ndtw": 50.0, "sdtw": 40.0}}
    row = lambda per_seed: {"name": "clean", "label": "clean", "paper": {},
                            "per_seed": per_seed}
    one = report.sweep_record("robust", "Robustness of X", "n", base, [3],
                              [row({"3": summary(62.5)})], 1.0, {"trained": "X"})
    md = report.markdown(one)
    assert "| clean | 40.0 | 62.5 | 70.0 | 30.0 | 30.0 |" in md, md
    assert " ± " not in md and "one seed, so no spread is shown" in md
    two = report.sweep_record("robust", "Robustness of X", "n", base, [0, 1],
                              [row({"0": summary(60.0), "1": summary(64.0)})], 1.0,
                              {"trained": "X"})
    assert "| 62.0 ± 2.8 |" in report.markdown(two)
