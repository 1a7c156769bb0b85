"""s2d_jax.sweep.episode_diff: the episodes one sweep row changes against another
(hand-computed cases; the command end to end is in tests/test_sweep.py)."""

import numpy as np
import pytest

from s2d_jax.sweep import episode_diff as D


def _rows():
    # 2 seeds x 4 episodes, max_steps 10
    a = {"success": np.array([[1, 0, 0, 1], [0, 0, 1, 1]], float),
         "oracle_success": np.array([[1, 0, 1, 1], [0, 0, 1, 1]], float),
         "steps": np.array([[5, 10, 4, 6], [10, 3, 5, 5]], float),
         "ne": np.zeros((2, 4))}
    b = {"success": np.array([[1, 1, 0, 0], [1, 0, 1, 1]], float),
         "oracle_success": np.array([[1, 1, 0, 0], [1, 0, 1, 1]], float),
         "steps": np.full((2, 4), 5.0), "ne": np.zeros((2, 4))}
    return a, b


def test_compare_counts_fixed_and_broken_episodes_by_hand():
    a, b = _rows()
    res = D.compare(a, b, {"route_m": np.array([10.0, 20.0, 30.0, 40.0])}, max_steps=10,
                    bins=2)
    # fixed (a fails, b succeeds): seed 0 episode 1, seed 1 episode 0; broken: seed 0 ep 3
    assert (res["fixed"], res["broken"]) == (2, 1)
    assert (res["sr_a"], res["sr_b"]) == (50.0, 62.5)  # 4 / 8 and 5 / 8
    assert res["per_seed"] == [{"sr_a": 50.0, "sr_b": 50.0, "fixed": 1, "broken": 1},
                               {"sr_a": 50.0, "sr_b": 75.0, "fixed": 1, "broken": 0}]
    # route quantiles [10, 25, 40]: episodes 0, 1 below 25 m, episodes 2, 3 above
    assert res["by_feature"]["route_m"] == [
        {"lo": 10.0, "hi": 25.0, "episodes": 2, "sr_a": 25.0, "sr_b": 75.0, "fixed": 2,
         "broken": 0},
        {"lo": 25.0, "hi": 40.0, "episodes": 2, "sr_a": 75.0, "sr_b": 50.0, "fixed": 0,
         "broken": 1}]
    # net change per episode over seeds: +1, +1, 0, -1 (episode 2 unchanged: not listed)
    assert res["changed"] == [{"episode": 0, "fixed": 1, "broken": 0},
                              {"episode": 1, "fixed": 1, "broken": 0},
                              {"episode": 3, "fixed": 0, "broken": 1}]
    # a's failures: s0e1 used all 10 steps; s0e2 passed the goal; s1e0 10 steps; s1e1
    # stopped after 3 steps without passing it. b's three failures all stopped away.
    assert res["failures"]["a"] == {"passed goal, stopped elsewhere": 1, "never stopped": 2,
                                    "stopped away": 1}
    assert res["failures"]["b"] == {"passed goal, stopped elsewhere": 0, "never stopped": 0,
                                    "stopped away": 3}
    md = D.markdown(res, "a", "b", "val_unseen")
    assert "SR 50.0 → 62.5 %: 2 seed-episodes fixed, 1 broken" in md
    assert "| 10 – 25 | 2 | 25.0 | 75.0 | 2 | 0 |" in md


def test_compare_refuses_rows_of_different_shapes():
    a, b = _rows()
    b = {k: v[:1] for k, v in b.items()}
    with pytest.raises(ValueError, match=r"\[S, B\] outcomes"):
        D.compare(a, b, {}, max_steps=10)


def test_episode_features_of_a_built_route():
    from types import SimpleNamespace

    # one route 0 -> (3, 4, 0) -> (3, 4, 12): 5 m then 12 m; a padded row after it
    ep = SimpleNamespace(
        reference=np.array([[[0, 0, 0], [3, 4, 0], [3, 4, 12], [9, 9, 9]]], float),
        reference_len=np.array([3]), subgoal_valid=np.array([[True, True, False]]),
        mention_mask=np.array([[0, 1, 1, 1, 0]], bool),
        goal=np.array([[3.0, 4.0, 12.0]]), start_pose=np.array([[0.0, 0.0, 2.0, 0.0]]),
        token_mask=np.array([[1, 1, 1, 1, 1, 1, 0, 0]], bool))
    f = D.episode_features(ep)
    assert f["route_m"].tolist() == [17.0] and f["corners"].tolist() == [2.0]
    assert f["mentions"].tolist() == [3.0] and f["climb_m"].tolist() == [10.0]
    assert f["words"].tolist() == [6.0]


def test_loc_summary_by_hand():
    # 2 seeds x 2 episodes. Stagnant steps 0, 3 / 0, 1 -> 2 of 4 episodes stagnate, 1.0 a
    # step on average; LOC acted 2 steps in s0e1 only -> 1 of 4 episodes, 0.5 steps. The
    # one episode where it acted failed (SR 0); the other three (s0e0, s1e0, s1e1) all
    # succeeded (SR 100).
    m = {"stagnant_steps": np.array([[0, 3], [0, 1]], float),
         "loc_steps": np.array([[0, 2], [0, 0]], float),
         "success": np.array([[1, 0], [1, 1]], float)}
    assert D.loc_summary(m) == {"stagnant_episodes": 50.0, "loc_episodes": 25.0,
                                 "stagnant_steps": 1.0, "loc_steps": 0.5,
                                 "loc_still_steps": None, "sr_loc": 0.0, "sr_no_loc": 100.0}
    # of s0e1's 2 LOC steps, 1 came after Δ actions standing still: 1 / 4 episodes = 0.25
    still = dict(m, loc_still_steps=np.array([[0, 1], [0, 0]], float))
    assert D.loc_summary(still)["loc_still_steps"] == 0.25
    # rows with the counts get a LOC section; rows without (scripted agents) get none
    a, b = _rows()
    z = np.zeros((2, 4))
    res = D.compare(dict(a, stagnant_steps=z, loc_steps=z), dict(b, stagnant_steps=z + 1,
                                                                 loc_steps=z), {}, 10)
    assert res["loc"]["a"]["loc_episodes"] == 0.0 and res["loc"]["a"]["sr_loc"] is None
    assert res["loc"]["b"]["stagnant_episodes"] == 100.0 and res["loc"]["b"]["sr_no_loc"] == 62.5
    md = D.markdown(res, "a", "b", "val_unseen")
    assert "## LOC activity" in md and "| b | 100 | 0 | 1 | 0 | – | – | 62.5 |" in md
    assert D.compare(a, b, {}, 10)["loc"] == {}
    assert "LOC activity" not in D.markdown(D.compare(a, b, {}, 10), "a", "b", "val_unseen")


def test_deadlock_summary_by_hand():
    # 2 seeds x 2 episodes. Longest runs of blocked moves 0, 4 / 3, 1: with DEADLOCK_RUN 3,
    # s0e1 and s1e0 are deadlocked (2 of 4 episodes, 50 %); mean run (0+4+3+1)/4 = 2.0.
    # Of the deadlocked, s0e1 failed and s1e0 succeeded (SR 50); of the others s0e0
    # succeeded and s1e1 failed (SR 50).
    assert D.DEADLOCK_RUN == 3
    m = {"longest_block_run": np.array([[0, 4], [3, 1]], float),
         "deadlocked": np.array([[0, 1], [1, 0]], float),
         "success": np.array([[1, 0], [1, 0]], float)}
    assert D.deadlock_summary(m) == {"deadlocked_episodes": 50.0, "longest_block_run": 2.0,
                                     "sr_deadlocked": 50.0, "sr_not_deadlocked": 50.0}
    # a row never stuck: no deadlocked SR; b stuck in every episode (SR 62.5, _rows)
    a, b = _rows()
    z = np.zeros((2, 4))
    res = D.compare(dict(a, longest_block_run=z, deadlocked=z),
                    dict(b, longest_block_run=z + 5, deadlocked=z + 1), {}, 10)
    assert res["deadlock"]["a"]["sr_deadlocked"] is None
    assert res["deadlock"]["b"] == {"deadlocked_episodes": 100.0, "longest_block_run": 5.0,
                                    "sr_deadlocked": 62.5, "sr_not_deadlocked": None}
    md = D.markdown(res, "a", "b", "val_unseen")
    assert "## Stuck against a wall (3+ blocked moves in a row)" in md
    assert "| b | 100 | 5 | 62.5 | – |" in md and "| a | 0 | 0 | – | 50 |" in md
    assert "Stuck against a wall" not in D.markdown(D.compare(a, b, {}, 10), "a", "b",
                                                    "val_unseen")
