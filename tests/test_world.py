"""The episode's physical world: steps that leave pymunk out equal pymunk's own, contacts and casts included."""

from __future__ import annotations

import math

import numpy as np
import pytest

import crowdsim.world as world_module
from crowdsim import proximity
from crowdsim.proximity import PROXIMITY_MARGIN, discs_near, obstacle_outlines, path_near
from crowdsim.scenarios import make_scenario
from crowdsim.world import World

L_SHAPE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 0.5], [0.5, 0.5], [0.5, 2.0], [0.0, 2.0]])  # not convex


def _maps() -> dict[str, list[np.ndarray]]:
    return {
        "pillar": make_scenario("pillar_crossing").obstacles(),
        "corridor": make_scenario("corridor").obstacles(),
        "L and a wall": [L_SHAPE - 1.0, np.array([[-3.0, -2.0], [3.0, -2.5]])],
    }


def _always_pymunk(monkeypatch) -> None:
    """The world as it was before the proximity check: every step and every cast asks pymunk."""
    monkeypatch.setattr(proximity, "PROXIMITY_MARGIN", math.inf)


def _walk(obstacles, seed, steps=250, n_agents=6):
    """Agents random-walking through the map (into and out of the obstacles): positions, contact counts and
    the robot's swept casts along random displacements, every step."""
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-4.0, 4.0, (n_agents, 2))
    world = World(positions, rng.uniform(0.2, 0.5, n_agents), obstacles, 0.25)
    trace = []
    for _ in range(steps):
        cast = rng.normal(0.0, 0.6, 2)
        hit = world.swept_hit(0, cast)
        # drift back to the middle, where the obstacles are, so that agents keep touching and leaving them
        velocities = rng.uniform(-1.0, 1.0, (n_agents, 2)) - 0.05 * world.positions
        world.step(velocities)
        trace.append((world.positions.copy(), world.contact_counts.copy(), hit))
    return trace


@pytest.mark.parametrize("name", list(_maps()))
def test_steps_and_casts_equal_pymunks_own(name, monkeypatch):
    obstacles = _maps()[name]
    far = []  # the check's answers in the new runs: False is a step pymunk is left out of

    def counted(*args):
        far.append(not discs_near(*args))
        return not far[-1]

    for seed in range(4):
        with monkeypatch.context() as patch:
            patch.setattr(world_module, "discs_near", counted)
            new = _walk(obstacles, seed, n_agents=2 + seed)
        with monkeypatch.context() as patch:
            _always_pymunk(patch)
            reference = _walk(obstacles, seed, n_agents=2 + seed)
        for (pos, contacts, hit), (ref_pos, ref_contacts, ref_hit) in zip(new, reference, strict=True):
            np.testing.assert_array_equal(pos, ref_pos)  # to the bit
            np.testing.assert_array_equal(contacts, ref_contacts)
            assert hit == ref_hit
        assert reference[-1][1].sum() > 0 and any(h for *_, h in reference)  # contacts and hits happened
    assert sum(far) >= 10 and not all(far)  # steps pymunk was left out of, and steps it took


def test_a_world_far_from_its_obstacles_never_builds_a_space():
    world = World(np.array([[-5.0, -5.0], [5.0, 5.0]]), np.array([0.3, 0.3]), _maps()["pillar"], 0.25)
    for _ in range(20):
        world.step(np.array([[0.01, 0.0], [-0.01, 0.0]]))
        assert not world.swept_hit(0, np.array([0.1, 0.0]))
    assert world._space is None
    assert world.obstacle_shapes and world.bodies[0].position == tuple(world.positions[0])  # built on reading


def test_outlines_cover_a_concave_polygon_and_answer_maybe_near_it():
    edges, vertices, offsets = outlines = obstacle_outlines([L_SHAPE])
    assert len(offsets) == 2 and len(vertices) == 5  # the hull drops the inner corner
    radius = np.array([0.1])
    inner_corner_gap = np.array([[0.9, 0.9]])  # outside the L, inside its hull: pymunk's Poly is the hull
    assert discs_near(inner_corner_gap, radius, *outlines, 0.0)
    assert not discs_near(np.array([[2.2, 2.2]]), radius, *outlines, 0.0)
    just_out = np.array([[-0.1 - PROXIMITY_MARGIN / 2, 1.0]])  # 0.1 + margin/2 from the left side
    assert discs_near(just_out, radius, *outlines, PROXIMITY_MARGIN)
    assert not discs_near(just_out, radius, *outlines, 0.0)
    assert path_near(-1.0, 1.0, 3.0, 1.0, 0.01, *outlines, 0.0)  # straight through
    assert not path_near(-1.0, 3.0, 3.0, 3.0, 0.5, *outlines, 0.0)
    assert edges.shape == (5, 2, 2)


@pytest.mark.parametrize("name", list(_maps()))
def test_casts_equal_pymunks_own(name, monkeypatch):
    """Swept casts of every length from anywhere: the check leaves to pymunk each cast that could hit."""
    rng = np.random.default_rng(11)
    starts, casts = rng.uniform(-4.0, 4.0, (3000, 2)), rng.normal(0.0, 2.0, (3000, 2))

    def answers():
        world = World(np.zeros((1, 2)), np.array([0.3]), _maps()[name], 0.25)
        found = []
        for start, cast in zip(starts, casts, strict=True):
            world.positions[0] = start
            found.append(world.swept_hit(0, cast))
        return np.array(found)

    new = answers()
    _always_pymunk(monkeypatch)
    reference = answers()
    np.testing.assert_array_equal(new, reference)
    assert 0.05 < reference.mean() < 0.95


def _batch_run(scenario, seed, own_map=False, n_envs=24, steps=90):
    from crowdsim.batch import CrowdBatch
    from crowdsim.env import build_config
    from crowdsim.policies import ORCAPolicy

    sim = CrowdBatch(build_config(scenario), n_envs)
    for b in range(n_envs):
        layout = sim.generate(1000 + b)
        if own_map and b % 2:  # a map of its own: a wall across the robot's way
            layout.obstacles = [*layout.obstacles, np.array([[-2.0, 0.5], [2.0, 0.5]])]
        sim.reset_env(b, layout)
    rng, policy, active, trace = np.random.default_rng(seed), ORCAPolicy(), np.ones(n_envs, bool), []
    for _ in range(steps):
        actions = policy.predict(sim.observe())[0].astype(np.float64)
        wild = rng.random(n_envs) < 0.5  # half the robots drive at random, into the obstacles
        actions[wild] = rng.uniform(-1.0, 1.0, (wild.sum(), 2))
        result = sim.step(actions, active=active)
        trace.append((sim.positions.copy(), result.obstacle_contacts, result.outcome, result.hit_human))
        active &= ~(result.terminated | result.truncated)
    return trace


@pytest.mark.parametrize("scenario", ["pillar_crossing", "corridor"])
def test_batch_steps_equal_an_always_pymunk_batch(scenario, monkeypatch):
    for own_map in (False, True):
        new = _batch_run(scenario, 5, own_map)
        with monkeypatch.context() as patch:
            _always_pymunk(patch)
            reference = _batch_run(scenario, 5, own_map)
        for step, ref in zip(new, reference, strict=True):
            for value, expected in zip(step, ref, strict=True):
                np.testing.assert_array_equal(value, expected)
        assert sum(int(c.sum()) for _, c, _, _ in reference) > 0  # obstacle contacts happened
