import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from s2d_jax import interface
from s2d_jax.configs import AERIALVLN_ENV, OPENFLY_ENV, TaskConfig
from s2d_jax.envs import actions, language, routes, splits
from s2d_jax.envs import scene as scene_lib

B = 16  # one compiled batch size per preset


def _np(tree):
    return jax.tree.map(np.asarray, tree)


@pytest.fixture(scope="module")
def openfly():
    eps, ok = splits.make_split("val_unseen", B, OPENFLY_ENV, with_valid=True)
    return OPENFLY_ENV, _np(eps), np.asarray(ok)


@pytest.fixture(scope="module")
def aerial():
    cfg = AERIALVLN_ENV
    eps, ok = splits.make_split("test", 8, cfg, with_valid=True)
    return cfg, _np(eps), np.asarray(ok)


def _one(eps, b):
    return jax.tree.map(lambda x: x[b], eps)


@pytest.mark.parametrize("which", ["openfly", "aerial"])
def test_shapes_and_basic_invariants(which, request):
    cfg, eps, ok = request.getfixturevalue(which)
    t, n = cfg.task, eps.start_pose.shape[0]
    assert ok.all()
    assert eps.reference.shape == (n, t.max_ref_len, 3) and eps.tokens.shape == (n, t.max_tokens)
    assert eps.subgoals.shape == (n, t.max_subgoals, 3) and eps.tokens.dtype == np.int32
    assert eps.mention_mask.shape == (n, cfg.scene.num_objects)
    n_sub = eps.subgoal_valid.sum(-1)
    assert np.all((n_sub >= t.min_subgoals) & (n_sub <= t.max_subgoals))
    # Start strictly farther than min_start_goal (> success radius) from the goal.
    assert np.all(np.linalg.norm(eps.goal[:, :2] - eps.start_pose[:, :2], axis=-1)
                  > t.min_start_goal)
    # Yaw a multiple of the turn increment (30° / 15°).
    inc = actions.motion(cfg.preset)["turn"]
    k = eps.start_pose[:, 3] / inc
    np.testing.assert_allclose(k, np.round(k), atol=1e-4)
    # Reference: row 0 the start, last valid row the goal, within R rows.
    rows = np.arange(n)
    np.testing.assert_allclose(eps.reference[:, 0], eps.start_pose[:, :3], atol=1e-4)
    np.testing.assert_allclose(eps.reference[rows, eps.reference_len - 1], eps.goal, atol=1e-4)
    assert np.all(eps.reference_len <= t.max_ref_len)


@pytest.mark.parametrize("which", ["openfly", "aerial"])
def test_route_never_enters_a_box(which, request):
    cfg, eps, _ = request.getfixturevalue(which)
    rows = jax.vmap(scene_lib.segment_blocked, in_axes=(None, 0, 0, None))
    hit = jax.jit(jax.vmap(rows, in_axes=(0, 0, 0, None)))(
        eps.scene, eps.reference[:, :-1], eps.reference[:, 1:], cfg.collision_margin)
    live = np.arange(eps.reference.shape[1] - 1)[None] < (eps.reference_len[:, None] - 1)
    assert not np.any(np.asarray(hit) & live)
    inside = jax.jit(jax.vmap(scene_lib.point_in_boxes, in_axes=(0, 0, None)))(
        eps.scene, eps.goal, cfg.collision_margin)
    assert not np.any(np.asarray(inside))


def _phrase(scene, s):
    return f"{interface.COLORS[scene.color[s]]} {interface.CATEGORIES[scene.category[s]]}"


@pytest.mark.parametrize("which", ["openfly", "aerial"])
def test_instruction_mentions_and_relations(which, request):
    cfg, eps, _ = request.getfixturevalue(which)
    pitch = cfg.scene.pitch
    for b in range(eps.start_pose.shape[0]):
        ep = _one(eps, b)
        sc = ep.scene
        text = routes.instruction_text(ep.tokens, ep.token_mask)
        lm = sc.valid & (sc.category >= 1)
        mentioned = np.flatnonzero(ep.mention_mask)
        assert np.all(lm[mentioned]) and ep.mention_mask[ep.target]
        pairs = list(zip(sc.category[lm], sc.color[lm], strict=True))
        for s in mentioned:  # colour + category named, and unique in the scene
            assert f"the {_phrase(sc, s)}" in text, (text, _phrase(sc, s))
            assert pairs.count((sc.category[s], sc.color[s])) == 1
        assert mentioned.size == ep.subgoal_valid.sum() + 1
        clauses = [language.tokenize(c) for c in text.rstrip(".").split("then")]
        n_sub = int(ep.subgoal_valid.sum())
        assert len(clauses) == n_sub + 2 and _phrase(sc, ep.target) in " ".join(clauses[-1])
        corner = np.asarray(scene_lib.landmark_corner(sc, cfg.scene))
        ref = ep.reference[: int(ep.reference_len)]
        for m in range(n_sub):
            node = ep.subgoals[m, :2]
            s = [s for s in mentioned if s != ep.target and np.all(corner[s] * pitch == node)]
            assert len(s) == 1
            s = s[0]
            words = clauses[m + 1]
            assert _phrase(sc, s) in " ".join(words)
            r = int(np.argmin(np.linalg.norm(ref[:, :2] - node, axis=-1)))
            d_in, d_out = ref[r, :2] - ref[r - 1, :2], ref[r + 1, :2] - ref[r, :2]
            said = "left" if "left" in words else "right" if "right" in words else None
            if "turn" in words:  # turn direction from the route geometry
                cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
                assert abs(cross) > 1e-3 and said == ("left" if cross > 0 else "right")
            elif said is not None:  # passed on one side while going straight
                rel = sc.center[s, :2] - node
                assert abs(d_in[0] * d_out[1] - d_in[1] * d_out[0]) < 1e-3
                side = d_in[0] * rel[1] - d_in[1] * rel[0]
                assert said == ("left" if side > 0 else "right")
            else:  # "fly to the ...": the goal landmark sits at this last intersection
                assert m == n_sub - 1 and np.all(corner[ep.target] * pitch == node)


def test_determinism_and_splits(openfly):
    cfg, eps, _ = openfly
    again = _np(splits.make_split("val_unseen", B, cfg))
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(eps), strict=True):
        np.testing.assert_array_equal(a, b)
    seeds = {s: set(np.asarray(splits.split_keys(s, B, cfg)[0]).tolist()) for s in splits.SPLITS}
    assert seeds["train"] == seeds["val_seen"]
    for a, b in (("train", "val_unseen"), ("train", "test"), ("val_unseen", "test")):
        assert not seeds[a] & seeds[b]
    train = _np(splits.make_split("train", B, cfg))
    seen = _np(splits.make_split("val_seen", B, cfg))
    np.testing.assert_array_equal(train.scene.center, seen.scene.center)  # same scenes
    assert not np.allclose(train.start_pose, seen.start_pose)  # new episodes
    with pytest.raises(ValueError, match="'val_hidden'"):
        splits.make_split("val_hidden", 2, cfg)


def test_one_scene_map_per_split(openfly):
    """split_keys, the random draws (fresh episodes, the env's reset, CLIP's views) and the
    seed map agree: every seed a split draws is one of its split_scene_seed(split, i)."""
    cfg = openfly[0]
    for split in splits.SPLITS:
        n = splits.num_split_scenes(split, cfg)
        own = np.asarray(splits.split_scene_seed(split, np.arange(n), cfg))
        assert len(set(own.tolist())) == n
        np.testing.assert_array_equal(splits.split_keys(split, n + 3, cfg)[0],
                                      np.concatenate([own, own[:3]]))
        drawn = splits.random_scene_seed(jax.random.PRNGKey(2), split, cfg, (256,))
        assert set(np.asarray(drawn).tolist()) <= set(own.tolist())
    with pytest.raises(ValueError, match="'dev'"):
        splits.random_scene_seed(jax.random.PRNGKey(0), "dev", cfg)


def test_sample_episode_key_determinism(openfly):
    cfg, eps, _ = openfly
    keys = jax.random.split(jax.random.PRNGKey(9), B)
    keys = keys.at[1].set(keys[0])  # episodes 0 and 1: same key, same scene
    scenes = jax.tree.map(lambda x: jnp.asarray(x).at[1].set(x[0]), eps.scene)
    out, ok = _np(routes.sample_episodes(keys, scenes, cfg))
    assert ok.all()
    np.testing.assert_array_equal(out.tokens[0], out.tokens[1])
    np.testing.assert_array_equal(out.reference[0], out.reference[1])
    assert not np.array_equal(out.reference[0], eps.reference[0])  # other key, other route


def test_bad_task_config():
    """A task config that admits no route is refused when it is built, before sampling."""
    with pytest.raises(ValueError, match="TaskConfig.max_subgoals must be >= 3"):
        TaskConfig(min_subgoals=3, max_subgoals=2)
    with pytest.raises(ValueError, match="TaskConfig.min_start_goal must be >= EnvConfig"):
        dataclasses.replace(OPENFLY_ENV, task=TaskConfig(min_start_goal=10.0))


def _check_route_rules(cfg, eps):
    """The validity rules, checked from the episodes' own arrays (not the sampler's flag)."""
    t = cfg.task
    start_goal = np.linalg.norm(eps.goal[:, :2] - eps.start_pose[:, :2], axis=-1)
    assert np.all(start_goal > t.min_start_goal), start_goal.min()
    assert np.all(start_goal > cfg.success_radius)  # never starts inside the success radius
    assert np.all((eps.reference_len >= 2) & (eps.reference_len <= t.max_ref_len))
    assert np.all(eps.token_mask.sum(-1) <= t.max_tokens)
    # the reference runs from the start to the goal
    np.testing.assert_allclose(eps.reference[:, 0], eps.start_pose[:, :3], atol=1e-4)
    last = eps.reference[np.arange(len(eps.goal)), eps.reference_len - 1]
    np.testing.assert_allclose(last, eps.goal, atol=1e-3)


@pytest.mark.parametrize("cfg, n", [(OPENFLY_ENV, B), (AERIALVLN_ENV, 8)],
                         ids=["openfly", "aerialvln"])
def test_every_split_of_both_benchmarks_has_valid_routes(cfg, n):
    for split in splits.SPLITS:
        eps, ok = splits.make_split(split, n, cfg, with_valid=True)
        assert np.asarray(ok).all(), split
        _check_route_rules(cfg, _np(eps))


def test_invalid_routes_are_resampled_or_refused():
    """With min_start_goal = 140 m (openfly routes average 74 m start to goal) no
    first-round candidate of these 16 val_unseen episodes was valid when measured; later
    rounds find valid routes for most; an episode still without one is flagged, and
    make_split refuses the split, naming it."""
    cfg = dataclasses.replace(OPENFLY_ENV, task=dataclasses.replace(OPENFLY_ENV.task,
                                                                    min_start_goal=140.0))
    seeds, keys = splits.split_keys("val_unseen", B, cfg)
    uniq, inv = np.unique(np.asarray(seeds), return_inverse=True)
    scenes = [splits.scene_from_seed(int(sd), cfg) for sd in uniq]
    scenes = jax.tree.map(lambda *xs: np.stack(xs)[inv], *scenes)
    eps, ok = _np(routes.sample_episodes(keys, scenes, cfg))
    assert 0 < ok.sum() < B, ok  # resampling found most; some scenes have none this long
    _check_route_rules(cfg, jax.tree.map(lambda x: x[ok], eps))
    bad = np.flatnonzero(~ok)
    with pytest.raises(ValueError, match=rf"split 'val_unseen': episode\(s\) \[{bad[0]}"):
        splits.make_split("val_unseen", B, cfg)


@pytest.mark.parametrize("yaw_deg, first_dir, want", [
    # rel = angle of first_dir minus yaw, in (-180, 180]; > 0 is counter-clockwise (left)
    (0, (1, 0), language.START_AHEAD),  # rel 0
    (0, (0, 1), language.START_LEFT),  # rel +90
    (0, (0, -1), language.START_RIGHT),  # rel -90
    (0, (-1, 0), language.START_AROUND),  # rel 180
    (45, (1, 0), language.START_AHEAD),  # rel -45: the boundary is ahead
    (60, (1, 0), language.START_RIGHT),  # rel -60
    (135, (1, 0), language.START_AROUND),  # rel -135: the boundary is around
    (120, (1, 0), language.START_RIGHT),  # rel -120
    (270, (-1, 0), language.START_RIGHT),  # rel 180 - 270 = -90
    (315, (0, 1), language.START_AROUND),  # rel 90 - 315 = -225 = +135
])
def test_start_turn_code_by_hand(yaw_deg, first_dir, want):
    code = routes.start_turn_code(jnp.float32(np.radians(yaw_deg)), jnp.asarray(first_dir))
    assert int(code) == want

