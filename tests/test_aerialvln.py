"""aerialvln-synth as a benchmark: the expert on the harder tasks, the training horizons,
the entry point and the whole pipeline's CPU smoke (experiments.grpo_aerialvln)."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax.configs import AERIALVLN_HORIZON, preset
from s2d_jax.envs import splits
from s2d_jax.rl import route_report


@pytest.mark.parametrize("split", splits.SPLITS)
def test_expert_solves_the_harder_tasks(split):
    """Expert SR >= 98 % and its own nDTW / SDTW >= 0.9 (docs/RESULTS.md has the 256-episode
    report; here 16 episodes a split)."""
    rep = route_report.report(split, preset("aerialvln").env, 16)
    assert rep["valid_routes"] == 1.0
    ex = rep["expert"]
    assert ex["sr"] >= 98.0, ex
    assert ex["ndtw"] >= 90.0 and ex["sdtw"] >= 90.0, ex
    assert ex["osr"] >= ex["sr"]
    # the scripted baselines do not solve it
    assert rep["baselines"]["stop"]["sr"] == 0.0
    assert rep["baselines"]["forward"]["sr"] <= 25.0


def test_training_horizon_covers_the_expert_routes():
    cfg = preset("aerialvln")
    steps = route_report.expert_steps("train", cfg.env, 64)
    assert steps.min() >= 20  # long routes: hundreds of metres in 5 m steps
    # GRPO rolls out AERIALVLN_HORIZON steps, which must cover 95 % of the routes.
    assert cfg.grpo.horizon == AERIALVLN_HORIZON <= cfg.env.max_steps
    assert np.mean(steps <= AERIALVLN_HORIZON) >= 0.95, np.sort(steps)[-8:]
    # BC streams whole expert episodes (no horizon): each runs to the expert's STOP, cut
    # only at env.max_steps, which lies beyond every route measured.
    assert cfg.bc.chunk > 0 and cfg.bc.horizon == 0 and cfg.env.max_steps >= steps.max() + 2
    smoke = preset("aerialvln_smoke")
    assert smoke.grpo.horizon == AERIALVLN_HORIZON
    assert smoke.bc.chunk > 0 and smoke.bc.horizon == 0
    assert smoke.env.task == cfg.env.task and smoke.env.max_steps >= steps.max() + 2


@pytest.mark.parametrize("z0, u, want", [
    # range [10, 30], step 10. z0 15: options 15, 25 (5 is below) -> u 0.2 rank 0, 0.7 rank 1
    (15.0, 0.2, 15.0), (15.0, 0.7, 25.0),
    # z0 20: 10, 20, 30 all inside -> ranks floor(3u) = 0, 1, 2
    (20.0, 0.1, 10.0), (20.0, 0.5, 20.0), (20.0, 0.9, 30.0),
    # z0 25: 15, 25 (35 is above)
    (25.0, 0.3, 15.0), (25.0, 0.6, 25.0),
])
def test_stated_cruise_by_hand(z0, u, want):
    from s2d_jax.envs.routes import _stated_cruise

    assert float(_stated_cruise(jnp.float32(z0), jnp.float32(u), 10.0, 10.0, 30.0)) == want


def _opening(words: list[str]) -> str:
    """The opening clause's kind from its first words (language.TEMPLATES), after the
    stated turn out of the start heading ("turn left and ...", TaskConfig.stated_heading;
    no opening begins with "turn")."""
    if words[0] == "turn":
        words = words[words.index("and") + 1:]
    if words[0] in ("climb", "take", "ascend") or words[:2] == ["go", "up"]:
        return "climb"
    if words[0] in ("descend", "lower") or words[:2] == ["go", "down"]:
        return "descend"
    return "level"


@pytest.mark.parametrize("name, climb", [("aerialvln", 10.0), ("quick", 9.0)])
def test_the_opening_climb_is_stated(name, climb):
    """With stated_climb = s (10 m in the aerialvln presets, 9 m = three 3 m steps in the
    openfly-synth ones) every route's first leg climbs exactly s, descends s or stays at
    z0, and the opening clause says which."""
    from s2d_jax.envs import language

    env = preset(name).env
    assert env.task.stated_climb == climb
    eps = jax.device_get(splits.make_split("train", 32, env))
    vocab = language.default_vocabulary()
    kinds = []
    for i in range(32):
        rows = eps.reference[i, :int(eps.reference_len[i])]
        moved = np.linalg.norm(rows[:, :2] - rows[0, :2], axis=-1) > 1e-3
        z_cruise = rows[np.argmax(moved) - 1, 2]  # the last row above the start
        dz = float(z_cruise - eps.start_pose[i, 2])
        words = [vocab.words[t] for t, m in zip(eps.tokens[i], eps.token_mask[i])
                 if m and t > language.EOS]
        kind = {climb: "climb", -climb: "descend", 0.0: "level"}[round(dz, 3)]
        assert _opening(words) == kind, (dz, " ".join(words))
        kinds.append(kind)
    assert set(kinds) == {"climb", "descend", "level"}


def test_entry_point_defaults_to_the_aerialvln_preset(capsys):
    from experiments import grpo_aerialvln, grpo_openfly

    args = grpo_openfly.parse_args([], default_preset=grpo_aerialvln.DEFAULT_PRESET)
    assert args.preset == "aerialvln"
    assert grpo_openfly.build_config(args).env.protocol == "aerialvln"
    assert grpo_openfly.parse_args([]).preset == "quick"  # the main job's default stays
    assert grpo_aerialvln.main(["--set", "grpo.group_size=0"]) == 2
    assert "group_size" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        grpo_aerialvln.main(["--help"])
    out = capsys.readouterr().out
    assert "grpo_aerialvln" in out and "(default) 64x64" in out


def test_aerialvln_smoke_runs_the_whole_pipeline(request):
    """clip -> detect -> bc -> grpo -> eval on the aerialvln_smoke preset; the AerialVLN
    protocol in every output; the long-horizon GRPO step compiles once. It runs in
    tests/scripts/aerialvln_smoke.py, started by conftest.py when the session starts (or
    here, when the session did not select this module by name), so that it compiles on the
    second core. Its wall time is printed and recorded in docs/RESULTS.md, not asserted (it
    depends on the machine's load and the compilation cache: tests never time themselves)."""
    from conftest import start_aerialvln_smoke

    started = getattr(request.config, "_aerialvln_smoke", None)
    if started is None:
        request.config._aerialvln_smoke = started = start_aerialvln_smoke()  # unconfigure
    proc, out = started                                                      # cleans up
    rc = proc.wait(timeout=900)
    if rc != 0:
        with open(os.path.join(out, "stderr.txt")) as f:
            pytest.fail(f"tests/scripts/aerialvln_smoke.py exited {rc}:\n{f.read()[-4000:]}")
    with open(os.path.join(out, "summary.json")) as f:
        summary = json.load(f)
    print(f"aerialvln_smoke wall time: {summary['wall_s']:.1f} s")
    assert summary["traces"]["grpo_step"] == 1 and summary["traces"]["bc_step"] == 1
    run_dir = os.path.join(out, "run")
    with open(os.path.join(run_dir, "results.json")) as f:
        saved = json.load(f)
    assert saved == summary["results"]
    keys = {"ne", "sr", "osr", "ndtw", "sdtw", "episodes"}
    assert keys <= set(saved["val_unseen"])
    for name in ("random", "stop", "forward", "expert", "bc"):
        assert keys <= set(saved["baselines"][name]["val_unseen"]), name
    assert saved["baselines"]["expert"]["val_unseen"]["sr"] >= 75.0  # 4 episodes
    assert saved["baselines"]["stop"]["val_unseen"]["sr"] == 0.0
    with open(os.path.join(run_dir, "results.md")) as f:
        table = f.read()
    assert "nDTW" in table and "SDTW" in table and "in x/y" in table
    for name in ("curves_bc.png", "curves_grpo.png", "birdseye_val_unseen.png", "frames_dta.png"):
        assert os.path.getsize(os.path.join(run_dir, "plots", name)) > 0, name
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        recs = [json.loads(line) for line in f]
    assert any(r["stage"] == "grpo" and "eval/sr" in r for r in recs)
    assert max(r.get("train/episode_len", 0) for r in recs) <= AERIALVLN_HORIZON
    assert any(r["stage"] == "detect" for r in recs)  # learned perception, the default
    # The memory plan (docs/PERFORMANCE.md): the stored-carry GRPO step's peak stays within
    # 8x its recorded rollout plus 256 MiB that does not grow with T x B (3.6x + 0 at the
    # GPU preset's sizes; at these tiny ones the fixed part dominates).
    # (computed in the script: experiments.memory_plan's analyse and recorded_bytes)
    mem = summary["memory"]
    print(f"grpo peak {mem['peak'] / 2**20:.1f} MiB, recorded {mem['recorded'] / 2**20:.1f} MiB")
    assert mem["recorded"] <= mem["peak"] <= 8 * mem["recorded"] + 256 * 2**20, mem
