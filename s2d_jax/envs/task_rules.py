"""The harder-task rules of the route sampler (``TaskConfig``; all off by default).

Each rule is a switch of :class:`~s2d_jax.configs.TaskConfig`; off, the sampler in
:mod:`s2d_jax.envs.routes` draws exactly the episodes it drew before the rules existed
(tests/test_task_rules.py checks recorded values). The aerialvln presets turn them on, so
that remembering what was passed matters without making an episode unfair:

* **duplicate landmarks** (``duplicate_landmarks`` = k): each city holds k landmarks that
  repeat another's category and colour (``scene.generate_scene``). Any landmark may then be
  a route landmark, under the *order rule*: route landmark m must be the first landmark of
  its (category, colour) pair that the route reaches after route landmark m − 1 (for m = 0:
  from the start), and it must not have been reached before. "Reaching" a landmark is
  flying through the intersection it stands beside (every landmark stands beside exactly
  one, ``scene.landmark_corner``), the intermediate intersections of the straight hops and
  of the start leg included. When a landmark of the same pair was reached earlier, the
  instruction says "the next <colour> <category>": the words and the views then fix which
  one is meant, given the order of the clauses. ``min_repeats`` asks for at least that
  many "next" references an episode (candidates with fewer are resampled).
* **pass, then turn** (``pass_then_turn``): the route passes a landmark ("pass the X on
  your left") before it turns at a later one ("turn right at the Y").
* **hidden first landmark** (``hide_first_landmark``): the start lies 2–3 blocks behind
  the first sub-goal's intersection (instead of ≤ 1), and the first sub-goal's landmark
  covers fewer than ``perception.min_pixels`` pixels (what the oracle detector and the
  grounding need) in each of the views at yaw₀ + k·90° from the start (k = 0..3 for the
  presets' 90° field of view), rendered with the env's own camera: it is out of view
  whichever way the UAV first looks.

Shapes: S scene objects, G = ``max_subgoals``, P = :func:`num_passes` rows of the sequence
of intersections a route flies through.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from s2d_jax.configs import EnvConfig
from s2d_jax.envs import camera
from s2d_jax.envs import scene as scene_lib
from s2d_jax.envs.types import Scene

DUPLICATE_WEIGHT = 4.0  # a landmark whose pair repeats is drawn this much more often
HIDDEN_START = (2.0, 3.0)  # blocks behind the first sub-goal when hide_first_landmark


def any_rule(cfg: EnvConfig) -> bool:
    """Is any harder-task rule on?"""
    t = cfg.task
    return bool(t.duplicate_landmarks or t.pass_then_turn or t.hide_first_landmark)


def start_blocks(cfg: EnvConfig) -> int:
    """The most whole blocks the start lies behind the first sub-goal's intersection."""
    return int(np.ceil(HIDDEN_START[1])) if cfg.task.hide_first_landmark else 1


def landmark_choice(scene: Scene, cfg: EnvConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Which landmarks a route may use ``[S]`` bool and their draw log-weights ``[S]``.

    Default: landmarks whose pair is unique in the city, equal weights. With duplicate
    landmarks: every landmark (the order rule decides later), a repeated pair weighted
    DUPLICATE_WEIGHT.
    """
    if not cfg.task.duplicate_landmarks:
        return scene_lib.unique_landmark_mask(scene), jnp.zeros(scene.category.shape)
    pairs = scene_lib.same_pair(scene)
    shared = jnp.sum(pairs, 1) > 1
    return jnp.any(pairs, 1), jnp.where(shared, np.log(DUPLICATE_WEIGHT), 0.0)


def num_passes(cfg: EnvConfig) -> int:
    from s2d_jax.envs.routes import ROUTE_SHAPE

    shape = ROUTE_SHAPE[cfg.preset]
    return start_blocks(cfg) + 1 + cfg.task.max_subgoals * max(shape["hop"][1], shape["final"][1])


def passes(nodes, u_in, hop_dir, hop_len, n_sub, start_dist, cfg: EnvConfig):
    """The intersections the route flies through, in order, and where each route landmark
    is reached.

    nodes [G+1, 2] int grid indices of the route landmarks' intersections, u_in[0] [2] the
    start leg's direction, hop_dir [G, 2] / hop_len [G] (blocks) the hop into route landmark
    m + 1, n_sub [] the goal's index, start_dist [] m from the start to nodes[0].
    Returns seq [P, 2] int, seq_ok [P] bool and pos [G+1] int32 (the row of seq at which
    route landmark m is reached).
    """
    k_back = start_blocks(cfg)
    shape_max = (num_passes(cfg) - k_back - 1) // cfg.task.max_subgoals
    ks = np.arange(k_back, 0, -1)  # start leg, farthest intersection first
    start_ij = nodes[0][None] - ks[:, None] * u_in[0][None]
    start_ok = jnp.asarray(ks * cfg.scene.pitch) <= start_dist + 1e-3
    hk = np.arange(1, shape_max + 1)
    hop_ij = nodes[:-1][:, None, :] + hk[None, :, None] * hop_dir[:, None, :]  # [G, h, 2]
    g = hop_len.shape[0]
    active = (jnp.arange(g) + 1) <= n_sub
    hop_ok = (hk[None, :] <= hop_len[:, None]) & active[:, None]
    seq = jnp.concatenate([start_ij, nodes[:1], hop_ij.reshape(-1, 2)])
    seq_ok = jnp.concatenate([start_ok, jnp.ones(1, bool), hop_ok.reshape(-1)])
    pos = [jnp.asarray(k_back, jnp.int32)]
    for m in range(g):  # static G: the row of the hop's last intersection, or stay put
        end = k_back + 1 + m * shape_max + hop_len[m] - 1
        pos.append(jnp.where(hop_len[m] > 0, end, pos[-1]).astype(jnp.int32))
    return seq, seq_ok, jnp.stack(pos)


def order_rule(scene: Scene, lms, n_sub, seq, seq_ok, pos, cfg: EnvConfig):
    """The order rule (module docstring) for route landmarks ``lms`` [G+1].

    Returns ok [] bool (every active route landmark obeys it) and repeat [G+1] bool (a
    landmark of the same pair was reached before the previous route landmark: "the next").
    """
    corner = scene_lib.landmark_corner(scene, cfg.scene)  # [S, 2]
    hit = seq_ok[:, None] & jnp.all(seq[:, None, :] == corner[None, :, :], -1)  # [P, S]
    big = seq.shape[0] + 1
    first = jnp.min(jnp.where(hit, jnp.arange(seq.shape[0])[:, None], big), 0)  # [S]
    pairs = scene_lib.same_pair(scene)
    s_idx = jnp.arange(scene.category.shape[0])

    def one(m, lm):
        prev = jnp.where(m == 0, -1, pos[jnp.maximum(m - 1, 0)])
        other = pairs[lm] & (s_idx != lm)
        fresh = first[lm] == pos[m]
        alone = ~jnp.any(other & (first > prev) & (first <= pos[m]))
        return fresh & alone, jnp.any(other & (first <= prev))

    ok, repeat = jax.vmap(one)(jnp.arange(lms.shape[0]), lms)
    active = jnp.arange(lms.shape[0]) <= n_sub
    return jnp.all(ok | ~active), repeat & active


def pass_before_turn(move, sub_valid, pass_kind: int, turn_kind: int) -> jnp.ndarray:
    """[] bool: some valid sub-goal's move is a pass and a later valid one's a turn.
    move [G] (language.MOVE_KINDS indices), sub_valid [G]."""
    passed = (move == pass_kind) & sub_valid
    before = jnp.cumsum(passed) - passed > 0  # a pass at an earlier sub-goal
    return jnp.any(before & (move == turn_kind) & sub_valid)


def num_views(cfg: EnvConfig) -> int:
    """Views around the start that cover every heading: ceil(360° / fov)."""
    return int(np.ceil(360.0 / cfg.camera.fov_deg - 1e-6))


def hidden_from(scene: Scene, start, yaw0, lm, cfg: EnvConfig) -> jnp.ndarray:
    """[] bool: landmark ``lm`` covers fewer than ``perception.min_pixels`` pixels in each
    of the :func:`num_views` views from ``start`` [3] at yaw0 + k·360°/n (the env's camera,
    no noise; with the presets' 90° field of view the four views at yaw₀ + k·90°)."""
    key = jax.random.PRNGKey(0)  # the noiseless render does not read it
    n = num_views(cfg)

    def pixels(k):
        pose = jnp.append(start, yaw0 + k * (2 * np.pi / n))
        inst = camera.render(scene, pose, cfg.camera, key)[2]
        return jnp.sum(inst == lm)

    counts = jax.vmap(pixels)(jnp.arange(n, dtype=jnp.float32))
    return jnp.all(counts < cfg.perception.min_pixels)
