"""The sweeps (s2d_jax/sweep, experiments/sweep.py) on the smoke preset.

One tiny reward sweep for the session, through the CLI in a subprocess: the BC policy "bc"
(2 seeds, one vmapped BC program), then "basic" and "composite" GRPO side by side (2
variants × 2 seeds, one vmapped GRPO program), then the robustness grid on its "composite"
variant. The other tests read what they wrote, and compare with the session's smoke
trainer (tests/conftest.py: the same static configuration) run member by member.

The subprocesses compile with XLA's CPU backend optimisation at level 1 and share the
session's persistent compilation cache. On 2 shared cores the tiny sweep took 235 s from an
empty cache and 61 s from a warm one at level 1 (level 0: 185 s and 136 s, its programs
run that much slower; the default level 3: over 300 s cold, the GRPO step alone ~150 s).
"""

import json
import os
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep as cli
from s2d_jax.rl.tracing import count_compiles
from s2d_jax.sweep import programs as P
from s2d_jax.sweep import variants as V

SEEDS = (0, 1)
ARGS = ["--preset", "smoke", "--seeds", "2", "--set", "eval.splits=val_unseen", "--no-progress"]


def _json(path):
    with open(path) as f:
        return json.load(f)


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(args: list[str]) -> float:
    """Run ``python ARGS`` in a subprocess with the flags of the module docstring."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                          + " --xla_backend_optimization_level=1").strip())
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable] + args, cwd=ROOT, env=env, capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return time.perf_counter() - t0


def _cli(args: list[str]) -> float:
    cache = os.environ["S2D_TEST_COMPILE_CACHE"]  # set by tests/conftest.py
    return _run(["-m", "experiments.sweep"] + args + ["--compile-cache", cache])


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """(run_dir, wall seconds) of the tiny reward sweep."""
    run_dir = str(tmp_path_factory.mktemp("sweep") / "reward")
    wall = _cli(["reward", "--rows", "basic,composite", "--run-dir", run_dir] + ARGS)
    print(f"tiny reward sweep (bc + 2 GRPO variants x 2 seeds): {wall:.0f} s")
    return run_dir, wall


@pytest.fixture(scope="session")
def robust(tiny, tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("sweep") / "robust")
    wall = _cli(["robust", "--source", tiny[0], "--variant", "composite", "--run-dir",
                 run_dir, "--no-progress"])
    print(f"robustness grid ({len(V.NOISE_GRID)} settings x 2 seeds): {wall:.0f} s")
    return run_dir


@pytest.fixture(scope="session")
def reference(tiny, tmp_path_factory):
    """tests/scripts/sweep_reference.py's seeds one by one (a dict of arrays)."""
    out = str(tmp_path_factory.mktemp("sweep") / "reference.npz")
    wall = _run([os.path.join(ROOT, "tests", "scripts", "sweep_reference.py"), tiny[0], out,
                 os.environ["S2D_TEST_COMPILE_CACHE"]])
    print(f"seeds one by one (BC + evaluations): {wall:.0f} s")
    return dict(np.load(out))


def test_tiny_sweep_writes_every_output(tiny):
    run_dir, _ = tiny
    for f in ("sweep.json", "sweep.md", "config.json", "plots/sr_bars.png", "clip",
              "variants/bc.json", "variants/basic.json", "variants/composite.json",
              "variants/bc/params", "variants/composite/params"):
        assert os.path.exists(os.path.join(run_dir, f)), f
    res = _json(os.path.join(run_dir, "sweep.json"))
    assert res["kind"] == "reward" and res["seeds"] == list(SEEDS)
    assert [r["name"] for r in res["rows"]] == ["bc", "basic", "composite"]
    for r in res["rows"]:
        for s in SEEDS:
            got = r["per_seed"][str(s)]["val_unseen"]
            assert {"ne", "sr", "osr", "spl"} <= set(got) and got["episodes"] == 8
        assert set(r["std"]["val_unseen"]) >= {"ne", "sr", "osr", "spl"}
    md = open(os.path.join(run_dir, "sweep.md")).read()
    assert "a different, real-image benchmark" in md and "| Full composite |" in md
    assert "57.42" in md and " ± " in md


def test_one_compile_per_variant(tiny):
    """BC: one trace and one XLA compile of the vmapped step for 2 seeds × 4 steps; GRPO:
    one for 2 reward variants × 2 seeds × 2 iterations."""
    vdir = os.path.join(tiny[0], "variants")
    bc, basic, comp = (_json(os.path.join(vdir, f"{n}.json")) for n in ("bc", "basic",
                                                                           "composite"))
    assert bc["traces"]["bc_step"] == 1 and bc["compiles"]["jit(bc_step)"] == 1
    assert basic["group"] == comp["group"] == ["basic", "composite"]
    assert basic["members"] == 4
    assert comp["traces"]["grpo_step"] == 1 and comp["compiles"]["jit(grpo_step)"] == 1
    assert "jit(bc_step)" not in comp["compiles"]  # GRPO starts from bc's saved policy


def test_zero_weights_remove_exactly_their_terms(tiny):
    """Iteration 0 of both GRPO variants rolls out the same BC policy with the same keys, so
    basic's return (λ_p = λ_s = λ_r = λ_c = 0) must be the composite's goal term alone, and
    the composite's return the sum of its four terms."""
    vdir = os.path.join(tiny[0], "variants")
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
    """The BC policy of each seed, trained inside the vmapped program, equals the trainer's
    own step run for that seed alone with the main job's keys, and so does its evaluation."""
    rec = _json(os.path.join(tiny[0], "variants", "bc.json"))
    for n, seed in enumerate(SEEDS):
        np.testing.assert_allclose(rec["curves"]["bc"]["bc/loss"][n], reference[f"bc_loss_{n}"],
                                   rtol=1e-5)
        leaves = sorted(k for k in reference if k.startswith(f"one_{n}_"))
        assert leaves
        # Adam divides by √v: a float-rounding difference in a near-zero gradient (the two
        # programs reduce in other orders) moves that parameter by up to ~lr, so parameters
        # agree to the update scale (lr 3e-3 at a tenth during warm-up, 4 steps), the loss
        # curve and the evaluation exactly.
        for k in leaves:
            np.testing.assert_allclose(reference["swept" + k[3:]], reference[k], rtol=1e-3,
                                       atol=2e-4)
        one = json.loads(str(reference[f"eval_bc_{n}"]))
        got = rec["eval"][str(seed)]["val_unseen"]
        for k in ("sr", "osr", "spl"):
            assert got[k] == pytest.approx(one[k], abs=1e-6)
        assert got["ne"] == pytest.approx(one["ne"], abs=1e-2)


def test_robustness_clean_equals_plain_evaluation(tiny, robust, reference):
    res = _json(os.path.join(robust, "sweep.json"))
    assert len(res["rows"]) == len(V.NOISE_GRID) >= 12 and res["kind"] == "robust"
    assert os.path.exists(os.path.join(robust, "plots", "noise.png"))
    assert "image_sigma=0.2" in open(os.path.join(robust, "sweep.md")).read()
    clean = res["rows"][0]
    assert clean["name"] == "clean" and clean["compiles"]["jit(evaluate_noise)"] == 1
    assert clean["traces"]["evaluate_noise"] == 1
    # the sweep's own evaluation of the variant (vmapped over seeds, no noise argument)
    swept = _json(os.path.join(tiny[0], "variants", "composite.json"))["eval"]
    assert clean["per_seed"] == swept
    # the trainer's plain evaluation, one seed at a time
    for n, seed in enumerate(SEEDS):
        one = json.loads(str(reference[f"eval_composite_{n}"]))
        got = clean["per_seed"][str(seed)]["val_unseen"]
        for k in ("sr", "osr", "spl"):
            assert got[k] == pytest.approx(one[k], abs=1e-6)
        assert got["ne"] == pytest.approx(one["ne"], abs=1e-2)


def test_resume_recomputes_nothing(tiny):
    run_dir = tiny[0]
    before = {f: os.path.getmtime(os.path.join(run_dir, "variants", f))
              for f in ("bc.json", "basic.json", "composite.json")}
    argv = ["reward", "--rows", "basic,composite", "--run-dir", run_dir] + ARGS
    assert cli.main(argv) == 2  # finished variants and no --resume: refused
    with count_compiles() as n:
        assert cli.main(argv + ["--resume"]) == 0
    assert not {"jit(bc_step)", "jit(grpo_step)", "jit(evaluate)"} & set(n)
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
    # same computation, same fingerprint: the ladder's rows are the other sweeps' rows
    from s2d_jax.configs import preset
    from s2d_jax.sweep.runner import fingerprints

    base = preset("smoke")
    fl, fo, fr = (fingerprints(V.SWEEPS[k], base, SEEDS) for k in ("ladder", "loo", "reward"))
    assert fl["loc"] == fr["bc"] and fl["full"] == fo["full"] == fr["composite"]
    assert len(set(fl.values())) == len(fl)


def test_cli_rejects_bad_input(capsys):
    assert cli.main(["ladder", "--seeds", "0,0", "--preset", "smoke"]) == 2
    assert cli.main(["ladder", "--rows", "nosuch", "--preset", "smoke"]) == 2
    assert cli.main(["robust", "--preset", "smoke"]) == 2
    assert cli.main(["ladder", "--set", "grpo.group_size=0", "--preset", "smoke"]) == 2
    err = capsys.readouterr().err
    assert "--seeds" in err and "nosuch" in err and "--source" in err and "group_size" in err
    assert cli.parse_seeds("3") == [0, 1, 2] and cli.parse_seeds("4,7") == [4, 7]


def test_map_chunks_pads_to_one_shape():
    shapes = []

    def fn(x):
        shapes.append(x.shape)
        return {"y": x * 2}

    out = P.map_chunks(fn, 5, 2, jnp.arange(5.0))
    np.testing.assert_array_equal(out["y"], np.arange(5.0) * 2)
    assert set(shapes) == {(2,)}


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
