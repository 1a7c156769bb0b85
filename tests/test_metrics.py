"""Hand-computed episodes for the OpenFly / AerialVLN metrics."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from s2d_jax.envs import metrics  # noqa: E402


def numpy_dtw(path, ref):
    """Plain O(P·R) DTW with Euclidean cost (the textbook recursion)."""
    p, r = len(path), len(ref)
    d = np.full((p + 1, r + 1), np.inf)
    d[0, 0] = 0.0
    for i in range(1, p + 1):
        for j in range(1, r + 1):
            c = np.linalg.norm(np.asarray(path[i - 1]) - np.asarray(ref[j - 1]))
            d[i, j] = c + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
    return d[p, r]


def pad(rows, total, fill=np.nan):
    out = np.full((total, 3), fill, np.float32)
    out[: len(rows)] = rows
    return out


@pytest.fixture(scope="module")
def batched():
    """One jitted, vmapped evaluator per protocol (compiled once each)."""
    def make(protocol):
        f = lambda p, n, g, r, rl: metrics.episode_metrics(p, n, g, r, rl, protocol=protocol)
        return jax.jit(jax.vmap(f))
    return {"openfly": make("openfly"), "aerialvln": make("aerialvln")}


def run1(batched, protocol, positions, n, goal, ref=None, ref_len=None, total=8):
    ref = np.zeros((1, 3), np.float32) if ref is None else ref
    ref_len = 1 if ref_len is None else ref_len
    ref_p = pad(ref, 6, 0.0)
    out = batched[protocol](jnp.asarray(pad(positions, total))[None], jnp.array([n]),
                            jnp.asarray(goal, jnp.float32)[None], jnp.asarray(ref_p)[None],
                            jnp.array([ref_len]))
    return {k: float(v[0]) for k, v in out.items()}


def test_final_distance_exactly_20(batched):
    # start (0,0,0), one action to (100,0,0); goal (120,0,0) -> NE = 20 exactly.
    pos = [[0, 0, 0], [100, 0, 0]]
    goal = [120, 0, 0]
    of = run1(batched, "openfly", pos, 1, goal)
    av = run1(batched, "aerialvln", pos, 1, goal)
    assert of["ne"] == pytest.approx(20.0) and av["ne"] == pytest.approx(20.0)
    assert of["success"] == 0.0 and of["oracle_success"] == 0.0  # strict < 20
    assert av["success"] == 1.0 and av["oracle_success"] == 1.0  # <= 20
    # aerialvln SPL = 1 * |goal - start| / (1e-3 + 100) = 120 / 100.001
    assert av["spl"] == pytest.approx(120.0 / 100.001, rel=1e-6)
    # clipped: 1 * 120 / max(100, 120) = 1
    assert av["spl_clipped"] == pytest.approx(1.0)
    assert of["spl"] == 0.0 and of["spl_clipped"] == 0.0


def test_oracle_pass_through(batched):
    # path passes (50,5,0): 3-D distance to goal (50,0,0) is 5 < 20, then leaves
    # to (50,60,0): final NE = 60.
    pos = [[0, 0, 0], [50, 5, 0], [50, 60, 0]]
    m = run1(batched, "openfly", pos, 2, [50, 0, 0])
    assert m["ne"] == pytest.approx(60.0)
    assert m["oracle_success"] == 1.0 and m["success"] == 0.0 and m["spl"] == 0.0
    assert m["spl_clipped"] == 0.0


def test_oracle_ignores_start_and_padding(batched):
    # Start within 20 m of the goal is not an oracle hit once an action was taken;
    # padded rows past num_steps (even inside the radius) are ignored.
    pos = [[0, 0, 0], [30, 0, 0], [0, 0, 1]]  # row 2 is padding for n = 1
    m = run1(batched, "openfly", pos, 1, [0, 0, 0])
    assert m["ne"] == pytest.approx(30.0)
    assert m["oracle_success"] == 0.0
    # n = 0: the start is the only visited position -> NE 5, success and oracle 1.
    m0 = run1(batched, "openfly", [[3, 4, 0]], 0, [0, 0, 0])
    assert m0["ne"] == pytest.approx(5.0)
    assert m0["success"] == 1.0 and m0["oracle_success"] == 1.0
    # SPL with no path: 1 * 5 / 1e-3 (no clipping, as OpenFly)
    assert m0["spl"] == pytest.approx(5.0 / 1e-3, rel=1e-5)
    assert m0["spl_clipped"] == pytest.approx(1.0)  # 5 / max(0, 5)


def test_spl_three_steps(batched):
    # steps: (0,0,0)->(3,4,0) len 5; ->(3,4,12) len 12; ->(6,8,12) len 5 => 22.
    # goal (6,8,10): NE = 2 -> success. straight |(6,8,10)| = sqrt(200) = 14.1421.
    # SPL = 14.1421356 / (1e-3 + 22) = 0.6427931
    pos = [[0, 0, 0], [3, 4, 0], [3, 4, 12], [6, 8, 12]]
    m = run1(batched, "openfly", pos, 3, [6, 8, 10])
    assert m["ne"] == pytest.approx(2.0)
    assert m["success"] == 1.0
    assert m["spl"] == pytest.approx(np.sqrt(200.0) / 22.001, rel=1e-6)


def test_spl_above_one_where_clipped_is_one(batched):
    # Straight flight towards goal (100,0,0), stopping at (85,0,0): NE = 15 < 20 -> success.
    # path p = 85, straight line l = 100 (the success radius let it stop 15 m early).
    # OpenFly: SPL = 100 / (1e-3 + 85) = 1.1764567 > 1; clipped: 100 / max(85, 100) = 1.
    m = run1(batched, "openfly", [[0, 0, 0], [85, 0, 0]], 1, [100, 0, 0])
    assert m["success"] == 1.0
    assert m["spl"] == pytest.approx(100.0 / 85.001, rel=1e-6) and m["spl"] > 1.0
    assert m["spl_clipped"] == pytest.approx(1.0)
    # Start at the goal, no action: p = l = 0 -> OpenFly 0 / 1e-3 = 0; clipped S = 1.
    m = run1(batched, "openfly", [[7, 7, 7]], 0, [7, 7, 7])
    assert m["success"] == 1.0 and m["spl"] == 0.0 and m["spl_clipped"] == 1.0


def test_spl_clipped_agrees_when_path_is_longer(batched):
    # The three-step path above: p = 5 + 12 + 5 = 22 > l = sqrt(200) = 14.1421356.
    # clipped = 14.1421356 / max(22, 14.14) = 0.6428243; OpenFly 14.1421356 / 22.001 =
    # 0.6427931: the same up to the 1e-3 in the denominator (relative 1e-3 / 22 = 4.5e-5).
    pos = [[0, 0, 0], [3, 4, 0], [3, 4, 12], [6, 8, 12]]
    for protocol in ("openfly", "aerialvln"):
        m = run1(batched, protocol, pos, 3, [6, 8, 10])
        assert m["success"] == 1.0
        assert m["spl_clipped"] == pytest.approx(np.sqrt(200.0) / 22.0, rel=1e-6)
        assert m["spl"] == pytest.approx(m["spl_clipped"], rel=5e-5)
    # A failed episode: both 0 (pass-through path, final NE 60).
    m = run1(batched, "openfly", [[0, 0, 0], [50, 5, 0], [50, 60, 0]], 2, [50, 0, 0])
    assert m["spl"] == 0.0 and m["spl_clipped"] == 0.0


def test_aerialvln_ne_ignores_z(batched):
    # final (10,0,50), goal (10,15,0): x/y distance 15 (3-D would be 52.2)
    pos = [[0, 0, 0], [10, 0, 50]]
    av = run1(batched, "aerialvln", pos, 1, [10, 15, 0])
    of = run1(batched, "openfly", pos, 1, [10, 15, 0])
    assert av["ne"] == pytest.approx(15.0) and av["success"] == 1.0
    assert of["ne"] == pytest.approx(np.sqrt(15.0**2 + 50.0**2)) and of["success"] == 0.0


def test_ndtw_tiny(batched):
    # path (0,0,0),(0,3,0),(4,3,0); ref (0,0,0),(4,0,0),(4,3,0).
    # costs: row0 [0,4,5]; row1 [3,5,4]; row2 [5,3,0].
    # D row0 [0,4,9]; row1 [3,5,8]; row2 [8,6,5] -> DTW = 5.
    # nDTW = exp(-5 / (3 * 20)) = 0.920044
    path = np.array([[0, 0, 0], [0, 3, 0], [4, 3, 0]], np.float32)
    ref = np.array([[0, 0, 0], [4, 0, 0], [4, 3, 0]], np.float32)
    assert numpy_dtw(path, ref) == pytest.approx(5.0)
    m = run1(batched, "aerialvln", path, 2, [4, 3, 0], ref, 3)
    assert m["ndtw"] == pytest.approx(np.exp(-5.0 / 60.0), rel=1e-6)
    assert m["sdtw"] == pytest.approx(m["ndtw"])  # success (NE 0)
    assert m["success"] == 1.0


def test_dtw_matches_numpy_random():
    rng = np.random.default_rng(0)
    f = jax.jit(jax.vmap(metrics.dtw))
    paths, plens, refs, rlens, want = [], [], [], [], []
    for _ in range(6):
        p, r = int(rng.integers(1, 9)), int(rng.integers(1, 7))
        path = rng.normal(size=(p, 3)).astype(np.float32) * 10
        ref = rng.normal(size=(r, 3)).astype(np.float32) * 10
        want.append(numpy_dtw(path, ref))
        paths.append(pad(path, 9, 1e6))  # huge padding must not leak in
        refs.append(pad(ref, 7, -1e6))
        plens.append(p)
        rlens.append(r)
    got = f(jnp.asarray(np.stack(paths)), jnp.array(plens), jnp.asarray(np.stack(refs)),
            jnp.array(rlens))
    np.testing.assert_allclose(np.asarray(got), np.array(want), rtol=1e-5)


def test_padding_does_not_change_results(batched):
    pos = [[0, 0, 0], [3, 4, 0], [3, 4, 12], [6, 8, 12]]
    ref = [[0, 0, 0], [6, 8, 0], [6, 8, 10]]
    short = run1(batched, "aerialvln", pos, 3, [6, 8, 10], ref, 3, total=4)
    longer = run1(batched, "aerialvln", pos, 3, [6, 8, 10], ref, 3, total=8)
    assert short.keys() == longer.keys()
    for k in short:
        assert short[k] == pytest.approx(longer[k], rel=1e-6), k
    assert short["ndtw"] == pytest.approx(
        np.exp(-numpy_dtw(np.array(pos, float), np.array(ref, float)) / 60.0), rel=1e-5)


def test_vmap_jit_batch_and_aggregate():
    # Two episodes: A succeeds (NE 2, SPL 0.64279), B fails (NE 60, oracle hit).
    pos = np.stack([pad([[0, 0, 0], [3, 4, 0], [3, 4, 12], [6, 8, 12]], 5),
                    pad([[0, 0, 0], [50, 5, 0], [50, 60, 0]], 5)])
    goals = jnp.array([[6, 8, 10], [50, 0, 0]], jnp.float32)
    f = jax.jit(jax.vmap(lambda p, n, g: metrics.episode_metrics(p, n, g)))
    out = f(jnp.asarray(pos), jnp.array([3, 2]), goals)
    assert set(out) == {"ne", "success", "oracle_success", "spl", "spl_clipped"}
    np.testing.assert_allclose(out["ne"], [2.0, 60.0], rtol=1e-6)
    agg = jax.jit(metrics.aggregate)(out)
    assert float(agg["ne"]) == pytest.approx(31.0)  # (2 + 60) / 2
    assert float(agg["sr"]) == pytest.approx(50.0)
    assert float(agg["osr"]) == pytest.approx(100.0)
    assert float(agg["spl"]) == pytest.approx(50.0 * np.sqrt(200.0) / 22.001, rel=1e-5)
    # (0.6428243 + 0) / 2 in percent
    assert float(agg["spl_clipped"]) == pytest.approx(50.0 * np.sqrt(200.0) / 22.0, rel=1e-5)
    s = metrics.summarize(out, mask=np.array([1.0, 0.0]))  # only episode A
    assert s["episodes"] == 1 and s["sr"] == pytest.approx(100.0) and s["ne"] == pytest.approx(2.0)


def test_bad_input():
    with pytest.raises(ValueError, match="protocol"):
        metrics.episode_metrics(jnp.zeros((2, 3)), 1, jnp.zeros(3), protocol="vln-ce")
    with pytest.raises(ValueError, match="reference_len"):
        metrics.episode_metrics(jnp.zeros((2, 3)), 1, jnp.zeros(3), reference=jnp.zeros((2, 3)))
