import numpy as np
import pytest

from crowdsim import CrowdNavEnv, LinearPolicy, ORCAPolicy
from crowdsim.observation import stack_observations
from crowdsim.rollout import case_seeds, rollout


def _observations(n=6, scenario="circle_crossing"):
    env = CrowdNavEnv(scenario)
    obs = []
    for i in range(n):
        o, _ = env.reset(seed=1000 + i)
        for _ in range(i * 3):
            o, *_ = env.step(ORCAPolicy().predict(o)[0])
        obs.append(o)
    return obs


@pytest.mark.parametrize("policy_cls", [ORCAPolicy, LinearPolicy])
def test_batch_equals_single(policy_cls):
    policy = policy_cls()
    obs = _observations()
    batch, state = policy.predict(stack_observations(obs))
    assert state is None and batch.shape == (len(obs), 2) and batch.dtype == np.float32
    for k, o in enumerate(obs):
        single, _ = policy.predict(o, state=None, episode_start=None, deterministic=True)
        assert single.shape == (2,)
        np.testing.assert_array_equal(single, batch[k])


def test_orca_batch_with_obstacles_equals_single():
    policy = ORCAPolicy()
    obs = _observations(4, "pillar_crossing")
    batch, _ = policy.predict(stack_observations(obs))
    for k, o in enumerate(obs):
        np.testing.assert_allclose(policy.predict(o)[0], batch[k], atol=1e-7)


def test_linear_goes_straight_at_full_speed():
    action, _ = LinearPolicy().predict(_observations(1)[0])
    np.testing.assert_array_equal(action, [1.0, 0.0])


def test_orca_alone_heads_for_the_goal_and_slows_near_it():
    env = CrowdNavEnv(human_num=0)
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(ORCAPolicy().predict(obs)[0], [1.0, 0.0], atol=1e-6)
    obs["robot"][0] = 0.5  # half a metre from the goal: CrowdNav's preferred velocity is the goal vector
    np.testing.assert_allclose(ORCAPolicy().predict(obs)[0], [0.5, 0.0], atol=1e-6)


def test_orca_action_is_within_unit_norm():
    batch, _ = ORCAPolicy().predict(stack_observations(_observations(8)))
    assert np.all(np.hypot(*batch.T) <= 1 + 1e-5)


def test_orca_fails_safe_on_non_finite_observations():
    policy = ORCAPolicy()
    obs = stack_observations(_observations(3))
    obs["humans"][1, 0, 0] = np.nan
    obs["robot"][2, 4] = np.inf
    actions, _ = policy.predict(obs)
    assert np.all(np.isfinite(actions))
    np.testing.assert_array_equal(actions[1:], 0.0)
    np.testing.assert_array_equal(policy.last_unplanned, [False, True, True])
    # a NaN in a padded row is ignored
    obs = _observations(1)[0]
    env = CrowdNavEnv(max_humans=7)
    obs, _ = env.reset(seed=1000)
    obs["humans"][6] = np.nan
    assert np.all(np.isfinite(policy.predict(obs)[0])) and not policy.last_unplanned[0]


def test_bad_observations_raise():
    obs = _observations(1)[0]
    with pytest.raises(ValueError, match="mask"):
        ORCAPolicy().predict({"robot": obs["robot"], "humans": obs["humans"]})
    with pytest.raises(ValueError, match="robot"):
        ORCAPolicy().predict({**obs, "robot": obs["robot"][:4]})
    with pytest.raises(TypeError):
        LinearPolicy().predict(np.zeros(6))


def test_orca_policy_with_obstacles_is_independent_of_batch_composition():
    # each row plans in its own canonical map frame, so a case gives the same trajectory in any batch
    seeds = case_seeds(6)
    for scenario in ("pillar_crossing", "corridor"):
        together = rollout(ORCAPolicy(), seeds, env_kwargs={"scenario": scenario})
        for seed, episode in zip(seeds, together, strict=True):
            (alone,) = rollout(ORCAPolicy(), [seed], env_kwargs={"scenario": scenario})
            np.testing.assert_array_equal(alone.robot, episode.robot)
            np.testing.assert_array_equal(alone.humans, episode.humans)


def test_orca_policy_stops_on_impossible_rows_and_takes_empty_batches():
    env = CrowdNavEnv()
    obs, _ = env.reset(seed=1000)
    batch = stack_observations([obs, obs, obs])
    batch["robot"][1, 3] = -0.3  # negative robot radius
    batch["humans"][2, 0, 4] = -0.1  # negative radius of a present human
    policy = ORCAPolicy()
    actions, _ = policy.predict(batch)
    np.testing.assert_array_equal(actions[1:], 0.0)
    assert policy.last_unplanned.tolist() == [False, True, True]
    np.testing.assert_array_equal(actions[0], policy.predict(obs)[0])
    empty = {key: value[:0] for key, value in batch.items()}
    for fallback in (ORCAPolicy(), LinearPolicy()):
        actions, _ = fallback.predict(empty)
        assert actions.shape == (0, 2)


def test_orca_policy_plans_each_row_among_its_own_valid_walls():
    from crowdsim import orca
    from crowdsim.observation import HumanColumn as H
    from crowdsim.observation import RobotColumn as R
    from crowdsim.policies import ORCA_RADIUS_PADDING

    batch = stack_observations(_observations(3, "pillar_crossing"))
    batch["obstacle_mask"][1, ::2] = 0.0  # row 1 sees every other edge
    batch["obstacle_mask"][2] = 0.0  # row 2 sees none
    policy = ORCAPolicy()
    actions, _ = policy.predict(batch)
    for row in range(3):
        alone = {key: value[row] for key, value in batch.items()}
        np.testing.assert_array_equal(policy.predict(alone)[0], actions[row])
    free = {key: batch[key][2] for key in ("robot", "humans", "mask")}
    np.testing.assert_array_equal(policy.predict(free)[0], actions[2])
    # row 1 against the public solver with those walls in the robot's own frame (equal up to rounding)
    robot, humans = batch["robot"][1].astype(float), batch["humans"][1].astype(float)
    walls = batch["obstacles"][1].reshape(-1, 2, 2)[batch["obstacle_mask"][1] > 0.5].astype(float)
    positions = np.vstack([[0.0, 0.0], humans[:, [H.PX, H.PY]]])
    velocities = np.vstack([robot[[R.VX, R.VY]], humans[:, [H.VX, H.VY]]])
    pref = np.zeros_like(positions)
    pref[0, 0] = min(robot[R.GOAL_DISTANCE], 1.0)
    radii = np.r_[robot[R.RADIUS], humans[:, H.RADIUS]] + ORCA_RADIUS_PADDING
    speeds = np.r_[robot[R.V_PREF], np.ones(len(humans))]
    expected = orca.solve(positions, velocities, radii, pref, speeds, dt=0.25, time_horizon=5.0,
                          neighbor_dist=10.0, max_neighbors=10, obstacles=orca.Obstacles.from_segments(walls),
                          update=np.r_[True, np.zeros(len(humans), bool)])[0]  # fmt: skip
    np.testing.assert_allclose(actions[1], expected / robot[R.V_PREF], atol=1e-6)


def test_orca_policy_refuses_a_zero_length_wall():
    obs = _observations(1, "pillar_crossing")[0]
    obs["obstacles"][3, 2:] = obs["obstacles"][3, :2]
    with pytest.raises(ValueError, match="obstacle edge 3 of observation row 0 has zero length"):
        ORCAPolicy().predict(obs)


@pytest.mark.parametrize("scenario", ["circle_crossing", "pillar_crossing"])
def test_orca_policy_large_batches_equal_small_ones(scenario):
    """A batch of PARALLEL_MIN_AGENTS agents or more takes the batch kernels (threads, parallel-loop code);
    its actions equal those of the same rows planned a few at a time, bit for bit."""
    from crowdsim.orca.agent import PARALLEL_MIN_AGENTS

    rng = np.random.default_rng(3)
    rows = stack_observations(_observations(8, scenario))
    n_rows = PARALLEL_MIN_AGENTS // rows["humans"].shape[1] + 5
    batch = {key: value[rng.integers(0, 8, n_rows)].copy() for key, value in rows.items()}
    batch["humans"][..., :2] += rng.normal(0.0, 0.3, batch["humans"][..., :2].shape).astype(np.float32)
    batch["mask"][rng.random(batch["mask"].shape) < 0.2] = 0.0
    if "obstacle_mask" in batch:
        batch["obstacle_mask"][rng.random(batch["obstacle_mask"].shape) < 0.2] = 0.0
    policy = ORCAPolicy()
    large, _ = policy.predict(batch)
    small = np.concatenate(
        [
            policy.predict({key: value[s : s + 7] for key, value in batch.items()})[0]
            for s in range(0, n_rows, 7)
        ]
    )
    np.testing.assert_array_equal(large, small)
    assert np.abs(large).max() > 0.1  # the rows were planned
