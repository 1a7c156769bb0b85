"""Which episodes one sweep row changes against another, and what those episodes share.

#23 asks, where a component does not help, to find out why from the episodes it changes.
Two rows of a sweep (say the ladder's ``semantic`` and ``dta``) evaluated on the same split
episodes with the same keys give, per seed and episode, two outcomes. :func:`compare`
counts the episodes a row *fixes* (failed before, succeeds now) and *breaks*, per seed and
by episode features (route length, corners, mentioned landmarks, climb, words), sorts
each row's failures into kinds and, for S2D policies, says how often each row's agent
stagnated and LOC acted (:func:`loc_summary`). Pure numpy over host arrays; the
evaluation that feeds it is ``experiments/sweep_diff.py``.

Shapes: S seeds, B episodes.
"""

from __future__ import annotations

import numpy as np

from s2d_jax.rl.rollout import DEADLOCK_RUN

FEATURES = ("route_m", "corners", "mentions", "climb_m", "words")
# Why an episode failed, from its per-episode metrics (the OpenFly success radius decides
# success and oracle success): it flew within the radius but stopped elsewhere; it used
# every step without stopping; or it stopped away from the goal without passing it.
FAILURES = ("passed goal, stopped elsewhere", "never stopped", "stopped away")


def episode_features(episodes) -> dict[str, np.ndarray]:
    """[B] features of batched episodes (:class:`~s2d_jax.envs.types.Episode`): the
    reference route's length in metres, its corners (valid subgoals), the landmarks the
    instruction mentions, the height between start and goal, and the instruction's words."""
    ref = np.asarray(episodes.reference, np.float64)                   # [B, R, 3]
    n = np.asarray(episodes.reference_len)                             # [B]
    seg = np.linalg.norm(ref[:, 1:] - ref[:, :-1], axis=-1)            # [B, R-1]
    live = np.arange(seg.shape[1])[None] < (n[:, None] - 1)
    return {
        "route_m": (seg * live).sum(1),
        "corners": np.asarray(episodes.subgoal_valid).sum(1).astype(np.float64),
        "mentions": np.asarray(episodes.mention_mask).sum(1).astype(np.float64),
        "climb_m": np.abs(np.asarray(episodes.goal)[:, 2]
                          - np.asarray(episodes.start_pose)[:, 2]).astype(np.float64),
        "words": np.asarray(episodes.token_mask).sum(1).astype(np.float64),
    }


def failure_kinds(success, oracle_success, steps, max_steps: int) -> np.ndarray:
    """Per episode: "success" or one of :data:`FAILURES` (arrays of any one shape)."""
    success, oracle = np.asarray(success) > 0.5, np.asarray(oracle_success) > 0.5
    out = np.full(success.shape, FAILURES[2], dtype=object)
    out[np.asarray(steps) >= max_steps] = FAILURES[1]
    out[oracle] = FAILURES[0]  # passing the goal says more than running out of steps
    out[success] = "success"
    return out


def loc_summary(m: dict) -> dict:
    """How often a row's agent stagnated and LOC acted, from per-episode step counts
    ``m["stagnant_steps"]``, ``m["loc_steps"]`` and ``m["success"]`` (arrays of one shape;
    rl/evaluation.py, ``loc_activity``): the percent of episodes with at least one
    stagnant step and with at least one LOC step, the mean of each count per episode, and
    the SR of the episodes where LOC acted and of the others (None where there are none),
    and, where ``m`` has them, the mean of ``m["loc_still_steps"]``: LOC steps after Δ
    actions without a horizontal move (standing still, not flying a loop)."""
    stag = np.asarray(m["stagnant_steps"], np.float64)
    act = np.asarray(m["loc_steps"], np.float64)
    fired = act > 0
    return {"stagnant_episodes": round(100.0 * float((stag > 0).mean()), 2),
            "loc_episodes": round(100.0 * float(fired.mean()), 2),
            "stagnant_steps": round(float(stag.mean()), 3),
            "loc_steps": round(float(act.mean()), 3),
            # LOC steps after Δ actions without a horizontal move (None if not counted)
            "loc_still_steps": (round(float(np.mean(m["loc_still_steps"])), 3)
                                if "loc_still_steps" in m else None),
            "sr_loc": _sr_where(m["success"], fired), "sr_no_loc": _sr_where(m["success"], ~fired)}


def deadlock_summary(m: dict) -> dict:
    """How often a row's agent was stuck against a wall, from per-episode
    ``m["deadlocked"]``, ``m["longest_block_run"]`` and ``m["success"]`` (rl/rollout.py,
    ``episode_stats``): the percent of episodes with ``DEADLOCK_RUN`` or more blocked moves
    in a row, the mean longest run, and the SR of the deadlocked episodes and of the others
    (None where there are none)."""
    stuck = np.asarray(m["deadlocked"]) > 0.5
    return {"deadlocked_episodes": round(100.0 * float(stuck.mean()), 2),
            "longest_block_run": round(float(np.mean(m["longest_block_run"])), 3),
            "sr_deadlocked": _sr_where(m["success"], stuck),
            "sr_not_deadlocked": _sr_where(m["success"], ~stuck)}


def _sr_where(success, sel: np.ndarray) -> float | None:
    """SR (percent) of the episodes selected by ``sel``, None where there are none."""
    ok = np.asarray(success) > 0.5
    return round(100.0 * float(ok[sel].mean()), 2) if sel.any() else None


def _bins(x: np.ndarray, bins: int) -> list[tuple[float, float, np.ndarray]]:
    """Up to ``bins`` quantile ranges of ``x`` [B] (ties merge them): (lo, hi, mask [B])."""
    edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
    if edges.size == 1:
        return [(float(edges[0]), float(edges[0]), np.ones(x.shape, bool))]
    out = []
    for i in range(edges.size - 1):
        lo, hi = edges[i], edges[i + 1]
        m = (x >= lo) & ((x <= hi) if i == edges.size - 2 else (x < hi))
        out.append((float(lo), float(hi), m))
    return out


def compare(a: dict, b: dict, features: dict, max_steps: int, bins: int = 3,
            top: int = 10) -> dict:
    """Row ``b`` against row ``a`` on the same episodes and keys.

    a, b: per-episode metrics ``{"success", "oracle_success", "steps", "ne"}``, each
    [S, B]; features: [B] arrays (:func:`episode_features`). Returns SR of each (percent,
    over S·B), ``fixed`` / ``broken`` counts (a fails and b succeeds / the reverse) overall
    and per seed, the same by quantile bin of every feature (``by_feature[name]``: a list
    of {lo, hi, episodes, sr_a, sr_b, fixed, broken}), each row's failure kinds, and the
    ``top`` episodes with the largest net change over seeds (index, fixed, broken)."""
    sa, sb = (np.asarray(m["success"]) > 0.5 for m in (a, b))
    if sa.shape != sb.shape or sa.ndim != 2:
        raise ValueError(f"compare: both rows need [S, B] outcomes, got {sa.shape} and "
                         f"{sb.shape}")
    fixed, broken = ~sa & sb, sa & ~sb                                 # [S, B]
    pct = lambda s: round(100.0 * float(s.mean()), 2) if s.size else float("nan")
    by_feature = {}
    for name in FEATURES:
        if name not in features:
            continue
        by_feature[name] = [
            {"lo": round(lo, 2), "hi": round(hi, 2), "episodes": int(m.sum()),
             "sr_a": pct(sa[:, m]), "sr_b": pct(sb[:, m]),
             "fixed": int(fixed[:, m].sum()), "broken": int(broken[:, m].sum())}
            for lo, hi, m in _bins(np.asarray(features[name], np.float64), bins)]
    kinds = {}
    for tag, m in (("a", a), ("b", b)):
        k = failure_kinds(m["success"], m["oracle_success"], m["steps"], max_steps)
        kinds[tag] = {f: int((k == f).sum()) for f in FAILURES}
    loc = {tag: loc_summary(m) for tag, m in (("a", a), ("b", b))
           if "loc_steps" in m and "stagnant_steps" in m}
    stuck = {tag: deadlock_summary(m) for tag, m in (("a", a), ("b", b))
             if "deadlocked" in m and "longest_block_run" in m}
    net = fixed.sum(0) - broken.sum(0)                                 # [B]
    order = np.argsort(-np.abs(net), kind="stable")[:top]
    return {
        "seeds": sa.shape[0], "episodes": sa.shape[1],
        "sr_a": pct(sa), "sr_b": pct(sb),
        "fixed": int(fixed.sum()), "broken": int(broken.sum()),
        "per_seed": [{"sr_a": pct(sa[s]), "sr_b": pct(sb[s]), "fixed": int(fixed[s].sum()),
                      "broken": int(broken[s].sum())} for s in range(sa.shape[0])],
        "by_feature": by_feature, "failures": kinds, "loc": loc, "deadlock": stuck,
        "changed": [{"episode": int(i), "fixed": int(fixed[:, i].sum()),
                     "broken": int(broken[:, i].sum())} for i in order if net[i] != 0],
    }


def markdown(res: dict, name_a: str, name_b: str, split: str) -> str:
    """The comparison as a short report."""
    lines = [f"# `{name_b}` against `{name_a}` on {split}", "",
             f"{res['seeds']} seeds × {res['episodes']} episodes, the same episodes and keys "
             f"for both rows. SR {res['sr_a']:.1f} → {res['sr_b']:.1f} %: {res['fixed']} "
             f"seed-episodes fixed, {res['broken']} broken.", "",
             "| seed | SR a | SR b | fixed | broken |", "|---|---|---|---|---|"]
    lines += [f"| {i} | {p['sr_a']:.1f} | {p['sr_b']:.1f} | {p['fixed']} | {p['broken']} |"
              for i, p in enumerate(res["per_seed"])]
    for name, rows in res["by_feature"].items():
        lines += ["", f"## By {name}", "", "| range | episodes | SR a | SR b | fixed | broken |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {r['lo']:g} – {r['hi']:g} | {r['episodes']} | {r['sr_a']:.1f} | "
                  f"{r['sr_b']:.1f} | {r['fixed']} | {r['broken']} |" for r in rows]
    lines += ["", "## Failures (seed-episodes)", "", f"| kind | {name_a} | {name_b} |",
              "|---|---|---|"]
    lines += [f"| {f} | {res['failures']['a'][f]} | {res['failures']['b'][f]} |"
              for f in FAILURES]
    # (result key, title, (summary field, column header) ...)
    tables = (("loc", "LOC activity", (
                  ("stagnant_episodes", "stagnant episodes %"), ("loc_episodes", "LOC episodes %"),
                  ("stagnant_steps", "stagnant steps / ep."), ("loc_steps", "LOC steps / ep."),
                  ("loc_still_steps", "of them standing still"),
                  ("sr_loc", "SR where LOC acted"), ("sr_no_loc", "SR elsewhere"))),
              ("deadlock", f"Stuck against a wall ({DEADLOCK_RUN}+ blocked moves in a row)", (
                  ("deadlocked_episodes", "deadlocked episodes %"),
                  ("longest_block_run", "longest run / ep."),
                  ("sr_deadlocked", "SR where deadlocked"), ("sr_not_deadlocked", "SR elsewhere"))))
    fmt = lambda v: "–" if v is None else f"{v:g}"
    for key, title, cols in tables:
        if not res.get(key):
            continue
        rows = [(t, n) for t, n in (("a", name_a), ("b", name_b)) if t in res[key]]
        lines += ["", f"## {title} (seed-episodes)", "",
                  "| row | " + " | ".join(h for _, h in cols) + " |",
                  "|" + "---|" * (len(cols) + 1)]
        lines += [f"| {n} | " + " | ".join(fmt(res[key][t][f]) for f, _ in cols) + " |"
                  for t, n in rows]
    if res["changed"]:
        lines += ["", "## Episodes changed most", "", "| episode | fixed | broken | instruction |",
                  "|---|---|---|---|"]
        lines += [f"| {c['episode']} | {c['fixed']} | {c['broken']} | {c.get('text', '')} |"
                  for c in res["changed"]]
    return "\n".join(lines) + "\n"


__all__ = ["FEATURES", "FAILURES", "episode_features", "failure_kinds", "loc_summary",
           "deadlock_summary", "compare", "markdown"]
