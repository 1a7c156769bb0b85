"""The harder-task rules (envs/task_rules.py): off, the sampler is unchanged; on, each rule
holds on hand-built cases and on sampled episodes."""

import dataclasses
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax import interface
from s2d_jax.configs import AERIALVLN_ENV, AERIALVLN_TASK, OPENFLY_ENV, CameraConfig, preset
from s2d_jax.envs import camera, language, routes, splits, task_rules
from s2d_jax.envs import scene as scene_lib
from s2d_jax.envs.types import Scene

PASS, TURN, ARRIVE = routes.PASS, routes.TURN, routes.ARRIVE


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        a = np.asarray(leaf)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# Recorded from the sampler before the task rules existed (commit 3b94895): the first 8
# episodes of two splits and scene 3, for both benchmarks' default configurations.
RECORDED = {
    ("openfly", "train"): "f9d76222b542ff29d69b53edf7abade51a4fa738349bb241f3b2c9fa17cc2c26",
    ("openfly", "val_unseen"): "b4e5743df5ddc74c6ac7edd28ca6707e8ddc3307a57f647e09313fe5d223ce47",
    ("openfly", "scene3"): "a55c3431632420c9039d1b74cd34b20049143851ca71e9730eb473ef3f962d7f",
    ("aerialvln", "train"): "b2e0b70114d0f8565591683f9d59f27b5c8404b188a5fcd15761fec064d600ba",
    ("aerialvln", "val_unseen"): "8eb8c29e0442ed04acbfe879e346d394bfdf1b6132dbbc1146ec48feeb8b73e4",
    ("aerialvln", "scene3"): "eea97ac9f646890e60e7c3dff8398f066dff053cf827916fa554cef26619959f",
}
OPENFLY_TRAIN_TOKENS0 = [2, 123, 275, 22, 113, 255, 245, 22, 256, 35, 255, 210, 117, 5, 269, 157,
                         22, 256, 35, 255, 293, 211, 265, 5, 269, 216, 256, 70, 275, 22, 243, 12,
                         255, 52, 71, 265, 4, 3] + [0] * 10
OPENFLY_TRAIN_REFLEN = [34, 33, 22, 20, 34, 16, 25, 24]


@pytest.mark.parametrize("name,cfg", [("openfly", OPENFLY_ENV), ("aerialvln", AERIALVLN_ENV)])
def test_default_sampler_output_unchanged(name, cfg):
    assert not task_rules.any_rule(cfg)
    for split in ("train", "val_unseen"):
        eps = splits.make_split(split, 8, cfg)
        assert _digest(eps) == RECORDED[(name, split)], (name, split)
        if (name, split) == ("openfly", "train"):
            assert np.asarray(eps.tokens[0]).tolist() == OPENFLY_TRAIN_TOKENS0
            assert np.asarray(eps.reference_len).tolist() == OPENFLY_TRAIN_REFLEN
    assert _digest(splits.scene_from_seed(3, cfg)) == RECORDED[(name, "scene3")]


def _scene(landmarks, pitch=60.0, num=8):
    """Landmarks [(i, j, category, colour)] beside intersection (i, j), 5 m into its lot."""
    center = np.full((num, 3), -1e4, np.float32)
    half = np.zeros((num, 3), np.float32)
    cat = np.zeros(num, np.int32)
    col = np.zeros(num, np.int32)
    valid = np.zeros(num, bool)
    for s, (i, j, k, c) in enumerate(landmarks):
        center[s] = (i * pitch + 15.0, j * pitch + 15.0, 4.0)
        half[s] = (3.0, 3.0, 4.0)
        cat[s], col[s], valid[s] = k, c, True
    return Scene(center=jnp.asarray(center), half=jnp.asarray(half), category=jnp.asarray(cat),
                 color=jnp.asarray(col), valid=jnp.asarray(valid))


def test_passes_lists_the_intersections_in_route_order():
    cfg = AERIALVLN_ENV  # pitch 60 m; hops of up to 3 blocks, start leg of 1 block
    nodes = jnp.asarray([[2, 0], [2, 2], [4, 2], [4, 2], [4, 2]])
    u_in = jnp.asarray([[1, 0], [0, 1], [1, 0], [1, 0], [1, 0]])
    hop_dir = jnp.asarray([[0, 1], [1, 0], [0, 0], [0, 0]])
    hop_len = jnp.asarray([2, 2, 0, 0])
    seq, ok, pos = task_rules.passes(nodes, u_in, hop_dir, hop_len, 2, jnp.asarray(60.0), cfg)
    got = [tuple(r) for r, o in zip(np.asarray(seq).tolist(), np.asarray(ok)) if o]
    # the start at intersection (1, 0), node (2, 0), hop north to (2, 2), hop east to (4, 2)
    assert got == [(1, 0), (2, 0), (2, 1), (2, 2), (3, 2), (4, 2)]
    assert np.asarray(pos).tolist() == [1, 3, 6, 6, 6]
    # a start 40 m behind the node is not at an intersection: the start row drops out
    _, ok2, _ = task_rules.passes(nodes, u_in, hop_dir, hop_len, 2, jnp.asarray(40.0), cfg)
    assert not bool(ok2[0]) and bool(ok2[1])


def test_order_rule_first_of_its_pair_after_the_previous_clause():
    cfg = AERIALVLN_ENV
    red_fountain, blue_church = (1, 0), (10, 2)
    # A and B: red fountains beside (1, 0) and (3, 0); C: a blue church beside (3, 2)
    scene = _scene([(1, 0, *red_fountain), (3, 0, *red_fountain), (3, 2, *blue_church)])
    seq = jnp.asarray([[0, 0], [1, 0], [2, 0], [3, 0], [3, 1], [3, 2]])
    seq_ok = jnp.ones(6, bool)
    # turning at B first: A, of the same pair, is reached before it -> ambiguous
    ok, _ = task_rules.order_rule(scene, jnp.asarray([1, 2]), 1, seq, seq_ok,
                                  jnp.asarray([3, 5]), cfg)
    assert not bool(ok)
    # A, then "the next red fountain" B, then C: valid, B is a repeat
    ok, rep = task_rules.order_rule(scene, jnp.asarray([0, 1, 2]), 2, seq, seq_ok,
                                    jnp.asarray([1, 3, 5]), cfg)
    assert bool(ok) and np.asarray(rep).tolist() == [False, True, False]
    # A, then C: B is passed between them but is not C's pair -> valid, no repeat
    ok, rep = task_rules.order_rule(scene, jnp.asarray([0, 2]), 1, seq, seq_ok,
                                    jnp.asarray([1, 5]), cfg)
    assert bool(ok) and not np.any(np.asarray(rep))


def test_pass_before_turn():
    t = jnp.ones(4, bool)
    f = lambda move, valid=t: bool(task_rules.pass_before_turn(jnp.asarray(move), valid, PASS,
                                                                TURN))
    assert f([TURN, PASS, TURN, ARRIVE])
    assert not f([TURN, PASS, ARRIVE, ARRIVE])  # the only turn comes before the pass
    assert not f([PASS, PASS, ARRIVE, ARRIVE])
    assert not f([PASS, TURN, TURN, TURN], jnp.asarray([True, False, False, False]))


def test_hidden_from_counts_the_landmark_in_every_direction():
    cfg = dataclasses.replace(AERIALVLN_ENV, camera=CameraConfig(width=32, height=32))
    assert task_rules.num_views(cfg) == 4  # 90° field of view
    scene = _scene([(2, 0, 1, 0)])  # an 8 m tall box centred at (135, 15)
    start = jnp.asarray([100.0, 15.0, 10.0])
    for yaw in (0.0, np.pi / 2, np.pi, -np.pi / 2):  # 35 m away: seen in one of the views
        assert not bool(task_rules.hidden_from(scene, start, jnp.asarray(yaw), 0, cfg))
    far = jnp.asarray([-2000.0, 15.0, 10.0])  # 6 m wide at 2 km: under a pixel
    assert bool(task_rules.hidden_from(scene, far, jnp.asarray(0.0), 0, cfg))
    assert bool(task_rules.hidden_from(scene, start, jnp.asarray(0.0), 1, cfg))  # other id


def test_duplicates_repeat_a_pair_and_default_scenes_do_not_change():
    sc_cfg = AERIALVLN_ENV.scene
    key = jax.random.PRNGKey(5)
    base = scene_lib.generate_scene(key, sc_cfg)
    dup = scene_lib.generate_scene(key, sc_cfg, 4)
    n_l = sc_cfg.num_landmarks
    pair = lambda s: set(zip(np.asarray(s.category[:n_l]).tolist(),
                             np.asarray(s.color[:n_l]).tolist()))
    counts = lambda s: np.asarray(jnp.sum(scene_lib.same_pair(s), 1))[:n_l]
    assert np.all(counts(dup)[-4:] >= 2)  # the last 4 landmarks repeat a pair
    # the landmarks before them are the default scene's
    np.testing.assert_array_equal(np.asarray(dup.category[:n_l - 4]),
                                  np.asarray(base.category[:n_l - 4]))
    assert len(pair(dup)) < n_l
    assert scene_lib.max_duplicates(sc_cfg) == 16  # round(0.5 * 32)
    with pytest.raises(ValueError, match="duplicate_landmarks"):
        dataclasses.replace(AERIALVLN_ENV, task=dataclasses.replace(
            AERIALVLN_ENV.task, duplicate_landmarks=17))


def test_with_next_prefixes_only_repeats():
    vocab = language.default_vocabulary()
    phrase = jax.vmap(language.describe)(jnp.asarray([1, 2]), jnp.asarray([0, 2]))
    ids, mask = language.with_next(phrase, jnp.asarray([True, False]))
    words = [[vocab.words[i] for i, k in zip(r, m) if k]
             for r, m in zip(np.asarray(ids).tolist(), np.asarray(mask).tolist())]
    assert words == [["next", "red", "fountain"], ["blue", "clock", "tower"]]


@pytest.fixture(scope="module")
def hard_episodes():
    """16 val_unseen episodes of the aerialvln task rules at a 32x32 camera."""
    cfg = dataclasses.replace(preset("aerialvln").env, camera=CameraConfig(width=32, height=32))
    return cfg, jax.tree.map(np.asarray, splits.make_split("val_unseen", 16, cfg))


def test_sampled_episodes_obey_the_rules(hard_episodes):
    cfg, eps = hard_episodes
    assert cfg.task == AERIALVLN_TASK
    vocab = language.default_vocabulary()
    colours = {vocab.index[c] for c in interface.COLORS}
    nxt = vocab.index["next"]
    n_next, kinds = 0, set()
    for b in range(16):
        tok, sc = eps.tokens[b], jax.tree.map(lambda x, b=b: x[b], eps.scene)
        text = routes.instruction_text(tok, eps.token_mask[b])
        assert " pass " in f" {text} " or "past" in text or "keep the" in text, text
        # "next <colour> <category>": a pair the city holds at least twice
        for i in np.flatnonzero((tok[:-1] == nxt) & np.isin(tok[1:], list(colours))):
            n_next += 1
            col = interface.COLORS.index(vocab.words[tok[i + 1]])
            same = (sc.color == col) & (sc.category > 0) & sc.valid
            cats = {int(k) for k in sc.category[same]}
            assert any(np.sum(same & (sc.category == k)) >= 2 for k in cats), text
        # the first sub-goal's landmark: out of all four start views
        sg = np.round(eps.subgoals[b, 0, :2] / cfg.scene.pitch).astype(int)
        corner = np.asarray(scene_lib.landmark_corner(sc, cfg.scene))
        beside = np.flatnonzero(eps.mention_mask[b] & np.all(corner == sg, -1))
        seen = []
        for s in beside:
            px = [int(np.sum(np.asarray(camera.render(
                sc, jnp.asarray([*eps.start_pose[b, :3], eps.start_pose[b, 3] + k * np.pi / 2]),
                cfg.camera, jax.random.PRNGKey(0))[2]) == s)) for k in range(4)]
            seen.append(max(px) < cfg.perception.min_pixels)
        assert any(seen), (b, text)
        # stated_heading: the opening names the turn from the start heading to the first
        # leg, the street from the start to the first sub-goal's intersection
        v = eps.subgoals[b, 0, :2] - eps.start_pose[b, :2]
        rel = np.degrees(np.arctan2(v[1], v[0]) - eps.start_pose[b, 3])
        rel = (rel + 180.0) % 360.0 - 180.0  # [-180, 180)
        side = "left" if rel > 0 else "right"
        if abs(rel) <= 45.0 + 1e-3:
            want, kind = (), "ahead"
            assert not text.startswith("turn"), (rel, text)
        elif abs(rel) < 135.0 - 1e-3:
            want, kind = (f"turn {side} and ", f"turn to your {side} and "), "side"
        else:
            want, kind = ("turn around and ", "turn back and "), "around"
        assert not want or text.startswith(want), (rel, text)
        kinds.add(kind)
    assert n_next >= 1  # over 16 episodes the order rule is exercised
    assert len(kinds) == 3, kinds  # ahead, a side turn and turning around all occur
