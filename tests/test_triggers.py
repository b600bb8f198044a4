"""ClearanceTrigger: the constant-velocity clearance of a proposed action, from the observation only."""

import numpy as np
import pytest

from sb3_crowdswitch.triggers import ClearanceTrigger, ObstacleTrigger, make_triggers, predicted_clearance


def _obs(humans, v_pref=1.0, radius=0.3, obstacles=None):
    """One-row batch: humans as (px, py, vx, vy, radius) tuples in the goal frame."""
    n = max(len(humans), 1)
    rows = np.zeros((1, n, 7), dtype=np.float32)
    mask = np.zeros((1, n), dtype=np.float32)
    for j, (px, py, vx, vy, r) in enumerate(humans):
        rows[0, j] = (px, py, vx, vy, r, np.hypot(px, py), r + radius)
        mask[0, j] = 1
    robot = np.array([[4.0, v_pref, 0.0, radius, 0.0, 0.0]], dtype=np.float32)
    obs = {"robot": robot, "humans": rows, "mask": mask}
    if obstacles is not None:
        obs["obstacles"] = np.asarray([obstacles], dtype=np.float32)
        obs["obstacle_mask"] = np.ones((1, len(obstacles)), dtype=np.float32)
    return obs


def test_head_on_pedestrian_clearance_is_exact():
    # pedestrian 3 m ahead walking towards the robot at 1 m/s, robot at 1 m/s: gap closes at 2 m/s
    obs = _obs([(3.0, 0.0, -1.0, 0.0, 0.3)])
    forward = np.array([[1.0, 0.0]])
    assert predicted_clearance(obs, forward, 0.5)[0] == pytest.approx(3.0 - 1.0 - 0.6, abs=1e-6)
    assert predicted_clearance(obs, forward, 2.0)[0] == pytest.approx(-0.6, abs=1e-6)  # contact at 1.2 s
    assert ClearanceTrigger(horizon=1.0, margin=0.05)(obs, forward).tolist() == [False]
    assert ClearanceTrigger(horizon=1.5, margin=0.05)(obs, forward).tolist() == [True]
    # stepping aside: closest approach at 1.5 s, at (1.5, -1.5) relative to the robot
    side = np.array([[0.0, 1.0]])
    assert predicted_clearance(obs, side, 3.0)[0] == pytest.approx(1.5 * np.sqrt(2) - 0.6, abs=1e-6)
    assert not ClearanceTrigger(horizon=3.0, margin=0.05)(obs, side)[0]


def test_action_norm_is_limited_and_scaled_by_v_pref():
    obs = _obs([(2.0, 0.0, 0.0, 0.0, 0.3)], v_pref=0.5)
    # a (3, 0) action runs at norm 1 -> 0.5 m/s: after 1 s the robot is 1.5 m from the pedestrian
    assert predicted_clearance(obs, np.array([[3.0, 0.0]]), 1.0)[0] == pytest.approx(1.5 - 0.6, abs=1e-6)


def test_padding_far_pedestrians_and_broken_rows():
    obs = _obs([(1.0, 0.0, 0.0, 0.0, 0.3), (0.0, 0.0, 0.0, 0.0, 0.0)])
    obs["mask"][0, 1] = 0  # a padded row on top of the robot is ignored
    stay = np.zeros((1, 2))
    assert predicted_clearance(obs, stay, 1.0)[0] == pytest.approx(0.4, abs=1e-6)
    assert predicted_clearance(obs, stay, 1.0, sensing_radius=0.5)[0] == np.inf
    assert not ClearanceTrigger(1.0, 0.05, sensing_radius=0.5)(obs, stay)[0]
    assert ClearanceTrigger(1.0, 0.05)(obs, np.array([[np.nan, 0.0]]))[0]  # fail safe
    obs["humans"][0, 0, 2] = np.inf
    assert ClearanceTrigger(1.0, 0.05)(obs, stay)[0]


def test_obstacle_edges_on_the_path_trigger():
    wall = [(1.0, -1.0, 1.0, 1.0)]  # a wall 1 m ahead across the path
    obs = _obs([], obstacles=wall)
    forward, back = np.array([[1.0, 0.0]]), np.array([[-1.0, 0.0]])
    assert ClearanceTrigger(1.0, 0.05)(obs, forward)[0]
    assert not ClearanceTrigger(1.0, 0.05)(obs, back)[0]
    assert ObstacleTrigger(4.0)(obs, back).tolist() == [True]
    assert ObstacleTrigger(0.5)(obs, back).tolist() == [False]
    assert ObstacleTrigger(4.0)(_obs([]), back).tolist() == [False]  # no obstacle keys at all


def test_batches_and_bad_arguments():
    obs = _obs([(3.0, 0.0, -1.0, 0.0, 0.3)])
    batch = {k: np.repeat(v, 3, axis=0) for k, v in obs.items()}
    actions = np.array([[1.0, 0.0], [0.0, 0.0], [-1.0, 0.0]])
    assert ClearanceTrigger(1.5, 0.05)(batch, actions).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="actions"):
        predicted_clearance(batch, actions[:2], 1.0)
    for bad in ({"horizon": -1.0}, {"margin": float("nan")}, {"sensing_radius": 0.0}):
        with pytest.raises(ValueError):
            ClearanceTrigger(**bad)
    with pytest.raises(ValueError, match="radius"):
        ObstacleTrigger(-1.0)


def test_make_triggers_from_a_recipe_list():
    clearance, obstacle = make_triggers(
        [{"kind": "clearance", "horizon": 1.0, "margin": 0.15}, {"kind": "obstacle"}]
    )
    assert (clearance.horizon, clearance.margin, obstacle.radius) == (1.0, 0.15, 4.0)
    with pytest.raises(ValueError, match="unknown trigger kind"):
        make_triggers([{"kind": "os.system"}])
    with pytest.raises(ValueError, match="needs a 'kind'"):
        make_triggers([{"horizon": 1.0}])
    with pytest.raises(ValueError, match="clearance"):
        make_triggers([{"kind": "clearance", "speed": 2.0}])
    with pytest.raises(TypeError):
        make_triggers({"kind": "clearance"})
