"""Tests of crowdsim.orca, the batched numpy ORCA (RVO2-equivalent).

Properties from orca_sim.md section 6, plus an oracle comparison with RVO2 itself (pyrvo 0.4.3 bundles the
RVO2 C++ sources). RVO2 computes in float32 and we in float64, so oracle inputs are pre-rounded to float32.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crowdsim import orca
from crowdsim.orca import Obstacles, solve

KW = dict(dt=0.25, time_horizon=5.0, neighbor_dist=10.0, max_neighbors=10)  # CrowdNav's ORCA settings


def _f32(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _random_scene(rng: np.random.Generator, n: int, spread: float = 2.0) -> dict:
    """Random crowd (many overlaps and infeasible LPs at spread 2), float32-representable."""
    return dict(
        positions=_f32(rng.uniform(-spread, spread, (n, 2))),
        velocities=_f32(rng.uniform(-1, 1, (n, 2))),
        radii=_f32(rng.uniform(0.2, 0.5, n)),
        pref_velocities=_f32(rng.uniform(-1.5, 1.5, (n, 2))),
        max_speeds=_f32(rng.uniform(0.5, 1.5, n)),
    )


def _solve(scene: dict, **kw) -> np.ndarray:
    return solve(
        scene["positions"],
        scene["velocities"],
        scene["radii"],
        scene["pref_velocities"],
        scene["max_speeds"],
        **{**KW, **kw},
    )


def _lines(scene: dict, **kw) -> dict:
    return orca.orca_lines(
        scene["positions"],
        scene["velocities"],
        scene["radii"],
        scene["pref_velocities"],
        scene["max_speeds"],
        **{**KW, **kw},
    )


def _penetration(directions: np.ndarray, points: np.ndarray, v: np.ndarray) -> np.ndarray:
    """det(direction, point - v) per line: > 0 means v violates the line."""
    return directions[..., 0] * (points[..., 1] - v[..., 1]) - directions[..., 1] * (
        points[..., 0] - v[..., 0]
    )


# --------------------------------------------------------------------------------------------------------
# Basic properties
# --------------------------------------------------------------------------------------------------------


def test_speed_bound_and_shapes():
    rng = np.random.default_rng(0)
    for _ in range(50):
        scene = _random_scene(rng, int(rng.integers(1, 9)))
        v = _solve(scene)
        assert v.shape == scene["positions"].shape and v.dtype == np.float64
        assert (np.hypot(v[:, 0], v[:, 1]) <= scene["max_speeds"] + 1e-9).all()


def test_free_agent_gets_clipped_pref_velocity():
    for pref, expect in (((0.3, -0.4), (0.3, -0.4)), ((3.0, 4.0), (0.6, 0.8)), ((0.0, 0.0), (0.0, 0.0))):
        v = solve([[1.0, 2.0]], [[0.5, 0.5]], 0.3, [pref], 1.0, **KW)
        np.testing.assert_allclose(v[0], expect, rtol=0, atol=1e-12)


def test_neighbor_dist_cutoff():
    def run(gap: float) -> np.ndarray:
        pos = [[0.0, 0.0], [gap, 0.0]]
        vel = [[1.0, 0.0], [-1.0, 0.0]]  # closing at 2 m/s: a conflict within tau = 5 s
        return solve(pos, vel, 0.3, [[1.0, 0.0], [-1.0, 0.0]], 1.0, **KW)

    np.testing.assert_array_equal(run(10.5)[0], [1.0, 0.0])  # beyond neighbor_dist = 10: ignored
    np.testing.assert_array_equal(run(10.0)[0], [1.0, 0.0])  # RVO2's test is distSq < neighborDist^2
    assert np.abs(run(9.5)[0] - [1.0, 0.0]).max() > 1e-3


def test_max_neighbors_keeps_nearest():
    # agent 0 with max_neighbors = 1 only reacts to the nearest neighbour (agent 2)
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 2.0]])
    vel = np.array([[0.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
    pref = np.array([[1.0, 1.0], [0.0, 0.0], [0.0, 0.0]]) / np.sqrt(2)
    one = solve(pos, vel, 0.3, pref, 1.0, **{**KW, "max_neighbors": 1})[0]
    only_nearest = solve(pos[[0, 2]], vel[[0, 2]], 0.3, pref[[0, 2]], 1.0, **KW)[0]
    np.testing.assert_array_equal(one, only_nearest)
    assert np.abs(one - solve(pos, vel, 0.3, pref, 1.0, **KW)[0]).max() > 1e-3


def test_feasible_solutions_satisfy_all_lines_and_are_optimal():
    rng = np.random.default_rng(1)
    n_feasible = 0
    disk = rng.uniform(-1, 1, (20000, 2))
    for _ in range(60):
        scene = _random_scene(rng, int(rng.integers(2, 7)), spread=4.0)
        d = _lines(scene)
        n_slots = d.valid.shape[1]
        for row, agent in enumerate(d.rows):
            if d.lp2_fail[row] < n_slots:
                continue
            n_feasible += 1
            v = d.velocities[row]
            pen = _penetration(d.directions[row], d.points[row], v)[d.valid[row]]
            assert (pen <= 1e-9).all()
            # optimality: no sampled feasible velocity is closer to the preferred one
            samples = disk * scene["max_speeds"][agent]
            samples = samples[np.hypot(*samples.T) <= scene["max_speeds"][agent]]
            pen_s = _penetration(d.directions[row][None], d.points[row][None], samples[:, None])[
                :, d.valid[row]
            ]
            ok = samples[(pen_s <= 0).all(1)]
            pref = scene["pref_velocities"][agent]
            if len(ok):
                assert np.hypot(*(v - pref)) <= np.hypot(*(ok - pref).T).min() + 1e-9
    assert n_feasible > 100


def test_reciprocal_safety_of_feasible_pairs():
    """Two agents that both satisfy their lines do not collide within tau (constant velocities)."""
    rng = np.random.default_rng(2)
    pairs = 0
    for _ in range(80):
        scene = _random_scene(rng, int(rng.integers(2, 6)), spread=4.0)
        d = _lines(scene)
        v = d.velocities
        feasible = d.lp2_fail == d.valid.shape[1]
        p, r = scene["positions"], scene["radii"]
        for a in range(len(p)):
            for b in range(a + 1, len(p)):
                big_r = r[a] + r[b]
                if not (feasible[a] and feasible[b]) or np.hypot(*(p[b] - p[a])) <= big_r:
                    continue
                pairs += 1
                dp, dv = p[b] - p[a], v[b] - v[a]
                t = np.clip(-(dp @ dv) / max(dv @ dv, 1e-300), 0.0, KW["time_horizon"])
                assert np.hypot(*(dp + t * dv)) >= big_r - 1e-6
    assert pairs > 100


def test_head_on_pair_swerves_right_symmetrically():
    pos = np.array([[-2.0, 0.0], [2.0, 0.0]])
    vel = np.array([[1.0, 0.0], [-1.0, 0.0]])
    pref = vel.copy()
    v = solve(pos, vel, 0.3, pref, 1.0, **KW)
    np.testing.assert_allclose(v[0] + v[1], 0.0, atol=1e-15)
    assert v[0, 1] < -1e-3 and v[1, 1] > 1e-3  # each to its own right (det == 0 tie-break: right leg)
    # and they pass each other and reach their goals without touching
    goal = -pos
    min_dist = np.inf
    for _ in range(80):
        d = goal - pos
        n = np.hypot(d[:, 0], d[:, 1])[:, None]
        pref = np.where(n > 1, d / np.maximum(n, 1e-12), d)
        vel = solve(pos, vel, 0.3, pref, 1.0, **KW)
        pos = pos + 0.25 * vel
        min_dist = min(min_dist, np.hypot(*(pos[1] - pos[0])))
    assert min_dist >= 0.6 - 1e-9
    np.testing.assert_allclose(pos, goal, atol=1e-3)


def test_overlapping_pair_separates_in_one_step():
    pos = np.array([[0.0, 0.0], [0.5, 0.0]])
    v = solve(pos, np.zeros((2, 2)), 0.3, np.zeros((2, 2)), 1.0, **KW)
    np.testing.assert_allclose(v, [[-0.2, 0.0], [0.2, 0.0]], atol=1e-12)
    new = pos + 0.25 * v
    assert np.hypot(*(new[1] - new[0])) == pytest.approx(0.6, abs=1e-12)


def test_coincident_agents_do_not_produce_nan():
    # RVO2 divides by zero here; we push the pair apart instead.
    v = solve([[1.0, 1.0], [1.0, 1.0]], np.zeros((2, 2)), 0.3, np.zeros((2, 2)), 1.0, **KW)
    assert np.isfinite(v).all()
    np.testing.assert_allclose(v[0], -v[1])
    assert np.hypot(*(v[1] - v[0])) > 0.1
    # v_rel == p_rel / dt exactly (w == 0 in the collision branch)
    v = solve([[0.0, 0.0], [0.25, 0.0]], [[1.0, 0.0], [0.0, 0.0]], 0.3, np.zeros((2, 2)), 1.0, **KW)
    assert np.isfinite(v).all() and v[0, 0] < v[1, 0]


# --------------------------------------------------------------------------------------------------------
# Invariances, determinism, batching
# --------------------------------------------------------------------------------------------------------


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def test_translation_rotation_permutation_invariance_and_determinism():
    rng = np.random.default_rng(3)
    for _ in range(40):
        scene = _random_scene(rng, int(rng.integers(2, 8)))
        base = _solve(scene)
        np.testing.assert_array_equal(base, _solve(scene))  # deterministic
        shifted = dict(scene, positions=scene["positions"] + rng.uniform(-50, 50, 2))
        np.testing.assert_allclose(_solve(shifted), base, atol=1e-6)
        rot = _rot(rng.uniform(0, 2 * np.pi))
        rotated = dict(
            scene,
            positions=scene["positions"] @ rot.T,
            velocities=scene["velocities"] @ rot.T,
            pref_velocities=scene["pref_velocities"] @ rot.T,
        )
        np.testing.assert_allclose(_solve(rotated), base @ rot.T, atol=1e-6)
        perm = rng.permutation(len(base))
        permuted = {k: v[perm] for k, v in scene.items()}
        np.testing.assert_array_equal(_solve(permuted), base[perm])


def _square(cx: float, cy: float, h: float) -> np.ndarray:
    return np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])


def test_batch_equals_per_environment_calls_bit_identical():
    rng = np.random.default_rng(4)
    obstacles = Obstacles([_square(0.0, 3.0, 0.5), np.array([[-3.0, -2.0], [3.0, -2.5]])])
    b, n = 12, 7
    scenes = [_random_scene(rng, n, spread=3.0) for _ in range(b)]
    stacked = {k: np.stack([s[k] for s in scenes]) for k in scenes[0]}
    mask = rng.random((b, n)) < 0.8
    visible = rng.random((b, n)) < 0.9
    update = rng.random((b, n)) < 0.7
    for obs in (None, obstacles):
        for max_nb in (2, 10):
            kw = dict(obstacles=obs, max_neighbors=max_nb, time_horizon_obst=2.0)
            batched = _solve(stacked, mask=mask, visible=visible, update=update, **kw)
            for i in range(b):
                one = _solve(
                    {k: v[i : i + 1] for k, v in stacked.items()},
                    mask=mask[i : i + 1],
                    visible=visible[i : i + 1],
                    update=update[i : i + 1],
                    **kw,
                )
                np.testing.assert_array_equal(batched[i], one[0])
                # unbatched input gives the same rows
                np.testing.assert_array_equal(
                    _solve(scenes[i], mask=mask[i], visible=visible[i], update=update[i], **kw), one[0]
                )


def test_threaded_batches_equal_the_serial_loop_bit_for_bit():
    from crowdsim.orca.agent import PARALLEL_MIN_AGENTS, new_velocities
    from crowdsim.orca.solver import _prepare

    rng = np.random.default_rng(5)
    obstacles = Obstacles([_square(0.0, 3.0, 0.5), np.array([[-3.0, -2.0], [3.0, -2.5]])])
    n = 6
    b = PARALLEL_MIN_AGENTS // n + 3  # above the threshold, not a multiple of the block counts
    scenes = [_random_scene(rng, n, spread=3.0) for _ in range(b)]
    stacked = {k: np.stack([s[k] for s in scenes]) for k in scenes[0]}
    mask = rng.random((b, n)) < 0.8
    for obs in (None, obstacles):
        kw = {**KW, "time_horizon_obst": 2.0}
        p = _prepare(stacked["positions"], stacked["velocities"], stacked["radii"], stacked["pref_velocities"],
                     stacked["max_speeds"], kw["dt"], kw["time_horizon"], kw["neighbor_dist"], kw["max_neighbors"],
                     mask, obs, kw["time_horizon_obst"], None, None)  # fmt: skip
        results = []
        for threads in (1, 2, 3, 7):  # more blocks than numba has threads still run, on fewer threads
            out = np.full_like(p.pos, np.nan)
            new_velocities(p.pos, p.vel, p.pref, p.rad, p.vmax, p.present, p.seen, p.update, p.obstacles,
                           p.params, p.k_max, out, threads)  # fmt: skip
            results.append(out)
        assert np.isfinite(results[0]).all()
        np.testing.assert_array_equal(results[0], _solve(stacked, mask=mask, obstacles=obs, **kw))
        for threaded in results[1:]:
            np.testing.assert_array_equal(results[0], threaded)
        # every batch above the threshold runs the parallel kernel (one thread too): the plain loop, one
        # environment per call, gives the same bits
        plain = np.full_like(p.pos, np.nan)
        for e in range(b):
            rows = slice(e, e + 1)
            new_velocities(p.pos[rows], p.vel[rows], p.pref[rows], p.rad[rows], p.vmax[rows], p.present[rows],
                           p.seen[rows], p.update[rows], p.obstacles, p.params, p.k_max, plain[rows], 1)  # fmt: skip
        np.testing.assert_array_equal(results[0], plain)


# --------------------------------------------------------------------------------------------------------
# mask / visible / update
# --------------------------------------------------------------------------------------------------------


def test_mask_absent_agents_are_ignored_and_zero():
    rng = np.random.default_rng(5)
    scene = _random_scene(rng, 6)
    mask = np.array([True, False, True, True, False, True])
    nan_scene = {k: v.copy() for k, v in scene.items()}
    for k in nan_scene:
        nan_scene[k][~mask] = np.nan  # absent agents may hold anything
    got = _solve(nan_scene, mask=mask)
    np.testing.assert_array_equal(got[~mask], 0.0)
    reduced = _solve({k: v[mask] for k, v in scene.items()})
    np.testing.assert_array_equal(got[mask], reduced)


def test_invisible_agent_is_ignored_by_others_but_avoids_them():
    rng = np.random.default_rng(6)
    for _ in range(20):
        scene = _random_scene(rng, 5)
        visible = np.array([False, True, True, True, True])
        got = _solve(scene, visible=visible)
        without_0 = _solve({k: v[1:] for k, v in scene.items()})
        np.testing.assert_array_equal(got[1:], without_0)
        np.testing.assert_array_equal(got[0], _solve(scene)[0])  # agent 0 still sees everyone


def test_update_subset():
    rng = np.random.default_rng(7)
    scene = _random_scene(rng, 6)
    full = _solve(scene)
    update = np.array([True, False, False, True, False, False])
    got = _solve(scene, update=update)
    np.testing.assert_array_equal(got[update], full[update])
    np.testing.assert_array_equal(got[~update], scene["velocities"][~update])
    # each agent alone (per-neighbour lines) == all at once (lines computed once per pair): bit-identical
    for i in range(6):
        one = np.zeros(6, dtype=bool)
        one[i] = True
        np.testing.assert_array_equal(_solve(scene, update=one)[i], full[i])
    # update of an absent agent: still absent (0)
    mask = np.array([False, True, True, True, True, True])
    got = _solve(scene, mask=mask, update=np.ones(6, bool))
    np.testing.assert_array_equal(got[0], 0.0)


def test_decentralised_equals_centralised():
    """Agent i's velocity ignores the others' preferred velocities and max speeds (CrowdNav's one-step sims)."""
    rng = np.random.default_rng(8)
    scene = _random_scene(rng, 6)
    full = _solve(scene)
    for i in range(6):
        other = dict(scene, pref_velocities=np.zeros((6, 2)), max_speeds=np.full(6, 7.0))
        other["pref_velocities"][i] = scene["pref_velocities"][i]
        other["max_speeds"][i] = scene["max_speeds"][i]
        np.testing.assert_array_equal(_solve(other)[i], full[i])


# --------------------------------------------------------------------------------------------------------
# Robustness: no NaN ever
# --------------------------------------------------------------------------------------------------------

_LATTICE = st.sampled_from([0.0, 0.3, -0.3, 0.6, 1.0, -1.0, 0.25])


@st.composite
def _degenerate_scene(draw):
    n = draw(st.integers(1, 6))
    coord = st.one_of(_LATTICE, st.floats(-3, 3, allow_nan=False))
    pair = st.tuples(coord, coord)
    return dict(
        positions=np.array(draw(st.lists(pair, min_size=n, max_size=n)), dtype=float),
        velocities=np.array(draw(st.lists(pair, min_size=n, max_size=n)), dtype=float),
        radii=np.array(draw(st.lists(st.sampled_from([0.0, 0.3, 0.5]), min_size=n, max_size=n))),
        pref_velocities=np.array(draw(st.lists(pair, min_size=n, max_size=n)), dtype=float),
        max_speeds=np.array(draw(st.lists(st.sampled_from([0.0, 0.5, 1.0, 2.0]), min_size=n, max_size=n))),
        dt=draw(st.sampled_from([0.1, 0.25, 1.0])),
        time_horizon=draw(st.sampled_from([0.5, 1.0, 5.0])),
        obstacles=draw(st.booleans()),
    )


_DEGENERATE_OBSTACLES = Obstacles(
    [
        np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),  # vertices on the lattice
        np.array([[-1.0, -1.0], [0.3, -1.0]]),  # a segment
        np.array([[-3.0, 0.0], [-1.0, 0.0], [-1.0, 0.6], [-2.0, 0.3], [-3.0, 0.6]]),  # non-convex
    ]
)


@settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(_degenerate_scene())
def test_no_nan_on_degenerate_scenes(scene):
    with np.errstate(divide="raise", invalid="raise"):  # not even a warning
        v = solve(
            scene["positions"],
            scene["velocities"],
            scene["radii"],
            scene["pref_velocities"],
            scene["max_speeds"],
            dt=scene["dt"],
            time_horizon=scene["time_horizon"],
            neighbor_dist=10.0,
            max_neighbors=10,
            obstacles=_DEGENERATE_OBSTACLES if scene["obstacles"] else None,
            time_horizon_obst=1.0,
        )
    assert np.isfinite(v).all()
    assert (np.hypot(v[:, 0], v[:, 1]) <= scene["max_speeds"] + 1e-9).all()


@settings(max_examples=60, deadline=None, database=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 40))
def test_no_nan_on_random_batches(seed, n):
    rng = np.random.default_rng(seed)
    b = 3
    pos = rng.normal(0, rng.choice([0.3, 3.0, 30.0]), (b, n, 2))
    vel = rng.normal(0, 1, (b, n, 2)) * (rng.random((b, n, 1)) < 0.7)
    pref = rng.normal(0, 1, (b, n, 2)) * (rng.random((b, n, 1)) < 0.8)
    with np.errstate(divide="raise", invalid="raise"):
        v = solve(
            pos,
            vel,
            rng.uniform(0, 0.5, (b, n)),
            pref,
            rng.uniform(0, 2, (b, n)),
            dt=0.25,
            time_horizon=rng.uniform(0.5, 8),
            neighbor_dist=rng.uniform(0, 10),
            max_neighbors=int(rng.integers(0, 12)),
            mask=rng.random((b, n)) < 0.9,
            obstacles=_DEGENERATE_OBSTACLES,
        )
    assert np.isfinite(v).all()


# --------------------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------------------


def test_input_validation():
    pos = np.array([[[0.0, 0.0], [1.0, 0.0]]])

    def call(**kw):
        args = dict(
            positions=pos, velocities=np.zeros((1, 2, 2)), radii=0.3, pref_velocities=np.zeros((1, 2, 2))
        )
        args["max_speeds"] = 1.0
        opts = dict(KW)
        for k, v in kw.items():
            (args if k in args else opts)[k] = v
        return solve(*args.values(), **opts)

    call()
    cases = [
        (dict(positions=np.zeros((2, 3))), "positions"),
        (dict(velocities=np.zeros((1, 3, 2))), "velocities"),
        (dict(pref_velocities=np.zeros((1, 2))), "pref_velocities"),
        (dict(radii=np.ones(3)), "radii"),
        (dict(radii=-0.1), "radii"),
        (dict(max_speeds=np.array([[1.0, np.nan]])), "max_speeds"),
        (dict(positions=np.array([[[0.0, np.inf], [1.0, 1.0]]])), "positions"),
        (dict(velocities=np.array([[[np.nan, 0.0], [0.0, 0.0]]])), "velocities"),
        (dict(dt=0.0), "dt"),
        (dict(dt=float("nan")), "dt"),
        (dict(time_horizon=-1.0), "time_horizon"),
        (dict(time_horizon_obst=0.0), "time_horizon_obst"),
        (dict(neighbor_dist=-1.0), "neighbor_dist"),
        (dict(max_neighbors=-1), "max_neighbors"),
        (dict(max_neighbors=2.5), "max_neighbors"),
        (dict(mask=np.ones(3, bool)), "mask"),
    ]
    for kw, name in cases:
        with pytest.raises(ValueError, match=name):
            call(**kw)
    with pytest.raises(TypeError, match="Obstacles"):
        call(obstacles=[np.zeros((2, 2))])
    # non-finite values of absent agents are fine
    call(mask=np.array([[True, False]]), max_speeds=np.array([[1.0, np.nan]]))


def test_obstacles_validation_and_api():
    with pytest.raises(ValueError, match="at least 2"):
        Obstacles([np.zeros((1, 2))])
    with pytest.raises(ValueError, match="shape"):
        Obstacles([np.zeros((3, 3))])
    with pytest.raises(ValueError, match="non-finite"):
        Obstacles([np.array([[0.0, 0.0], [np.nan, 1.0]])])
    with pytest.raises(ValueError, match="zero-length"):
        Obstacles([np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]])])
    with pytest.raises(ValueError, match="segments"):
        Obstacles.from_segments(np.zeros((3, 3)))
    empty = Obstacles.empty()
    assert len(empty) == 0 and empty.edges.shape == (0, 2, 2)
    rng = np.random.default_rng(9)
    scene = _random_scene(rng, 4)
    np.testing.assert_array_equal(_solve(scene, obstacles=empty), _solve(scene))
    segs = Obstacles.from_segments([[[0, 0], [1, 0]], [[2, 2], [2, 3]]])
    assert len(segs) == 2 and segs.edges.shape == (2, 2, 2) and segs.num_vertices == 4
    box = Obstacles([_square(0, 0, 1)])
    assert len(box) == 4
    np.testing.assert_array_equal(box.edges[0], [[-1, -1], [1, -1]])
    assert "Obstacles(" in repr(box)


def test_crowdsim_orca_does_not_import_torch():
    code = "import sys, crowdsim.orca; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------------------------------------
# Multi-step behaviour
# --------------------------------------------------------------------------------------------------------


def _circle_run(n: int, noise: float, seed: int, steps: int) -> tuple[float, np.ndarray]:
    rng = np.random.default_rng(seed)
    ang = 2 * np.pi * np.arange(n) / n
    pos = 4 * np.stack([np.cos(ang), np.sin(ang)], -1) + rng.uniform(-noise, noise, (n, 2))
    goal = -pos
    vel = np.zeros((n, 2))
    min_dist = np.inf
    for _ in range(steps):
        d = goal - pos
        dist = np.hypot(d[:, 0], d[:, 1])[:, None]
        pref = np.where(dist > 1, d / np.maximum(dist, 1e-12), d)
        vel = solve(pos, vel, 0.3, pref, 1.0, **KW)
        pos = pos + 0.25 * vel
        gaps = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1)) + 1e9 * np.eye(n)
        min_dist = min(min_dist, gaps.min())
    return min_dist, np.hypot(*(goal - pos).T)


def test_symmetric_circle_deadlock_is_known_behaviour():
    """Exactly symmetric circle swaps (N >= 3) converge to a touching ring and stop (as RVO2 does):
    never a collision, but nobody reaches the goal. CrowdNav's start noise breaks the symmetry."""
    min_dist, to_goal = _circle_run(6, 0.0, 0, 400)  # 100 s
    assert min_dist >= 0.6 - 1e-6
    assert (to_goal > 4.0).all()
    for seed in range(3):
        min_dist, to_goal = _circle_run(6, 0.5, seed, 60)  # 15 s
        assert min_dist >= 0.6 - 1e-6
        assert (to_goal < 0.05).all()  # pref = goal vector inside 1 m: an exponential approach


def test_agent_pushed_at_wall_never_penetrates():
    walls = {
        "segment": Obstacles.from_segments([[[2.0, -5.0], [2.0, 5.0]]]),
        "box": Obstacles([np.array([[2.0, -5.0], [3.0, -5.0], [3.0, 5.0], [2.0, 5.0]])]),
    }
    for name, wall in walls.items():
        for pref in ((1.0, 0.0), (0.9, 0.3), (1.0, -0.05)):
            pos, vel = np.array([[0.0, 0.0]]), np.zeros((1, 2))
            max_x = -np.inf
            for _ in range(60):
                vel = solve(pos, vel, 0.3, [pref], 1.0, obstacles=wall, **KW)
                pos = pos + 0.25 * vel
                max_x = max(max_x, pos[0, 0])
            assert max_x <= 2.0 - 0.3 + 1e-9, name
            assert max_x > 1.5  # it did get pushed close to the wall


# --------------------------------------------------------------------------------------------------------
# Oracle: RVO2 itself (pyrvo)
# --------------------------------------------------------------------------------------------------------


def _rvo2(scene: dict, dt: float, tau: float, nd: float, mn: int, tau_obst: float, polygons=()):
    """One pyrvo doStep: (new velocities (N, 2), ORCA lines per agent [(K, 4) dir_x, dir_y, pt_x, pt_y])."""
    pyrvo = pytest.importorskip("pyrvo")
    sim = pyrvo.RVOSimulator(dt, nd, mn, tau, tau_obst, 0.3, 1.0)
    for i in range(len(scene["positions"])):
        sim.add_agent(
            tuple(map(float, scene["positions"][i])),
            nd,
            mn,
            tau,
            tau_obst,
            float(scene["radii"][i]),
            float(scene["max_speeds"][i]),
            tuple(map(float, scene["velocities"][i])),
        )
        sim.set_agent_pref_velocity(i, tuple(map(float, scene["pref_velocities"][i])))
    for poly in polygons:
        sim.add_obstacle([tuple(map(float, v)) for v in poly])
    if len(polygons):
        sim.process_obstacles()
    sim.do_step()
    n = len(scene["positions"])
    vel = np.array([sim.get_agent_velocity(i).to_tuple() for i in range(n)]).reshape(n, 2)
    lines = [
        np.array(
            [
                [*d, *p]
                for d, p in (sim.get_agent_orca_line(i, k) for k in range(sim.get_agent_num_orca_lines(i)))
            ]
        ).reshape(-1, 4)
        for i in range(n)
    ]
    return vel, lines, sim


def _reference_lp(lines: np.ndarray, n_obst: int, radius: float, pref: np.ndarray) -> np.ndarray:
    """Straight sequential float64 transliteration of RVO2's linearProgram1/2/3 (for diagnosing)."""
    eps = orca.RVO_EPSILON

    def det(a, b):
        return a[0] * b[1] - a[1] * b[0]

    def lp1(ls, no, opt, direction):
        d, p = ls[no]
        dot = p @ d
        disc = dot * dot + radius * radius - p @ p
        if disc < 0:
            return None
        t_l, t_r = -dot - np.sqrt(disc), -dot + np.sqrt(disc)
        for dj, pj in ls[:no]:
            den, num = det(d, dj), det(dj, p - pj)
            if abs(den) <= eps:
                if num < 0:
                    return None
                continue
            if den >= 0:
                t_r = min(t_r, num / den)
            else:
                t_l = max(t_l, num / den)
            if t_l > t_r:
                return None
        if direction:
            return p + (t_r if opt @ d > 0 else t_l) * d
        return p + min(max(d @ (opt - p), t_l), t_r) * d

    def lp2(ls, opt, direction):
        if direction:
            res = opt * radius
        elif opt @ opt > radius * radius:
            res = opt / np.sqrt(opt @ opt) * radius
        else:
            res = opt.copy()
        for i, (d, p) in enumerate(ls):
            if det(d, p - res) > 0:
                new = lp1(ls, i, opt, direction)
                if new is None:
                    return i, res
                res = new
        return len(ls), res

    ls = [(row[:2].copy(), row[2:].copy()) for row in lines]
    fail, res = lp2(ls, pref, False)
    if fail < len(ls):
        dist = 0.0
        for i in range(fail, len(ls)):
            di, pi = ls[i]
            if det(di, pi - res) > dist:
                proj = ls[:n_obst]
                for dj, pj in ls[n_obst:i]:
                    dd = det(di, dj)
                    if abs(dd) <= eps:
                        if di @ dj > 0:
                            continue
                        point = 0.5 * (pi + pj)
                    else:
                        point = pi + det(dj, pi - pj) / dd * di
                    u = dj - di
                    proj = [*proj, (u / np.sqrt(u @ u), point)]
                f, new = lp2(proj, np.array([-di[1], di[0]]), True)
                if f == len(proj):
                    res = new
                dist = det(di, pi - res)
    return res


def _compare_with_rvo2(scene, d, rvo_vel, rvo_lines, stats, line_tol=1e-4):
    """Our ORCA lines must equal RVO2's (to float32 rounding), and our velocities RVO2's to 1e-4.

    The exception: RVO2's LP (mostly LP3) is discontinuous in rounding, so a few solves land elsewhere in
    float32 than in float64. Those are accepted only when RVO2's own LP, transliterated sequentially in
    float64, gives our answer on our lines and differs by > 1e-4 from RVO2's float32 answer (on RVO2's lines
    or ours): i.e. the result is not determined to 1e-4 by float32 arithmetic. They are counted."""
    n_slots = d.valid.shape[1]
    for row, i in enumerate(d.rows):
        ours_lines = np.concatenate([d.directions[row], d.points[row]], 1)[d.valid[row]]
        assert ours_lines.shape == rvo_lines[i].shape, (
            f"agent {i}: {len(ours_lines)} vs {len(rvo_lines[i])} lines"
        )
        if len(ours_lines):
            assert np.abs(ours_lines - rvo_lines[i]).max() <= line_tol
        stats["solves"] += 1
        stats["lp3"] += int(d.lp2_fail[row] < n_slots)
        err = np.abs(d.velocities[row] - rvo_vel[i]).max()
        if err <= 1e-4:
            stats["max_err"] = max(stats["max_err"], err)
            continue
        n_obst = int(d.valid[row][: d.n_obst].sum())
        radius, pref = scene["max_speeds"][i], scene["pref_velocities"][i]
        ref_ours = _reference_lp(ours_lines, n_obst, radius, pref)
        ref_rvo = _reference_lp(rvo_lines[i], n_obst, radius, pref)
        assert np.abs(ref_ours - d.velocities[row]).max() <= 1e-6, f"agent {i}: |dv| = {err:.2e}"
        assert max(np.abs(ref_ours - ref_rvo).max(), np.abs(ref_rvo - rvo_vel[i]).max()) > 1e-4
        stats["precision_cases"] += 1


def test_agrees_with_rvo2_on_random_crowds():
    pytest.importorskip("pyrvo")
    rng = np.random.default_rng(10)
    stats = dict(solves=0, lp3=0, precision_cases=0, max_err=0.0, overlaps=0)
    for _ in range(400):
        n = int(rng.integers(2, 9))
        scene = _random_scene(rng, n)
        tau = float(_f32(rng.uniform(1, 6)))
        nd = float(_f32(rng.uniform(1, 5))) if rng.random() < 0.3 else 10.0
        mn = int(rng.integers(1, 10))
        p, r = scene["positions"], scene["radii"]
        gaps = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1))
        stats["overlaps"] += int(((gaps < r[:, None] + r[None]) & ~np.eye(n, dtype=bool)).sum() // 2)
        rvo_vel, rvo_lines, _ = _rvo2(scene, 0.25, tau, nd, mn, tau)
        d = _lines(scene, time_horizon=tau, neighbor_dist=nd, max_neighbors=mn)
        _compare_with_rvo2(scene, d, rvo_vel, rvo_lines, stats)
    assert stats["lp3"] >= 300 and stats["overlaps"] >= 300
    assert stats["max_err"] <= 1e-4
    # float32-ill-conditioned solves are rare (0.14 % of 15k solves in a 3000-scene run, all in LP3)
    assert stats["precision_cases"] <= 0.01 * stats["solves"]


_SQUARE = _square(2.0, 0.0, 1.0)
_TRIANGLE = np.array([[-3.0, 2.0], [-1.0, 2.5], [-2.0, 4.0]])
_CONCAVE = np.array([[-1.0, -4.0], [1.0, -4.0], [1.0, -3.0], [0.0, -3.5], [-1.0, -3.0]])
# two long segments whose supporting lines cut the square and each other: RVO2's kd-tree splits edges
_SPLITTERS = [np.array([[0.0, -3.0], [0.5, 3.0]]), np.array([[-2.0, 0.2], [5.0, 0.3]])]
_POLYGONS = [_SQUARE, _TRIANGLE, _CONCAVE, *_SPLITTERS]


def test_obstacle_structure_matches_rvo2_including_splits():
    pyrvo = pytest.importorskip("pyrvo")
    for polygons in ([_SQUARE], [_SQUARE, _TRIANGLE], _SPLITTERS, _POLYGONS):
        ours = Obstacles(polygons)
        sim = pyrvo.RVOSimulator(0.25, 10, 10, 5, 5, 0.3, 1.0)
        for poly in polygons:
            sim.add_obstacle([tuple(map(float, v)) for v in poly])
        sim.process_obstacles()
        n = sim.get_num_obstacle_vertices()
        assert ours.num_vertices == n
        vertices = np.array([sim.get_obstacle_vertex(i).to_tuple() for i in range(n)])
        np.testing.assert_allclose(ours.vertices, vertices, atol=1e-6)
        np.testing.assert_array_equal(ours.next_vertex, [sim.get_next_obstacle_vertex(i) for i in range(n)])
        np.testing.assert_array_equal(ours.prev_vertex, [sim.get_prev_obstacle_vertex(i) for i in range(n)])
    assert Obstacles(_POLYGONS).num_vertices > sum(len(p) for p in _POLYGONS)  # splits happened
    assert len(Obstacles(_POLYGONS)) == 4 + 3 + 5 + 1 + 1  # input edges only


def _outside(point: np.ndarray) -> bool:
    for poly in (_SQUARE, _TRIANGLE, _CONCAVE):
        lo, hi = poly.min(0) - 0.4, poly.max(0) + 0.4
        if (point > lo).all() and (point < hi).all():
            return False
    return True


def test_agrees_with_rvo2_with_obstacles():
    pytest.importorskip("pyrvo")
    obstacles = Obstacles(_POLYGONS)
    rng = np.random.default_rng(11)
    stats = dict(solves=0, lp3=0, precision_cases=0, max_err=0.0)
    n_obst_lines = 0
    for _ in range(300):
        n = int(rng.integers(1, 7))
        pts = []
        while len(pts) < n:
            q = rng.uniform(-5, 5, 2)
            if _outside(q) or rng.random() < 0.1:  # a few start inside or touching obstacles
                pts.append(q)
        scene = _random_scene(rng, n)
        scene["positions"] = _f32(pts)
        tau, tau_obst = float(_f32(rng.uniform(1, 6))), float(_f32(rng.uniform(0.5, 3)))
        rvo_vel, rvo_lines, _ = _rvo2(scene, 0.25, tau, 10.0, 10, tau_obst, _POLYGONS)
        d = _lines(scene, time_horizon=tau, obstacles=obstacles, time_horizon_obst=tau_obst)
        n_obst_lines += int(d.valid[:, : d.n_obst].sum())
        _compare_with_rvo2(scene, d, rvo_vel, rvo_lines, stats)
    assert n_obst_lines > 800 and stats["lp3"] > 20
    assert stats["max_err"] <= 1e-4
    assert stats["precision_cases"] <= 0.01 * stats["solves"]


def test_agrees_with_rvo2_at_obstacle_corners_and_segment_ends():
    """Equidistant edges at a corner (RVO2's tree order decides which line comes first and which edge is
    'already covered') and the end-on segment case s == 1 (snape/RVO2 5709883)."""
    pytest.importorskip("pyrvo")
    polygons = [
        _SQUARE,
        np.array([[-2.0, 0.25], [5.0, 0.25]]),
        np.array([[-3.0, -3.0], [-1.0, -3.0], [-1.0, -2.0]]),
    ]
    obstacles = Obstacles(polygons)
    rng = np.random.default_rng(12)
    stats = dict(solves=0, lp3=0, precision_cases=0, max_err=0.0)
    corners = [(3, 1), (1, 1), (1, -1), (3, -1), (-1, -3), (-1, -2)]
    for cx, cy in corners:
        for off in (0.25, 0.4, 0.5, 1.0):
            for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                for _ in range(3):
                    scene = dict(
                        positions=np.array([[cx + sx * off, cy + sy * off]]),
                        velocities=_f32(rng.uniform(-1, 1, (1, 2))),
                        radii=np.array([0.3]),
                        pref_velocities=_f32(rng.uniform(-1, 1, (1, 2))),
                        max_speeds=np.array([1.0]),
                    )
                    rvo_vel, rvo_lines, _ = _rvo2(scene, 0.25, 5.0, 10.0, 10, 2.0, polygons)
                    d = _lines(scene, obstacles=obstacles, time_horizon_obst=2.0)
                    _compare_with_rvo2(scene, d, rvo_vel, rvo_lines, stats)
    # cases where RVO2's kd-tree traversal order (not the vertex order) decides between equidistant edges
    unit_box = [
        _square(0.5, 0.5, 0.5),
        np.array([[-2.0, 2.0], [3.0, 2.0]]),
        np.array([[2.0, -2.0], [2.0, 3.0]]),
    ]
    for polys, p, v, pref in (
        (_POLYGONS, (-0.75, -3.25), (-0.19, 0.91), (0.25, -0.4)),
        (unit_box, (1.5, 1.5), (-0.33, 0.31), (0.77, -0.62)),
    ):
        scene = dict(
            positions=_f32([p]),
            velocities=_f32([v]),
            radii=np.array([0.3]),
            pref_velocities=_f32([pref]),
            max_speeds=np.array([1.0]),
        )
        rvo_vel, rvo_lines, _ = _rvo2(scene, 0.25, 5.0, 10.0, 10, 2.0, polys)
        d = _lines(scene, obstacles=Obstacles(polys), time_horizon_obst=2.0)
        _compare_with_rvo2(scene, d, rvo_vel, rvo_lines, stats)
    # segment approached end-on: projection parameter s == 1 exactly
    seg = [np.array([[0.0, 0.0], [1.0, 0.0]])]
    for y in (0.2, -0.2, 0.3, 0.0):
        scene = dict(
            positions=np.array([[1.0, y]]),
            velocities=np.array([[-0.5, 0.0]]),
            radii=np.array([0.3]),
            pref_velocities=np.array([[-1.0, 0.0]]),
            max_speeds=np.array([1.0]),
        )
        rvo_vel, rvo_lines, _ = _rvo2(scene, 0.25, 5.0, 10.0, 10, 5.0, seg)
        d = _lines(scene, obstacles=Obstacles(seg))
        assert np.isfinite(d.velocities).all()
        _compare_with_rvo2(scene, d, rvo_vel, rvo_lines, stats)
    assert stats["max_err"] <= 1e-4 and stats["precision_cases"] == 0


def test_agrees_with_rvo2_on_exact_degenerate_lp():
    """An agent overlapping two neighbours on opposite sides: two exactly anti-parallel lines make LP1
    infeasible (parallel-line branch), and LP3 meets an exact objective tie (takes the left extreme)."""
    pytest.importorskip("pyrvo")
    scene = dict(
        positions=np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0]]),
        velocities=np.zeros((3, 2)),
        radii=np.full(3, 0.6),
        pref_velocities=np.zeros((3, 2)),
        max_speeds=np.ones(3),
    )
    d = _lines(scene)
    assert d.lp2_fail[0] < d.valid.shape[1]
    rvo_vel, rvo_lines, _ = _rvo2(scene, 0.25, 5.0, 10.0, 10, 5.0)
    stats = dict(solves=0, lp3=0, precision_cases=0, max_err=0.0)
    _compare_with_rvo2(scene, d, rvo_vel, rvo_lines, stats)
    assert stats["precision_cases"] == 0
    np.testing.assert_allclose(d.velocities[0], [0.0, -1.0], atol=1e-12)


def test_multi_step_trajectory_matches_rvo2():
    """A CrowdNav-like circle crossing integrated by pyrvo and by us stays together (float32 drift only)."""
    pyrvo = pytest.importorskip("pyrvo")
    rng = np.random.default_rng(13)
    n = 6
    ang = 2 * np.pi * np.arange(n) / n
    pos = _f32(4 * np.stack([np.cos(ang), np.sin(ang)], -1) + rng.uniform(-0.5, 0.5, (n, 2)))
    goal = -pos
    sim = pyrvo.RVOSimulator(0.25, 10.0, 10, 5.0, 5.0, 0.3, 1.0)
    for p in pos:
        sim.add_agent(tuple(map(float, p)), 10.0, 10, 5.0, 5.0, 0.3, 1.0, (0.0, 0.0))
    ours_p, ours_v = pos.copy(), np.zeros((n, 2))

    def pref_of(p: np.ndarray) -> np.ndarray:
        d = goal - p
        dist = np.hypot(d[:, 0], d[:, 1])[:, None]
        return np.where(dist > 1, d / dist, d)

    for _ in range(12):  # the first 3 s, before the crowd packs in the centre (chaotic)
        rvo_p = np.array([sim.get_agent_position(i).to_tuple() for i in range(n)])
        for i, v in enumerate(pref_of(rvo_p)):
            sim.set_agent_pref_velocity(i, tuple(map(float, v)))
        sim.do_step()
        ours_v = solve(ours_p, ours_v, 0.3, pref_of(ours_p), 1.0, **KW)
        ours_p = ours_p + 0.25 * ours_v
    rvo_p = np.array([sim.get_agent_position(i).to_tuple() for i in range(n)])
    np.testing.assert_allclose(ours_p, rvo_p, atol=1e-4)


def test_obstacle_tree_build_asks_for_room_instead_of_overrunning():
    # two crossing walls: building the tree splits one of them, so a ring without spare room is too small
    from crowdsim.orca.obstacle_tree import NEED_ROOM, build_tree, vertex_ring

    walls = [np.array([[-2.0, 0.0], [2.0, 0.0]]), np.array([[0.0, -2.0], [0.0, 2.0]])]
    points, sizes = np.concatenate(walls), np.array([2, 2])
    tight = vertex_ring(points, sizes, 4)
    assert build_tree(4, *tight, np.empty(4, np.int64), np.empty(4, np.int64), 32)[0] == NEED_ROOM
    roomy = vertex_ring(points, sizes, 16)
    left, right = np.empty(16, np.int64), np.empty(16, np.int64)
    root, count = build_tree(4, *roomy, left, right, 32)
    built = Obstacles(walls)
    assert count == built.num_vertices > 4 and root == built.tree_root
    np.testing.assert_array_equal(roomy[0][:count], built.vertices)
    np.testing.assert_array_equal(left[:count], built.tree_left)
