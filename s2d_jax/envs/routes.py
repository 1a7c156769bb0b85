"""Routes, goals and instructions on the street graph (DESIGN.md §3).

Routes live on the street graph: intersections (i·pitch, j·pitch) are nodes,
street segments edges; streets are free at every altitude, so a route that
moves along street centre lines (vertical legs at intersections) never enters
a box. An episode:

* starts on a street (or at an intersection) behind the first sub-goal's
  intersection, at altitude z₀, yaw a multiple of the preset's turn increment;
* climbs/descends to a cruise altitude z_c (uniform, or z₀ ± ``stated_climb`` or z₀ when
  that is set, so that the opening's "climb" / "descend" says how far), then visits 1..G
  sub-goal intersections, each beside a landmark, by straight hops of whole blocks;
* ends at a landmark beside the last intersection reached: either above it
  (goal_height_above over its top, approached along the street to the
  landmark's axis, then a vertical leg, then straight over it) or beside it in
  the street at z_c.

Landmarks are referenced by colour + category, and only landmarks whose pair is
unique in the scene are used, so colour or category alone never suffices when a
distractor exists. The harder tasks of :mod:`s2d_jax.envs.task_rules` (TaskConfig
switches, off by default) add duplicate pairs under an order rule, a pass before a turn,
and starts from which the first landmark is out of view. Relations (turn direction, side
of a passed landmark) come from the route geometry. Under jit, C candidate routes are
drawn and the first valid one (found, fits R reference rows and N tokens, start farther
than min_start_goal from the goal, expert cost within the step limit) is kept.

Which scene an episode is drawn on is the split's business (:mod:`s2d_jax.envs.splits`);
the sampler here takes the scene as an argument.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax.configs import EnvConfig
from s2d_jax.envs import actions, language, task_rules
from s2d_jax.envs import scene as scene_lib
from s2d_jax.envs.types import Episode, Scene

NUM_CANDIDATES = 8
MAX_ROUNDS = 16  # rounds of NUM_CANDIDATES candidates before an episode is flagged invalid
# With a harder-task rule on (envs/task_rules.py) fewer candidates pass (about 6 % at the
# aerialvln preset's 64x64 camera, most of them rejected by the hidden-first-landmark
# test), so a round draws HARD_CANDIDATES.
HARD_CANDIDATES = 32


def num_candidates(cfg: EnvConfig) -> int:
    """Candidates a round draws: NUM_CANDIDATES, HARD_CANDIDATES with any task rule on."""
    return HARD_CANDIDATES if task_rules.any_rule(cfg) else NUM_CANDIDATES
# Per preset: blocks per hop between sub-goals, blocks of the final hop (0 = the goal
# landmark sits at the last sub-goal's intersection, weighted w_stay against moving on),
# decay of P(#sub-goals), start offset behind the first sub-goal (fractions of a block;
# with probability p_node a whole block, i.e. an intersection) and reference row spacing
# (m). openfly gives ~120 m routes (60 m blocks bound them from below), aerialvln ~450 m.
ROUTE_SHAPE = {
    "openfly": dict(hop=(1, 1), final=(0, 1), w_stay=6.0, decay=0.25, start=(0.2, 0.6),
                    p_node=0.1, spacing=6.0),
    "aerialvln": dict(hop=(1, 3), final=(1, 2), w_stay=1.0, decay=1.0, start=(0.3, 1.0),
                      p_node=0.25, spacing=5.0),
}
_DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], np.int32)
TURN, PASS, ARRIVE = 0, 1, 2  # language.MOVE_KINDS
G_ABOVE, G_CLIMB, G_LOWER, G_BESIDE = 0, 1, 2, 3  # language.GOAL_KINDS


def _gumbel_pick(u, mask, log_w=0.0):
    """Random index among ``mask`` [S] with weights exp(log_w), from uniforms ``u`` [S]
    (Gumbel-max), and whether any exists."""
    score = jnp.where(mask, -jnp.log(-jnp.log(u)) + log_w, -jnp.inf)
    return jnp.argmax(score), jnp.any(mask)


def _hops(u_pick, scene, cfg: EnvConfig, n_sub):
    """First sub-goal landmark and G straight hops; index m = 0..G of the m-th route landmark
    (0..n_sub−1 sub-goals, n_sub the goal). Returns lms, nodes, incoming dirs [G+1],
    hop dirs, hop lengths (blocks) [G] and whether every needed hop was found.
    u_pick [G+2, S] uniforms drive the random choices."""
    sc, shape, g_max = cfg.scene, ROUTE_SHAPE[cfg.preset], cfg.task.max_subgoals
    corner = scene_lib.landmark_corner(scene, sc)  # [S, 2]
    ok, log_w = task_rules.landmark_choice(scene, cfg)  # unique pairs, equal weights by default
    lm0, found = _gumbel_pick(u_pick[0], ok, log_w)
    node = corner[lm0]
    back = node[None, :] - _DIRS  # the start street must exist: node − u₀ on the grid
    d_ok = jnp.all((back >= 0) & (back <= sc.grid), -1)
    if task_rules.start_blocks(cfg) > 1:  # a longer start leg: node − k·u₀ for every k
        far = node[None, :] - task_rules.start_blocks(cfg) * _DIRS
        d_ok &= jnp.all((far >= 0) & (far <= sc.grid), -1)
    u = jnp.asarray(_DIRS)[_gumbel_pick(u_pick[1, :4], d_ok)[0]]
    node_id = lambda ij: ij[..., 0] * (sc.grid + 1) + ij[..., 1]
    visited = jax.nn.one_hot(node_id(node), (sc.grid + 1) ** 2, dtype=bool)
    used = jax.nn.one_hot(lm0, ok.shape[0], dtype=bool)

    def hop(carry, inp):
        node, u, used, visited, found = carry
        m, u_m = inp
        final, active = m + 1 == n_sub, m + 1 <= n_sub
        delta = corner - node[None, :]
        h = jnp.sum(jnp.abs(delta), -1)
        v = jnp.sign(delta)
        lo = jnp.where(final, shape["final"][0], shape["hop"][0])
        hi = jnp.where(final, shape["final"][1], shape["hop"][1])
        cand = ok & ~used & ((delta[:, 0] == 0) | (delta[:, 1] == 0)) & (h >= lo) & (h <= hi)
        fresh = ~jnp.all(v == -u[None], -1) & ~visited[node_id(jnp.maximum(corner, 0))]
        cand &= jnp.where(h > 0, fresh, final)
        pick, any_c = _gumbel_pick(u_m, cand,
                                   jnp.where(h == 0, np.log(shape["w_stay"]), 0.0) + log_w)
        moved = h[pick] > 0
        new_node = jnp.where(active, corner[pick], node)
        new_u = jnp.where(active & moved, v[pick], u)
        carry = (new_node, new_u,
                 used | (jax.nn.one_hot(pick, ok.shape[0], dtype=bool) & active),
                 visited | (jax.nn.one_hot(node_id(new_node), visited.shape[0], dtype=bool)),
                 found & (any_c | ~active))
        return carry, (pick, new_node, new_u, jnp.where(moved, v[pick], 0), h[pick])

    (_, _, _, _, found), (lms, nodes, dirs, hop_dir, hop_len) = jax.lax.scan(
        hop, (node, u, used, visited, found), (jnp.arange(g_max), u_pick[2:]))
    cat = lambda first, rest: jnp.concatenate([first[None], rest])
    return cat(lm0, lms), cat(node, nodes), cat(u, dirs), hop_dir, hop_len, found


def _densify(verts, vvalid, spacing: float, num_rows: int):
    """Resample the polyline of the valid vertices [V, 3] every ≤ spacing m: rows [R, 3]."""
    order = jnp.argsort(~vvalid, stable=True)
    v, nv = verts[order], jnp.sum(vvalid)
    seg = v[1:] - v[:-1]
    length = jnp.linalg.norm(seg, axis=-1)
    live = (jnp.arange(seg.shape[0]) < nv - 1) & (length > 1e-3)
    count = jnp.where(live, jnp.ceil(length / spacing), 0).astype(jnp.int32)
    cum = jnp.cumsum(count)
    r = jnp.arange(num_rows)
    k = jnp.clip(jnp.sum(cum[None, :] < r[:, None], -1), 0, seg.shape[0] - 1)
    start = cum[k] - count[k]
    frac = jnp.clip((r - start) / jnp.maximum(count[k], 1), 0.0, 1.0)
    rows = v[k] + frac[:, None] * seg[k]
    total = 1 + cum[-1]
    last = v[jnp.maximum(nv - 1, 0)]
    rows = jnp.where((r == 0)[:, None], v[0], jnp.where((r < total)[:, None], rows, last))
    return rows, total, live, seg


def start_turn_code(yaw0, first_dir) -> jnp.ndarray:
    """[] int32 :data:`language.START_*` code of the turn from the start heading ``yaw0``
    (radians) to the route's first leg, the street direction ``first_dir`` [2] (integer
    unit vector) from the start toward the first sub-goal: ahead within 45°, left or right
    (counter-clockwise: left) within 45°–135°, around beyond 135°."""
    f = jnp.stack([jnp.cos(yaw0), jnp.sin(yaw0)])
    d = first_dir.astype(jnp.float32)
    rel = jnp.degrees(jnp.arctan2(actions.cross2(f, d), jnp.dot(f, d)))  # (-180, 180]
    a = jnp.abs(rel)
    # 1e-3°: headings are multiples of the turn increment, so |rel| = 45 exactly is "ahead"
    # and 135 exactly "around" whatever the float rounding of cos / sin.
    side = jnp.where(rel > 0, language.START_LEFT, language.START_RIGHT)
    return jnp.where(a <= 45.0 + 1e-3, language.START_AHEAD,
                     jnp.where(a < 135.0 - 1e-3, side, language.START_AROUND)).astype(jnp.int32)


def _expert_cost(live, seg, yaw0, preset: str):
    """Upper estimate of the expert's actions along the route's segments [V−1, 3]."""
    mo = actions.motion(preset)
    lh = jnp.linalg.norm(seg[:, :2], axis=-1)
    horiz = live & (lh > 1e-3)
    heading = jnp.arctan2(seg[:, 1], seg[:, 0])
    k = jnp.arange(seg.shape[0])
    last = jax.lax.cummax(jnp.where(horiz, k, -1))  # latest horizontal segment <= k
    prev_k = jnp.concatenate([jnp.full((1,), -1), last[:-1]])
    prev = jnp.where(prev_k >= 0, heading[jnp.maximum(prev_k, 0)], yaw0)
    turns = jnp.round(jnp.abs(actions.wrap_angle(heading - prev)) / mo["turn"])
    fwd = jnp.ceil(lh / mo["fwd"][0][0]) + 1.0
    vert = jnp.ceil(jnp.abs(seg[:, 2]) / mo["vstep"])
    return 1.0 + jnp.sum(jnp.where(horiz, turns + fwd, 0.0) + jnp.where(live, vert, 0.0))


def _stated_cruise(z0, u, step: float, lo: float, hi: float):
    """Cruise altitude of ``TaskConfig.stated_climb`` = ``step``: z₀ − step, z₀ or z₀ + step
    with equal odds among those inside [lo, hi] (z₀ itself always is), picked by the
    uniform ``u``; the opening clause then says "descend", nothing or "climb"."""
    opts = jnp.asarray([-step, 0.0, step], jnp.float32)
    ok = (z0 + opts >= lo - 1e-4) & (z0 + opts <= hi + 1e-4)
    rank = jnp.floor(u * jnp.sum(ok)).astype(jnp.int32)  # the rank-th allowed option
    pick = jnp.argmax(ok & (jnp.cumsum(ok) - 1 == rank))
    return z0 + opts[pick]


_NU = 8  # scalar uniforms of a candidate (u[0..7]), then 2G+3 phrasing draws, then picks


def num_uniforms(cfg: EnvConfig) -> int:
    g, s = cfg.task.max_subgoals, cfg.scene.num_objects
    return _NU + 2 * g + 3 + (g + 2) * s


def _candidate(u, scene: Scene, cfg: EnvConfig):
    """One candidate episode from uniforms ``u`` [num_uniforms] and whether it is valid.

    (One uniform block per episode instead of many PRNG calls keeps compiles short.)
    """
    t, sc, mo = cfg.task, cfg.scene, actions.motion(cfg.preset)
    g_max, pitch, shape = t.max_subgoals, sc.pitch, ROUTE_SHAPE[cfg.preset]
    n_var = 2 * g_max + 3
    variants = jnp.floor(u[_NU:_NU + n_var] * 65536).astype(jnp.int32)
    u_pick = u[_NU + n_var:].reshape(g_max + 2, sc.num_objects)
    # P(n sub-goals) ∝ decay^(n − min), by inverting the CDF.
    w = shape["decay"] ** np.arange(t.max_subgoals - t.min_subgoals + 1)
    cdf = np.cumsum(w / w.sum())[:-1]
    n_sub = t.min_subgoals + jnp.sum(u[0] > jnp.asarray(cdf, jnp.float32))
    lms, nodes, u_in, hop_dir, hop_len, found = _hops(u_pick, scene, cfg, n_sub)
    node_xy = nodes.astype(jnp.float32) * pitch  # [G+1, 2]
    # Start on the street behind the first sub-goal (a whole block = an intersection).
    lo, hi = shape["start"]
    d = pitch * jnp.where(u[1] < shape["p_node"], 1.0, lo + (hi - lo) * u[2])
    if t.hide_first_landmark:  # 2-3 blocks behind, so that the landmark can be out of view
        lo, hi = task_rules.HIDDEN_START
        d = pitch * (lo + (hi - lo) * u[2])
    start_xy = node_xy[0] - u_in[0].astype(jnp.float32) * d
    z0, zc = t.altitude_min + (t.altitude_max - t.altitude_min) * u[3:5]
    if t.stated_climb > 0:
        zc = _stated_cruise(z0, u[4], t.stated_climb, t.altitude_min, t.altitude_max)
    n_turns = int(round(2 * np.pi / mo["turn"]))
    yaw0 = actions.wrap_angle(jnp.floor(u[5] * n_turns) * mo["turn"])
    # Goal: above the landmark (approach along a street to its axis) or beside it.
    gl, gnode, gu = lms[n_sub], node_xy[n_sub], u_in[n_sub].astype(jnp.float32)
    c = scene.center[gl]
    q = jnp.sign(c[:2] - gnode)
    ahead = jnp.sum(q * gu) > 0  # landmark on the far side along the travel axis
    axis_x = jnp.where(ahead, gu[0] != 0, gu[0] == 0)
    p1 = jnp.where(axis_x, jnp.stack([c[0], gnode[1]]), jnp.stack([gnode[0], c[1]]))
    zg = c[2] + scene.half[gl, 2] + t.goal_height_above
    above_ok = ~scene_lib.segment_blocked(scene, jnp.append(p1, zg), jnp.append(c[:2], zg),
                                          cfg.collision_margin)
    above = above_ok & (u[6] < 0.6)
    goal = jnp.where(above, jnp.append(c[:2], zg), jnp.append(p1, zc))
    # Vertices: start, start at z_c, route nodes, approach point, then the vertical leg and
    # the final leg over the landmark when the goal is above it.
    m_idx = jnp.arange(g_max + 1)
    verts = jnp.concatenate([
        jnp.stack([jnp.append(start_xy, z0), jnp.append(start_xy, zc)]),
        jnp.concatenate([node_xy, jnp.full((g_max + 1, 1), zc)], -1),
        jnp.stack([jnp.append(p1, zc), jnp.append(p1, zg), jnp.append(c[:2], zg)])])
    vvalid = jnp.concatenate([jnp.ones(2, bool), m_idx <= n_sub,
                              jnp.stack([jnp.asarray(True), above, above])])
    ref, ref_len, live, seg = _densify(
        verts, vvalid, ROUTE_SHAPE[cfg.preset]["spacing"], t.max_ref_len)
    cost = _expert_cost(live, seg, yaw0, cfg.preset)
    # Instruction: the move at sub-goal m follows from u_in[m] and the hop direction.
    sub_valid = m_idx[:g_max] < n_sub
    u_m, v_m = u_in[:g_max], hop_dir
    move = jnp.where(hop_len == 0, ARRIVE, jnp.where(jnp.all(u_m == v_m, -1), PASS, TURN))
    side = actions.cross2(u_m.astype(jnp.float32),
                          scene.center[lms[:g_max], :2] - node_xy[:g_max])
    left = jnp.where(move == TURN, actions.cross2(u_m, v_m) > 0, side > 0)
    move_dir = jnp.where(left, language.LEFT, language.RIGHT)
    move_lm = jax.vmap(language.describe)(scene.category[lms[:g_max]], scene.color[lms[:g_max]])
    goal_lm = language.describe(scene.category[gl], scene.color[gl])
    rules_ok = jnp.asarray(True)
    if t.duplicate_landmarks:  # the order rule; "the next <pair>" after a passed twin
        seq, seq_ok, pos = task_rules.passes(nodes, u_in, hop_dir, hop_len, n_sub, d, cfg)
        order_ok, repeat = task_rules.order_rule(scene, lms, n_sub, seq, seq_ok, pos, cfg)
        move_lm = language.with_next(move_lm, repeat[:g_max])
        goal_lm = language.with_next(goal_lm, repeat[n_sub])
        rules_ok &= order_ok & (jnp.sum(repeat) >= t.min_repeats)
    if t.pass_then_turn:
        rules_ok &= task_rules.pass_before_turn(move, m_idx[:g_max] < n_sub, PASS, TURN)
    if t.hide_first_landmark:
        rules_ok &= task_rules.hidden_from(scene, jnp.append(start_xy, z0), yaw0, lms[0], cfg)
    open_kind = jnp.where(zc - z0 > mo["vstep"], 1, jnp.where(z0 - zc > mo["vstep"], 2, 0))
    vertical = jnp.where(zg - zc > mo["vstep"], G_CLIMB,
                         jnp.where(zc - zg > mo["vstep"], G_LOWER, G_ABOVE))
    neutral = u[7] < 0.4
    goal_kind = jnp.where(above, jnp.where(neutral, G_ABOVE, vertical), G_BESIDE)
    start_turn = start_turn_code(yaw0, u_in[0]) if t.stated_heading else None
    args = (open_kind, move, move_dir, move_lm, sub_valid, goal_kind, goal_lm, t.max_tokens,
            start_turn)
    # Drawn phrasings, or all-shortest ones when those do not fit (one batched render).
    both = jnp.stack([variants, jnp.zeros_like(variants)])
    ids, mask, need = jax.vmap(lambda v: language.instruction(v, *args))(both)
    use_short = need[0] > t.max_tokens
    tokens = jnp.where(use_short, ids[1], ids[0])
    token_mask = jnp.where(use_short, mask[1], mask[0])
    need_s = need[1]
    s = scene.category.shape[0]
    mention = jnp.any(jax.nn.one_hot(lms, s, dtype=bool) & (m_idx <= n_sub)[:, None], 0)
    subgoals = jnp.concatenate([node_xy[:g_max], jnp.full((g_max, 1), zc)], -1)
    valid = (found & (ref_len <= t.max_ref_len) & (need_s <= t.max_tokens)
             & (jnp.linalg.norm(goal[:2] - start_xy) > t.min_start_goal)
             & (cost <= cfg.max_steps - 2) & rules_ok)
    episode = Episode(
        scene=scene, start_pose=jnp.append(jnp.append(start_xy, z0), yaw0), goal=goal,
        subgoals=jnp.where(sub_valid[:, None], subgoals, 0.0), subgoal_valid=sub_valid,
        reference=ref, reference_len=jnp.minimum(ref_len, t.max_ref_len).astype(jnp.int32),
        tokens=tokens.astype(jnp.int32), token_mask=token_mask, mention_mask=mention,
        target=gl.astype(jnp.int32))
    return episode, valid


def _draw(key, scene: Scene, env_cfg: EnvConfig):
    """One round: :func:`num_candidates` candidates from ``key``; the first valid one and whether
    any was valid."""
    u = jax.random.uniform(key, (num_candidates(env_cfg), num_uniforms(env_cfg)), minval=1e-6,
                           maxval=1.0 - 1e-6)
    eps, ok = jax.vmap(lambda ui: _candidate(ui, scene, env_cfg))(u)
    pick = jnp.argmax(ok)
    return jax.tree.map(lambda x: x[pick], eps), jnp.any(ok)


def sample_episode_and_valid(key, env_cfg: EnvConfig, scene: Scene):
    """One episode on ``scene`` (pure, jittable, vmappable over keys and scenes) and whether
    its route is valid (bool []).

    Round r draws :func:`num_candidates` candidates from ``fold_in(key, r)`` (round 0 from ``key``
    itself) and keeps the first valid one; rounds repeat, up to MAX_ROUNDS, while none is.
    A route still invalid after that is returned flagged ``False``: the trainer masks such
    an episode out of every loss and ``splits.make_split`` refuses it, so no flagged episode
    is ever trained on or evaluated. (Measured on the default presets: no round-0 draw of
    1,024 episodes of each openfly split and 512 of each aerialvln split was invalid.)
    """
    # The loop body holds the only trace of the candidate sampler (one copy in the program).
    shapes = jax.eval_shape(lambda k, s: _draw(k, s, env_cfg), key, scene)
    empty = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

    def body(carry):
        r, _, _ = carry
        k = jnp.where(r == 0, key, jax.random.fold_in(key, r))
        ep, ok = _draw(k, scene, env_cfg)
        return r + 1, ep, ok

    cond = lambda carry: (~carry[2]) & (carry[0] < MAX_ROUNDS)
    _, ep, ok = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), *empty))
    return ep, ok


def sample_episode(key: jax.Array, env_cfg: EnvConfig, scene: Scene) -> Episode:
    """One episode on ``scene`` (:func:`sample_episode_and_valid` without the flag)."""
    return sample_episode_and_valid(key, env_cfg, scene)[0]


@functools.lru_cache(maxsize=8)  # bounded: each entry holds a compiled program
def _batched(env_cfg: EnvConfig):
    return jax.jit(jax.vmap(lambda scene, key: sample_episode_and_valid(key, env_cfg, scene)))


def sample_episodes(keys, scenes: Scene, env_cfg: EnvConfig):
    """Batched :func:`sample_episode_and_valid` over keys [B] and scenes [B] (cached jit)."""
    return _batched(env_cfg)(scenes, keys)


def instruction_text(episode_tokens, mask=None) -> str:
    """Decoded instruction of one episode's tokens [N]."""
    return language.default_vocabulary().decode(np.asarray(episode_tokens),
                                                None if mask is None else np.asarray(mask))


def route_length(episode: Episode) -> jnp.ndarray:
    """Length (m) of the reference polyline."""
    seg = jnp.linalg.norm(episode.reference[1:] - episode.reference[:-1], axis=-1)
    return jnp.sum(jnp.where(jnp.arange(seg.shape[0]) < episode.reference_len - 1, seg, 0.0))
