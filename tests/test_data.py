import json
import math

import numpy as np
import pytest

from s2d_jax.data import evaluate_file, load_aerialvln, load_openfly, ned_to_zup
from s2d_jax.envs import language

OPENFLY_EPISODES = [
    {
        "image_path": "env_airsim_16/astar_data/medium_average/2025-1-9_13-18-9_387451659",
        "gpt_instruction": "Take off, fly forward to the red building and land.",
        "action": [-1, -1, 9, 9, 3, 1, -2, 0],
        "index_list": [f"20250109_131812_{i}" for i in range(8)],
        "pos": [[0, 0, 0, 0.5], [0, 0, 3, 0.5], [0, 0, 6], [9, 0, 6], [18, 0, 6], [18, 0, 6],
                [18, -3, 6], [18, -3, 3, 0.1]],
        "yaw": [0.0, 0.0, 0.0, 0.0, 0.0, -0.52, -0.52, -0.52],
    },
    {
        "image_path": "env_airsim_18/astar_data/high_short_updown/x",
        "gpt_instruction": "Fly up to the roof.",
        "action": [4, 4, 0],
        "index_list": ["a", "b", "c"],
        "pos": [[1, 2, 3], [1, 2, 6], [1, 2, 9]],
        "yaw": [1.0, 1.0, 1.0],
    },
]

AERIAL_EPISODES = {"episodes": [{
    "episode_id": 7, "trajectory_id": "t3", "scene_id": 2,
    "start_position": [10.0, 20.0, -5.0],
    # NED heading 90° (facing east): q = (cos 45°, 0, 0, sin 45°).
    "start_rotation": [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)],
    "goals": [{"position": [10.0, 40.0, -5.0], "radius": 20.0}],
    "reference_path": [[10.0, 20.0, -5.0, 0.0], [10.0, 30.0, -5.0, 0.0], [10.0, 40.0, -5.0, 0.0]],
    "actions": [1, 1, 0],
    "instruction": {"instruction_text": "Fly east along the road and stop.",
                    "instruction_tokens": []},
}]}


def _write(tmp_path, name, data):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_load_openfly(tmp_path):
    path = _write(tmp_path, "openfly.json", OPENFLY_EPISODES)
    recs = load_openfly(path, max_tokens=16)
    r = recs[0]
    assert r.scene == "env_airsim_16" and r.trajectory_class == "medium_average"
    assert r.key == OPENFLY_EPISODES[0]["image_path"] and r.index == 0
    # -1 (take-off) -> 4 (up 3 m), -2 (landing) -> 5 (down 3 m); 0..9 unchanged.
    assert r.actions.tolist() == [4, 4, 9, 9, 3, 1, 5, 0]
    assert r.takeoff.tolist() == [True, True] + [False] * 6
    assert r.landing.tolist() == [False] * 6 + [True, False]
    assert r.positions.shape == (8, 3) and r.positions[0].tolist() == [0, 0, 0]
    np.testing.assert_allclose(r.goal, [18, -3, 3])  # last pos, fourth value dropped
    np.testing.assert_allclose(r.reference, r.positions)
    np.testing.assert_allclose(r.start_pose, [0, 0, 0, 0])
    assert r.image_stems[2] == "20250109_131812_2"
    # Vocabulary built from the file: decoding gives the normalised instruction back.
    vocab = language.build_vocabulary_from_texts([e["gpt_instruction"] for e in OPENFLY_EPISODES])
    text = "take off, fly forward to the red building and land."
    assert vocab.decode(r.tokens, r.token_mask) == text
    assert recs[1].trajectory_class == "high_short_updown" and recs[1].tokens.shape == (16,)
    # An explicit vocabulary is used as given (unknown words -> UNK).
    recs = load_openfly(path, vocab=language.default_vocabulary(), max_tokens=16)
    assert language.UNK not in recs[1].tokens.tolist()  # "fly up to the roof ." all known


@pytest.mark.parametrize("field, edit, needle", [
    ("gpt_instruction", lambda e: e.pop("gpt_instruction"), "missing"),
    ("yaw", lambda e: e["yaw"].pop(), "has 7 entries but 'action' has 8"),
    ("action", lambda e: e["action"].__setitem__(3, 12), "unknown action id 12"),
    ("pos", lambda e: e["pos"].__setitem__(2, [1, 2]), "row 2"),
    ("image_path", lambda e: e.__setitem__("image_path", "a/b"), "expected"),
])
def test_openfly_errors(tmp_path, field, edit, needle):
    eps = json.loads(json.dumps(OPENFLY_EPISODES))
    edit(eps[0])
    path = _write(tmp_path, "bad.json", [eps[1], eps[0]])
    with pytest.raises(ValueError) as err:
        load_openfly(path)
    msg = str(err.value)
    assert str(path) in msg and "episode 1" in msg and repr(field) in msg and needle in msg


def test_openfly_not_a_list(tmp_path):
    path = _write(tmp_path, "bad.json", {"episodes": []})
    with pytest.raises(ValueError, match="JSON list"):
        load_openfly(path)


def test_load_aerialvln_frames(tmp_path):
    path = _write(tmp_path, "val_unseen.json", AERIAL_EPISODES)
    (r,) = load_aerialvln(path)
    assert (r.key, r.episode_id, r.trajectory_id, r.scene_id) == ("7", "7", "t3", "2")
    assert r.scene == "2"  # the scene_id, the grouping key of per-scene results
    # NED (x, y, z) -> z-up (x, -y, -z); east (+y NED) is -y here.
    np.testing.assert_allclose(r.start_pose[:3], [10, -20, 5])
    np.testing.assert_allclose(r.goal, [10, -40, 5])
    np.testing.assert_allclose(r.reference, [[10, -20, 5], [10, -30, 5], [10, -40, 5]])
    # NED heading +90° (east) -> z-up yaw -90°: forward (cos, sin) = (0, -1) points to -y.
    assert r.start_pose[3] == pytest.approx(-math.pi / 2, abs=1e-6)
    assert r.actions.tolist() == [1, 1, 0]
    vocab = language.build_vocabulary_from_texts(["Fly east along the road and stop."])
    assert vocab.decode(r.tokens, r.token_mask) == "fly east along the road and stop."
    np.testing.assert_allclose(ned_to_zup([[1, 2, 3]]), [[1, -2, -3]])


@pytest.mark.parametrize("field, edit, needle", [
    ("start_rotation", lambda e: e.__setitem__("start_rotation", [1, 0, 0]), "expected 4"),
    ("actions", lambda e: e["actions"].__setitem__(1, 8), "unknown action id 8"),
    ("instruction", lambda e: e["instruction"].pop("instruction_text"), "instruction_text"),
    ("goals", lambda e: e.__setitem__("goals", []), "non-empty"),
    ("reference_path", lambda e: e.pop("reference_path"), "missing"),
])
def test_aerialvln_errors(tmp_path, field, edit, needle):
    data = json.loads(json.dumps(AERIAL_EPISODES))
    data["episodes"].insert(0, json.loads(json.dumps(data["episodes"][0])))
    edit(data["episodes"][1])
    path = _write(tmp_path, "bad.json", data)
    with pytest.raises(ValueError) as err:
        load_aerialvln(path)
    msg = str(err.value)
    assert str(path) in msg and "episode 1" in msg and repr(field) in msg and needle in msg


def test_evaluate_openfly(tmp_path):
    ann = _write(tmp_path, "openfly.json", OPENFLY_EPISODES)
    k0, k1 = (e["image_path"] for e in OPENFLY_EPISODES)
    preds = {
        # goal (18, -3, 3); final (18, 0, 3): NE = 3 < 20 -> success.
        k0: {"positions": [[0, 0, 0], [0, 0, 3], [18, 0, 3], [18, 0, 3]]},
        # goal (1, 2, 9); final (1, 2, 40): NE = 31 -> failure; no row within 20 m.
        k1: {"positions": [[1, 2, 3], [1, 2, 40]]},
    }
    pred_path = _write(tmp_path, "pred.json", preds)
    out = evaluate_file(pred_path, ann, "openfly")
    e0, e1 = out["episodes"][k0], out["episodes"][k1]
    assert e0["ne"] == pytest.approx(3.0) and e0["success"] == 1.0 and e0["num_steps"] == 3
    # SPL = 1 · ‖(18,-3,3) − 0‖ / (1e-3 + 3 + 18 + 0) = sqrt(342) / 21.001
    assert e0["spl"] == pytest.approx(math.sqrt(342.0) / 21.001, rel=1e-5)
    assert e1["ne"] == pytest.approx(31.0) and e1["success"] == 0.0 and e1["oracle_success"] == 0.0
    agg = out["aggregate"]
    assert agg["sr"] == pytest.approx(50.0) and agg["osr"] == pytest.approx(50.0)
    assert agg["ne"] == pytest.approx(17.0) and agg["episodes"] == 2 and agg["missing"] == 0
    assert "ndtw" not in agg
    # One episode a scene: each scene's row is its episode's metrics in percent.
    assert e0["scene"] == "env_airsim_16" and e1["scene"] == "env_airsim_18"
    s16, s18 = out["per_scene"]["env_airsim_16"], out["per_scene"]["env_airsim_18"]
    assert list(out["per_scene"]) == ["env_airsim_16", "env_airsim_18"]
    assert s16["ne"] == pytest.approx(3.0) and s16["sr"] == 100.0 and s16["episodes"] == 1
    assert s16["spl_clipped"] == pytest.approx(100 * math.sqrt(342.0) / 21.0, rel=1e-5)
    assert s18["ne"] == pytest.approx(31.0) and s18["sr"] == 0.0 and s18["missing"] == 0


def test_evaluate_aerialvln_dtw(tmp_path):
    ann = _write(tmp_path, "val.json", AERIAL_EPISODES)
    # z-up reference (10,-20,5) (10,-30,5) (10,-40,5); path (10,-20,5) (10,-35,5):
    # NE_xy = 5 <= 20 -> success. DTW: D00 = 0, D01 = 10, D02 = 30, D10 = 15,
    # D11 = 5 + min(0, 10, 15) = 5, D12 = 5 + min(10, 30, 5) = 10 -> nDTW = exp(-10 / (3·20)).
    out = evaluate_file({"7": {"positions": [[10, -20, 5], [10, -35, 5]]}}, ann, "aerialvln")
    e = out["episodes"]["7"]
    assert e["ne"] == pytest.approx(5.0) and e["success"] == 1.0
    assert e["ndtw"] == pytest.approx(math.exp(-10.0 / 60.0), rel=1e-5)
    assert e["sdtw"] == pytest.approx(e["ndtw"])
    assert out["aggregate"]["ndtw"] == pytest.approx(100 * math.exp(-10.0 / 60.0), rel=1e-5)


def test_evaluate_errors(tmp_path):
    ann = _write(tmp_path, "val.json", AERIAL_EPISODES)
    pred = _write(tmp_path, "pred.json", {"99": {"positions": [[0, 0, 0]]}})
    with pytest.raises(ValueError) as err:
        evaluate_file(pred, ann, "aerialvln")
    assert str(pred) in str(err.value) and "'99'" in str(err.value) and "'key'" in str(err.value)
    with pytest.raises(ValueError, match="field 'positions': missing"):
        evaluate_file({"7": {"path": []}}, ann, "aerialvln")
    with pytest.raises(ValueError, match="protocol"):
        evaluate_file({}, ann, "r2r")
