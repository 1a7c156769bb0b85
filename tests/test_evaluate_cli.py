"""``python -m experiments.evaluate``: hand-computed OpenFly and AerialVLN results, overall
and per scene, the JSON it writes, and one clear error (exit 2) for each kind of bad input."""

import json
import math
import os
import subprocess
import sys

import pytest

from experiments import evaluate as cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _openfly_episode(scene: str, name: str, pos: list) -> dict:
    """An OpenFly annotation whose goal is the last ``pos`` row (FORMATS.md)."""
    n = len(pos)
    return {"image_path": f"{scene}/astar_data/low_short/{name}",
            "gpt_instruction": "Fly to the red tower.", "action": [1] * (n - 1) + [0],
            "index_list": [f"{name}_{i}" for i in range(n)], "pos": pos, "yaw": [0.0] * n}


# Goals: A (30, 40, 0), B (0, 0, 60), C (100, 0, 10), D (40, 0, 0), E (5, 5, 5).
# Scene env_airsim_2 sorts before env_airsim_16 (natural order).
OPENFLY = [
    _openfly_episode("env_airsim_16", "A", [[0, 0, 0], [30, 0, 0], [30, 40, 0]]),
    _openfly_episode("env_airsim_16", "B", [[0, 0, 0], [0, 0, 30], [0, 0, 60]]),
    _openfly_episode("env_airsim_2", "C", [[0, 0, 10], [100, 0, 10]]),
    _openfly_episode("env_airsim_2", "D", [[0, 0, 0], [40, 0, 0]]),
    _openfly_episode("env_airsim_2", "E", [[0, 0, 0], [5, 5, 5]]),  # never predicted
]
KA, KB, KC, KD, KE = (e["image_path"] for e in OPENFLY)
OPENFLY_PRED = {
    # A: final (30, 28, 0), 12 m from (30, 40, 0) -> success (< 20). Straight line
    # l = |(30, 40, 0)| = 50; path p = 30 + 28 = 58.
    # SPL = 50 / (1e-3 + 58) = 0.8620541; clipped 50 / max(58, 50) = 0.8620690.
    KA: {"positions": [[0, 0, 0], [30, 0, 0], [30, 28, 0]]},
    # B: final (0, 0, 45), 15 m below the goal -> success; it stopped early, so p = 45 < l = 60:
    # SPL = 60 / 45.001 = 1.3333037 (> 1, OpenFly's), clipped 60 / max(45, 60) = 1.
    KB: {"positions": [[0, 0, 0], [0, 0, 45]]},
    # C: final (50, 30, 10): NE = sqrt(50² + 30²) = 58.3095 -> failure; (50, 0, 10) is 50 m
    # away, no oracle hit either. SPL 0.
    KC: {"positions": [[0, 0, 10], [50, 0, 10], [50, 30, 10]]},
    # D: passes (30, 0, 0), 10 m from the goal (oracle hit), ends at (30, 0, 30):
    # NE = sqrt(10² + 30²) = 31.6228 -> failure, oracle success. SPL 0.
    KD: {"positions": [[0, 0, 0], [30, 0, 0], [30, 0, 30]]},
}
NE_C, NE_D = math.hypot(50, 30), math.hypot(10, 30)
SPL_A, SPLC_A = 50 / 58.001, 50 / 58
SPL_B, SPLC_B = 60 / 45.001, 1.0


def _aerial_episode(eid: int, scene: int, start: list, goal: list, ref: list) -> dict:
    """An AerialVLN episode; coordinates AirSim NED (z down), as in the real files."""
    return {"episode_id": eid, "trajectory_id": f"t{eid}", "scene_id": scene,
            "start_position": start, "start_rotation": [1.0, 0.0, 0.0, 0.0],
            "goals": [{"position": goal, "radius": 20.0}],
            "reference_path": [r + [0.0, 0.0, 0.0, 1.0] for r in ref],
            "actions": [1] * (len(ref) - 1) + [0],
            "instruction": {"instruction_text": "Fly along the river and stop at the bridge."}}


# NED (x, y, z) is (x, -y, -z) in the z-up frame of the predictions. Scene 3 sorts before 12.
AERIAL = {"episodes": [
    # z-up: start (0, 0, 10), goal (60, 0, 10), reference x = 0, 30, 60 at z 10.
    _aerial_episode(1, 3, [0, 0, -10], [60, 0, -10], [[0, 0, -10], [30, 0, -10], [60, 0, -10]]),
    # z-up: start (0, 0, 10), goal (0, -50, 10), reference (0, 0, 10), (0, -50, 10).
    _aerial_episode(2, 3, [0, 0, -10], [0, 50, -10], [[0, 0, -10], [0, 50, -10]]),
    # z-up: start (0, 0, 5), goal (100, 0, 5), reference (0, 0, 5), (100, 0, 5).
    _aerial_episode(3, 12, [0, 0, -5], [100, 0, -5], [[0, 0, -5], [100, 0, -5]]),
    _aerial_episode(4, 12, [0, 0, -5], [9, 9, -5], [[0, 0, -5], [9, 9, -5]]),  # never predicted
]}
AERIAL_PRED = {
    # 1: final (45, 0, 10): NE_xy = 15 <= 20 -> success; p = 45 < l = 60:
    # SPL = 60 / 45.001, clipped 1. DTW, costs |x_path - x_ref| (path x 0, 30, 45):
    # row 0 [0, 30, 60] -> D [0, 30, 90]; row 1 [30, 0, 30] -> D [30, 0, 30];
    # row 2 [45, 15, 15] -> D [75, 15, 15]. DTW 15, nDTW = exp(-15 / (3 · 20)) = exp(-0.25).
    "1": {"positions": [[0, 0, 10], [30, 0, 10], [45, 0, 10]]},
    # 2: final (0, -40, 60): NE_xy = 10 -> success although 51 m away in 3-D (x/y only).
    # p = 40 + 50 = 90, l = 50: SPL = 50 / 90.001, clipped 50 / 90.
    # DTW against (0, 0, 10), (0, -50, 10): row 0 costs [0, 50] -> D [0, 50];
    # row 1 [40, 10] -> D [40, 10]; row 2 [sqrt(40² + 50²), sqrt(10² + 50²)] ->
    # D21 = sqrt(2600) + min(40, 10, 40 + sqrt(4100)) = sqrt(2600) + 10.
    # nDTW = exp(-(sqrt(2600) + 10) / (2 · 20)).
    "2": {"positions": [[0, 0, 10], [0, -40, 10], [0, -40, 60]]},
    # 3: stops at (50, 0, 5): NE 50 -> failure, no oracle hit. DTW: row 0 [0, 100] ->
    # D [0, 100]; row 1 [50, 50] -> D11 = 50 + min(0, 100, 50) = 50. nDTW = exp(-50 / 40),
    # SDTW 0.
    "3": {"positions": [[0, 0, 5], [50, 0, 5]]},
}
NDTW = {"1": math.exp(-0.25), "2": math.exp(-(math.sqrt(2600) + 10) / 40),
        "3": math.exp(-50 / 40)}


@pytest.fixture
def files(tmp_path):
    paths = {}
    for name, data in (("openfly.json", OPENFLY), ("openfly_pred.json", OPENFLY_PRED),
                       ("val_unseen.json", AERIAL), ("aerial_pred.json", AERIAL_PRED)):
        paths[name] = tmp_path / name
        paths[name].write_text(json.dumps(data))
    return paths


def _row(out: str, scene: str) -> list[str]:
    """The table cells of ``scene``'s row in the printed output."""
    (line,) = [ln for ln in out.splitlines() if ln.split()[:1] == [scene]]
    return line.split()[1:]


def test_openfly_overall_and_per_scene(files, tmp_path, capsys):
    out_json = tmp_path / "res.json"
    rc = cli.main([str(files["openfly_pred.json"]), str(files["openfly.json"]),
                   "--protocol", "openfly", "--json", str(out_json)])
    printed = capsys.readouterr().out
    assert rc == 0
    res = json.loads(out_json.read_text())
    assert res["protocol"] == "openfly" and res["success_radius"] == 20.0
    assert list(res["per_scene"]) == ["env_airsim_2", "env_airsim_16"]

    a, b = res["episodes"][KA], res["episodes"][KB]
    assert a["scene"] == "env_airsim_16" and a["num_steps"] == 2
    assert a["ne"] == pytest.approx(12.0) and a["success"] == 1.0
    assert a["spl"] == pytest.approx(SPL_A, rel=1e-5)
    assert a["spl_clipped"] == pytest.approx(SPLC_A, rel=1e-5)
    assert b["spl"] == pytest.approx(SPL_B, rel=1e-5) and b["spl"] > 1.0
    assert b["spl_clipped"] == pytest.approx(1.0)
    d = res["episodes"][KD]
    assert d["ne"] == pytest.approx(NE_D, rel=1e-5)
    assert d["success"] == 0.0 and d["oracle_success"] == 1.0 and d["spl"] == 0.0
    assert KE not in res["episodes"]

    # env_airsim_16 = {A, B}: NE (12 + 15) / 2 = 13.5; SR, OSR 100;
    # SPL 100 · (0.8620541 + 1.3333037) / 2 = 109.77; SPLc 100 · (0.8620690 + 1) / 2 = 93.10.
    s16 = res["per_scene"]["env_airsim_16"]
    assert s16["episodes"] == 2 and s16["missing"] == 0
    assert s16["ne"] == pytest.approx(13.5, rel=1e-5)
    assert s16["sr"] == pytest.approx(100.0) and s16["osr"] == pytest.approx(100.0)
    assert s16["spl"] == pytest.approx(50 * (SPL_A + SPL_B), rel=1e-5)
    assert s16["spl_clipped"] == pytest.approx(50 * (SPLC_A + SPLC_B), rel=1e-5)
    # env_airsim_2 = {C, D} scored, E missing: NE (58.3095 + 31.6228) / 2 = 44.966;
    # SR 0; OSR 50 (D); SPL 0.
    s2 = res["per_scene"]["env_airsim_2"]
    assert s2["episodes"] == 2 and s2["missing"] == 1
    assert s2["ne"] == pytest.approx((NE_C + NE_D) / 2, rel=1e-5)
    assert s2["sr"] == 0.0 and s2["osr"] == pytest.approx(50.0)
    assert s2["spl"] == 0.0 and s2["spl_clipped"] == 0.0
    # Overall, 4 scored: NE (12 + 15 + 58.3095 + 31.6228) / 4 = 29.233; SR 2/4; OSR 3/4;
    # SPL 100 · (0.8620541 + 1.3333037) / 4 = 54.88; SPLc 100 · 1.8620690 / 4 = 46.55.
    ov = res["overall"]
    assert ov["episodes"] == 4 and ov["missing"] == 1
    assert ov["ne"] == pytest.approx((12 + 15 + NE_C + NE_D) / 4, rel=1e-5)
    assert ov["sr"] == pytest.approx(50.0) and ov["osr"] == pytest.approx(75.0)
    assert ov["spl"] == pytest.approx(25 * (SPL_A + SPL_B), rel=1e-5)
    assert ov["spl_clipped"] == pytest.approx(25 * (SPLC_A + SPLC_B), rel=1e-5)
    assert "ndtw" not in ov

    # The table: episodes, missing, NE, SR, OSR, SPL, SPLc.
    assert _row(printed, "env_airsim_16") == ["2", "0", "13.50", "100.0", "100.0", "109.8",
                                              "93.1"]
    assert _row(printed, "env_airsim_2") == ["2", "1", "44.97", "0.0", "50.0", "0.0", "0.0"]
    assert _row(printed, "overall") == ["4", "1", "29.23", "50.0", "75.0", "54.9", "46.6"]
    assert "4 of 5 annotated episodes scored, 1 missing" in printed
    assert printed.index("env_airsim_2 ") < printed.index("env_airsim_16")


def test_success_radius_option(files, capsys):
    # r = 10: A (NE 12) and B (15) fail; D's pass-by at 10 m is no oracle hit (strict <).
    rc = cli.main([str(files["openfly_pred.json"]), str(files["openfly.json"]),
                   "--protocol", "openfly", "--success-radius", "10"])
    assert rc == 0
    assert _row(capsys.readouterr().out, "overall")[2:] == ["29.23", "0.0", "0.0", "0.0", "0.0"]


def test_aerialvln_overall_and_per_scene(files, tmp_path, capsys):
    out_json = tmp_path / "res.json"
    rc = cli.main([str(files["aerial_pred.json"]), str(files["val_unseen.json"]),
                   "--protocol", "aerialvln", "--json", str(out_json)])
    printed = capsys.readouterr().out
    assert rc == 0
    res = json.loads(out_json.read_text())
    assert list(res["per_scene"]) == ["3", "12"]
    ep = res["episodes"]
    assert ep["2"]["ne"] == pytest.approx(10.0, rel=1e-5) and ep["2"]["success"] == 1.0
    assert ep["1"]["spl"] == pytest.approx(60 / 45.001, rel=1e-5)
    assert ep["1"]["spl_clipped"] == pytest.approx(1.0)
    assert ep["2"]["spl"] == pytest.approx(50 / 90.001, rel=1e-5)
    assert ep["2"]["spl_clipped"] == pytest.approx(50 / 90, rel=1e-5)
    for k, v in NDTW.items():
        assert ep[k]["ndtw"] == pytest.approx(v, rel=1e-5), k
    assert ep["3"]["sdtw"] == 0.0 and ep["3"]["ne"] == pytest.approx(50.0)

    # Scene 3 = {1, 2}: NE (15 + 10) / 2 = 12.5; SR, OSR 100; nDTW = SDTW = mean of both.
    s3 = res["per_scene"]["3"]
    assert s3["episodes"] == 2 and s3["missing"] == 0
    assert s3["ne"] == pytest.approx(12.5, rel=1e-5) and s3["sr"] == pytest.approx(100.0)
    assert s3["spl"] == pytest.approx(50 * (60 / 45.001 + 50 / 90.001), rel=1e-5)
    assert s3["spl_clipped"] == pytest.approx(50 * (1 + 50 / 90), rel=1e-5)
    assert s3["ndtw"] == pytest.approx(50 * (NDTW["1"] + NDTW["2"]), rel=1e-5)
    assert s3["sdtw"] == pytest.approx(s3["ndtw"], rel=1e-6)
    # Scene 12 = {3} scored, 4 missing: NE 50, SR 0, nDTW 100 · exp(-1.25) = 28.65, SDTW 0.
    s12 = res["per_scene"]["12"]
    assert s12["episodes"] == 1 and s12["missing"] == 1
    assert s12["ne"] == pytest.approx(50.0) and s12["sr"] == 0.0 and s12["osr"] == 0.0
    assert s12["ndtw"] == pytest.approx(100 * NDTW["3"], rel=1e-5) and s12["sdtw"] == 0.0
    # Overall, 3 scored: NE (15 + 10 + 50) / 3 = 25; SR 2/3; SDTW (nDTW_1 + nDTW_2) / 3.
    ov = res["overall"]
    assert ov["episodes"] == 3 and ov["missing"] == 1
    assert ov["ne"] == pytest.approx(25.0, rel=1e-5)
    assert ov["sr"] == pytest.approx(200 / 3, rel=1e-5)
    assert ov["ndtw"] == pytest.approx(100 * sum(NDTW.values()) / 3, rel=1e-5)
    assert ov["sdtw"] == pytest.approx(100 * (NDTW["1"] + NDTW["2"]) / 3, rel=1e-5)

    # Table columns: episodes, missing, NE, SR, OSR, SPL, SPLc, nDTW, SDTW.
    assert _row(printed, "12") == ["1", "1", "50.00", "0.0", "0.0", "0.0", "0.0", "28.7", "0.0"]
    assert _row(printed, "3")[:7] == ["2", "0", "12.50", "100.0", "100.0", "94.4", "77.8"]


def _bad_preds(tmp_path, data) -> str:
    path = tmp_path / "bad_pred.json"
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(path)


@pytest.mark.parametrize("case", ["unknown key", "no positions", "short row", "not finite",
                                  "bad json", "not an object", "no predictions file",
                                  "no annotation file", "bad annotation", "wrong protocol"])
def test_bad_input_exits_2_naming_file_and_episode(files, tmp_path, capsys, case):
    ann, pred = str(files["openfly.json"]), str(files["openfly_pred.json"])
    good = OPENFLY_PRED[KA]
    # (predictions, annotations, what the one error line must name)
    if case == "unknown key":
        pred = _bad_preds(tmp_path, {KA: good, "env_airsim_99/x/y/z": good})
        needles = [pred, "episode 'env_airsim_99/x/y/z'", "not in the annotations", ann]
    elif case == "no positions":
        pred = _bad_preds(tmp_path, {KA: good, KB: {"path": [[0, 0, 0]]}})
        needles = [pred, f"episode {KB!r}", "'positions'", "missing"]
    elif case == "short row":
        pred = _bad_preds(tmp_path, {KB: {"positions": [[0, 0, 0], [1, 2]]}})
        needles = [pred, f"episode {KB!r}", "'positions'", "row 1"]
    elif case == "not finite":
        pred = _bad_preds(tmp_path, '{"%s": {"positions": [[0, 0, 0], [NaN, 0, 0]]}}' % KA)
        needles = [pred, f"episode {KA!r}", "row 1 is not finite"]
    elif case == "bad json":
        pred = _bad_preds(tmp_path, '{"%s": {"positions": [[0, 0, 0]' % KA)
        needles = [pred, "not valid JSON"]
    elif case == "not an object":
        pred = _bad_preds(tmp_path, [good])
        needles = [pred, "expected a JSON object"]
    elif case == "no predictions file":
        pred = str(tmp_path / "missing.json")
        needles = [pred, "no such predictions file"]
    elif case == "no annotation file":
        ann = str(tmp_path / "missing_ann.json")
        needles = [ann, "no such annotation file"]
    elif case == "bad annotation":
        eps = json.loads(json.dumps(OPENFLY))
        del eps[1]["pos"]
        ann = str(tmp_path / "bad_ann.json")
        with open(ann, "w") as f:
            json.dump(eps, f)
        needles = [ann, "episode 1", "'pos'", "missing"]
    else:  # an AerialVLN file read as OpenFly
        ann = str(files["val_unseen.json"])
        needles = [ann, "expected a JSON list", "aerialvln"]
    out_json = tmp_path / "never.json"
    rc = cli.main([pred, ann, "--protocol", "openfly", "--json", str(out_json)])
    cap = capsys.readouterr()
    assert rc == 2
    assert cap.out == ""  # nothing scored, no table
    assert not out_json.exists()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), cap.err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_bad_options(files, tmp_path, capsys):
    args = [str(files["openfly_pred.json"]), str(files["openfly.json"]), "--protocol"]
    with pytest.raises(SystemExit) as e:
        cli.main(args + ["r2r"])
    assert e.value.code == 2 and "invalid choice: 'r2r'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(args + ["openfly", "--success-radius", "-5"])
    assert e.value.code == 2 and "--success-radius" in capsys.readouterr().err
    out = tmp_path / "no_dir" / "res.json"
    assert cli.main(args + ["openfly", "--json", str(out)]) == 2
    cap = capsys.readouterr()
    assert cap.err.startswith("error: --json") and str(out) in cap.err and cap.out == ""


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    text = capsys.readouterr().out
    assert e.value.code == 0
    for word in ("PREDICTIONS", "ANNOTATIONS", "--protocol", "--json", "--success-radius"):
        assert word in text


def test_module_entry_point(files, tmp_path):
    """The real ``python -m experiments.evaluate`` (the one subprocess run)."""
    out_json = tmp_path / "res.json"
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.evaluate", str(files["aerial_pred.json"]),
         str(files["val_unseen.json"]), "--protocol", "aerialvln", "--json", str(out_json)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert _row(proc.stdout, "overall")[:4] == ["3", "1", "25.00", "66.7"]
    assert json.loads(out_json.read_text())["overall"]["episodes"] == 3
