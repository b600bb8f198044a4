import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import crowdsim
from crowdsim import CrowdNavEnv, LinearPolicy, ORCAPolicy
from crowdsim.scenarios import Layout

ALL_IDS = list(crowdsim.ENV_SPECS)


def _one_human_layout(human_start, human_goal):
    return Layout(
        robot_start=np.array([0.0, -4.0]),
        robot_goal=np.array([0.0, 4.0]),
        robot_radius=0.3,
        robot_v_pref=1.0,
        human_starts=np.array([human_start], dtype=float),
        human_goals=np.array([human_goal], dtype=float),
        human_radii=np.array([0.3]),
        human_v_prefs=np.array([1.0]),
    )


def _run(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    while True:
        action, _ = policy.predict(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append(obs)
        if terminated or truncated:
            return trace, info


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_gymnasium_and_sb3_checkers_pass(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(env_id).unwrapped, warn=True)


def test_spaces_are_the_documented_ones():
    env = gym.make("crowdsim/CircleCrossing-v0")
    assert env.action_space == gym.spaces.Box(-1, 1, (2,), np.float32)
    space = env.observation_space
    assert set(space.spaces) == {"robot", "humans", "mask"}
    assert space["robot"].shape == (6,) and space["humans"].shape == (5, 7) and space["mask"].shape == (5,)
    pillar = gym.make("crowdsim/PillarCrossing-v0").observation_space
    assert {"obstacles", "obstacle_mask"} <= set(pillar.spaces)


def test_paper_defaults():
    cfg = CrowdNavEnv("square_crossing").config
    assert (cfg.human_num, cfg.robot_visible, cfg.time_step) == (5, True, 0.25)
    assert cfg.scenario.square_width == 20.0 and cfg.robot.radius == 0.3 and cfg.human.v_pref == 1.0
    assert CrowdNavEnv().config.scenario.circle_radius == 4.0
    assert gym.make("crowdsim/DenseCircleCrossing-v0").unwrapped.config.human_num == 10


def test_same_seed_same_episode():
    env = CrowdNavEnv()
    first, info_a = _run(env, ORCAPolicy(), 1003)
    second, info_b = _run(env, ORCAPolicy(), 1003)
    assert len(first) == len(second) and info_a == info_b
    for a, b in zip(first, second, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])


def test_unseeded_resets_are_reproducible_from_the_first_seed():
    a, b = CrowdNavEnv(), CrowdNavEnv()
    a.reset(seed=5)
    b.reset(seed=5)
    np.testing.assert_array_equal(a.reset()[0]["humans"], b.reset()[0]["humans"])


def test_observation_is_crowdnavs_goal_frame():
    env = CrowdNavEnv(human_num=1)
    obs, _ = env.reset(options={"layout": _one_human_layout([1.0, 0.0], [-1.0, 0.0])})
    # robot at (0, -4) heading for (0, 4): the goal frame's x axis is world +y
    np.testing.assert_allclose(obs["robot"], [8.0, 1.0, 0.0, 0.3, 0.0, 0.0])
    px, py, vx, vy, r, dist, rsum = obs["humans"][0]
    np.testing.assert_allclose([px, py], [4.0, -1.0], atol=1e-6)  # world (1, 4) relative = goal-frame (4, -1)
    np.testing.assert_allclose([r, rsum, dist], [0.3, 0.6, np.hypot(1, 4)], rtol=1e-6)
    assert obs["mask"][0] == 1


def test_action_is_in_the_goal_frame_and_scaled_to_unit_norm():
    env = CrowdNavEnv(human_num=0)
    env.reset(seed=0)
    env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(env.state()["robot_position"], [0.0, -3.75], atol=1e-12)
    env.step(np.array([3.0, 0.0]))  # longer than 1: scaled back to v_pref
    np.testing.assert_allclose(env.state()["robot_position"], [0.0, -3.5], atol=1e-12)
    env.step(np.array([0.0, 1.0]))  # goal-frame +y is world -x here
    np.testing.assert_allclose(env.state()["robot_position"], [-0.25, -3.5], atol=1e-12)


def test_straight_line_success_time_is_crowdnavs_7_75_s():
    env = CrowdNavEnv(human_num=0)
    _, info = _run(env, LinearPolicy(), 1000)
    assert info["is_success"] and info["time"] == pytest.approx(7.75)


def test_timeout_before_collision_and_truncation():
    env = CrowdNavEnv(human_num=0, time_limit=10.0)
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        _, reward, terminated, truncated, info = env.step(np.zeros(2))
        if terminated or truncated:
            break
    # CrowdNav times out once time >= time_limit - 1, i.e. on the step starting at 9.0 s
    assert truncated and not terminated and info["timeout"] and reward == 0.0
    assert steps == 37 and info["time"] == pytest.approx(9.25)


def test_collision_reward_and_swept_check():
    # a human standing on the robot's path: driving through it is a collision even between samples
    env = CrowdNavEnv(human_num=1)
    env.reset(options={"layout": _one_human_layout([0.0, -3.2], [0.0, -3.2])})
    _, reward, terminated, _, info = env.step(np.array([1.0, 0.0]))
    assert terminated and info["collision"] and info["collision_with"] == "human" and reward == -0.25


@pytest.mark.parametrize(("mode", "factor"), [("crowdnav", 0.25), ("paper", 1.0)])
def test_discomfort_reward_modes(mode, factor):
    env = CrowdNavEnv(human_num=1, reward=mode)
    # a standing human 0.7 m beside the robot's next position: separation 0.7 - 0.6 = 0.1 < 0.2
    env.reset(options={"layout": _one_human_layout([0.7, -3.75], [0.7, -3.75])})
    _, reward, terminated, _, info = env.step(np.array([1.0, 0.0]))
    assert not terminated and info["discomfort"]
    assert info["min_dist"] == pytest.approx(0.1)
    assert reward == pytest.approx((0.1 - 0.2) * 0.5 * factor)


def test_bad_actions_and_options_are_clear_errors():
    env = CrowdNavEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.inf, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"humans": 3})
    with pytest.raises(TypeError, match="valid CrowdNavEnv options"):
        CrowdNavEnv(num_humans=3)
    with pytest.raises(ValueError, match="max_humans"):
        CrowdNavEnv(human_num=5, max_humans=3)
    with pytest.raises(ValueError, match="reward mode"):
        CrowdNavEnv(reward="dense")
    with pytest.raises(ValueError, match="does not fit"):
        CrowdNavEnv(human_num=60, scenario_kwargs={"circle_radius": 2.0}).reset(seed=0)


def test_padding_rows_are_zero_with_mask_zero():
    env = CrowdNavEnv(human_num=3, max_humans=8)
    obs, _ = env.reset(seed=1)
    assert obs["humans"].shape == (8, 7)
    np.testing.assert_array_equal(obs["mask"], [1, 1, 1, 0, 0, 0, 0, 0])
    assert not obs["humans"][3:].any()


def test_invisible_robot_is_ignored_by_humans():
    # a human walking straight at a stationary robot: it swerves only when it can see the robot
    layout = _one_human_layout([0.0, -1.0], [0.0, -7.0])
    outcomes = {}
    for visible in (True, False):
        env = CrowdNavEnv(human_num=1, robot_visible=visible)
        env.reset(options={"layout": layout})
        for _ in range(12):
            _, _, terminated, _, info = env.step(np.zeros(2))
            if terminated:
                break
        outcomes[visible] = info["collision"]
    assert outcomes == {True: False, False: True}


def test_pillar_blocks_the_straight_line_and_orca_goes_round():
    env = gym.make("crowdsim/PillarCrossing-v0")
    _, info = _run(env, LinearPolicy(), 1000)
    assert info["collision"] and info["collision_with"] in ("obstacle", "human")
    results = [_run(env, ORCAPolicy(), 1000 + i)[1] for i in range(10)]
    assert sum(r["is_success"] for r in results) >= 8


def test_humans_never_enter_static_obstacles():
    env = gym.make("crowdsim/Corridor-v0")
    obs, _ = env.reset(seed=1000)
    world, policy = env.unwrapped.world, ORCAPolicy()
    for _ in range(60):
        obs, _, terminated, truncated, _ = env.step(policy.predict(obs)[0])
        gaps = [world.clearance(k) for k in range(1, len(world.bodies))]
        assert min(gaps) > -1e-3
        if terminated or truncated:
            break


def test_render_rgb_array_and_record_video(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = gym.make("crowdsim/PillarCrossing-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    env = RecordVideo(gym.make("crowdsim/CircleCrossing-v0", render_mode="rgb_array"), str(tmp_path))
    _run(env, LinearPolicy(), 1000)
    env.close()
    assert list(tmp_path.glob("*.mp4"))


def test_crowdsim_does_not_import_torch():
    code = "import sys, crowdsim, crowdsim.rollout; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
