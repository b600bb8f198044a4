import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from crowdsim import CrowdNavEnv, CrowdNavVectorEnv, ORCAPolicy


def _noisy_orca(obs, rng):
    # ORCA plus noise so that some episodes collide and autoreset happens mid-run
    action, _ = ORCAPolicy().predict(obs)
    return action + rng.normal(0, 0.6, size=np.shape(action))


@pytest.mark.parametrize("scenario", ["circle_crossing", "corridor"])
def test_vector_episodes_equal_single_env_episodes(scenario):
    num_envs, steps, seed = 4, 70, 1000
    venv = CrowdNavVectorEnv(num_envs, scenario)
    singles = [CrowdNavEnv(scenario) for _ in range(num_envs)]
    vobs, _ = venv.reset(seed=seed)
    sobs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    done = [False] * num_envs
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(steps):
        actions = _noisy_orca(vobs, rng)
        vobs, vrew, vterm, vtrunc, _ = venv.step(actions)
        for i, env in enumerate(singles):
            if done[i]:  # NEXT_STEP autoreset: this step resets, like an unseeded single-env reset
                sobs[i], _ = env.reset()
                done[i], resets = False, resets + 1
                assert vrew[i] == 0 and not vterm[i] and not vtrunc[i]
            else:
                sobs[i], r, term, trunc, _ = env.step(actions[i])
                assert (r, term, trunc) == (vrew[i], vterm[i], vtrunc[i])
                done[i] = term or trunc
            for key in sobs[i]:
                np.testing.assert_array_equal(vobs[key][i], sobs[i][key])
    assert resets > 0, "the run should include autoresets"


def test_same_step_autoreset_puts_final_observation_in_info():
    venv = CrowdNavVectorEnv(3, autoreset_mode=AutoresetMode.SAME_STEP, human_num=0)
    venv.reset(seed=0)
    for _ in range(31):  # straight to the goal takes 31 steps
        obs, rewards, terminated, _, infos = venv.step(np.tile([1.0, 0.0], (3, 1)))
    assert terminated.all() and np.allclose(rewards, 1.0)
    assert infos["_final_obs"].all()
    assert infos["final_obs"][0]["robot"][0] < 0.3  # final obs: at the goal
    assert np.allclose(obs["robot"][:, 0], 8.0)  # returned obs: a fresh episode


def test_make_vec_uses_the_batched_entry_point():
    venv = gym.make_vec("crowdsim/SquareCrossing-v0", num_envs=8, vectorization_mode="vector_entry_point")
    assert isinstance(venv.unwrapped, CrowdNavVectorEnv)
    obs, infos = venv.reset(seed=[1000 + i for i in range(8)])
    assert obs["humans"].shape == (8, 5, 7)
    assert list(infos["case_seed"]) == [1000 + i for i in range(8)]
    assert venv.observation_space["robot"].shape == (8, 6)


def test_vector_env_errors():
    venv = CrowdNavVectorEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 2)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="seeds"):
        venv.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="autoreset_mode"):
        CrowdNavVectorEnv(2, autoreset_mode="Disabled")


def test_autoreset_infos_are_what_gymnasiums_add_info_builds():
    venv = CrowdNavVectorEnv(16)
    obs, _ = venv.reset(seed=1000)
    rng = np.random.default_rng(0)
    for _ in range(200):
        resetting = venv._pending_reset.copy()
        obs, _, _, _, infos = venv.step(_noisy_orca(obs, rng))
        if resetting.any() and not resetting.all():
            break
    assert resetting.any() and not resetting.all()
    expected: dict = {}
    for i in range(
        16
    ):  # the step's own infos (stepped rows), then the reset rows' dicts, as gymnasium adds them
        if not resetting[i]:
            info = {k: infos[k][i] for k in infos if not k.startswith("_") and infos["_" + k][i]}
            expected = venv._add_info(
                expected, {k: getattr(v, "item", lambda v=v: v)() for k, v in info.items()}, i
            )
    for i in np.flatnonzero(resetting):
        expected = venv._add_info(expected, {"case_seed": int(venv.case_seeds[i]), "time": 0.0}, i)
    assert infos.keys() == expected.keys()
    for key, value in expected.items():
        np.testing.assert_array_equal(infos[key], value, err_msg=key)
        assert infos[key].dtype == value.dtype, key


def test_reset_infos_are_what_gymnasiums_add_info_builds():
    venv = CrowdNavVectorEnv(5)
    _, infos = venv.reset(seed=[7, None, 9, None, 11])
    assert list(venv.case_seeds[[0, 2, 4]]) == [7, 9, 11]
    expected: dict = {}
    for i in range(5):
        expected = venv._add_info(expected, {"case_seed": int(venv.case_seeds[i]), "time": 0.0}, i)
    assert infos.keys() == expected.keys()
    for key, value in expected.items():
        np.testing.assert_array_equal(infos[key], value, err_msg=key)
        assert infos[key].dtype == value.dtype, key


def test_a_batch_builds_an_obstacle_free_world_when_asked_for_it():
    venv = CrowdNavVectorEnv(3)
    venv.reset(seed=0)
    assert all(world is None for world in venv.sim.worlds)  # the obstacle-free step needs none
    world = venv.sim.world(1)
    assert world is venv.sim.world(1) and np.shares_memory(world.positions, venv.sim.positions[1])
    assert not world.obstacle_shapes and world.radii == venv.sim.radii[1].tolist()
    venv.step(np.zeros((3, 2)))
    np.testing.assert_array_equal(world.positions, venv.sim.positions[1])  # a view of the batch's state
    pillar = CrowdNavVectorEnv(2, "pillar_crossing")
    pillar.reset(seed=0)
    assert all(world is not None for world in pillar.sim.worlds)  # its step casts against the pillar
    env = CrowdNavEnv()
    env.reset(seed=3)
    first = env.world
    env.reset(seed=4)
    assert env.world is not first and env.world is env.world
    with pytest.raises(RuntimeError, match="not been reset"):
        CrowdNavVectorEnv(2).sim.world(0)


@pytest.mark.parametrize("scenario", ["circle_crossing", "pillar_crossing"])
def test_batched_infos_are_the_per_env_infos_gymnasium_would_add(scenario):
    # the vector env's infos are built column-wise; they must equal gymnasium's _add_info over each stepped
    # env's own info dict (StepResult.info), strings and Nones included
    venv = CrowdNavVectorEnv(24, scenario)
    obs, _ = venv.reset(seed=1000)
    rng = np.random.default_rng(3)
    outcomes = set()
    for _ in range(60):
        active = rng.random(24) < 0.8
        actions = np.where(active[:, None], _noisy_orca(obs, rng), 0.0)
        result = venv.sim.step(actions, active=active)
        expected: dict = {}
        for b in np.flatnonzero(active):
            expected = venv._add_info(expected, result.info(b), b)
        infos = result.batched_infos()
        assert infos.keys() == expected.keys()
        for key, value in expected.items():
            assert infos[key].dtype == value.dtype, key
            assert infos[key].tolist() == value.tolist(), key
        outcomes |= set(infos["outcome"][active]) | set(infos["collision_with"][active])
        ended = np.flatnonzero(result.terminated | result.truncated)
        if len(ended):
            venv.sim.reset_envs(ended, venv.sim.generate_many(rng.integers(0, 10_000, len(ended))))
        obs = venv.sim.observe()
    assert {"running", "collision", "human"} <= outcomes  # the run saw collisions


def test_a_large_batch_steps_and_observes_as_small_batches_do():
    # 400 envs (2400 agents) take the one-parallel-loop step and observation; 50-env batches the serial ones
    from crowdsim.batch import CrowdBatch
    from crowdsim.env import build_config
    from crowdsim.orca.agent import PARALLEL_MIN_AGENTS

    config = build_config("circle_crossing")
    large, parts = CrowdBatch(config, 400), [CrowdBatch(config, 50) for _ in range(8)]
    assert 400 * 6 >= PARALLEL_MIN_AGENTS > 50 * 6
    seeds = np.arange(1000, 1400)
    large.reset_envs(np.arange(400), large.generate_many(seeds))
    for k, part in enumerate(parts):
        part.reset_envs(np.arange(50), part.generate_many(seeds[50 * k : 50 * (k + 1)]))
    rng, policy = np.random.default_rng(5), ORCAPolicy()
    for _ in range(40):
        observed = large.observe()
        pieces = [part.observe() for part in parts]
        for key, value in observed.items():
            np.testing.assert_array_equal(
                value, np.concatenate([piece[key] for piece in pieces]), err_msg=key
            )
        actions = policy.predict(observed)[0] + rng.normal(0, 0.7, (400, 2))
        active = rng.random(400) < 0.9
        actions[~active] = 0.0
        result = large.step(actions, active=active)
        results = [
            part.step(actions[50 * k : 50 * (k + 1)], active=active[50 * k : 50 * (k + 1)])
            for k, part in enumerate(parts)
        ]
        for field in (
            "rewards",
            "terminated",
            "truncated",
            "outcome",
            "hit_human",
            "discomfort",
            "min_dist",
            "time",
            "human_overlaps",
        ):
            np.testing.assert_array_equal(
                getattr(result, field), np.concatenate([getattr(r, field) for r in results]), err_msg=field
            )
        for name in ("positions", "velocities", "time"):
            np.testing.assert_array_equal(
                getattr(large, name), np.concatenate([getattr(p, name) for p in parts])
            )
    assert result.outcome.max() > 0  # some episodes ended on the way (collisions under the noise)


def test_the_batchs_goal_frame_follows_any_write_to_the_robots_or_goals():
    # observe() and the next step share one goal frame; a write from anywhere must still be seen
    from crowdsim.batch import CrowdBatch
    from crowdsim.env import build_config
    from crowdsim.observation import goal_frame

    sim = CrowdBatch(build_config("circle_crossing"), 4)
    sim.reset_envs(np.arange(4), sim.generate_many([1000, 1001, 1002, 1003]))
    first = sim.goal_frame()
    assert sim.goal_frame()[0] is first[0]  # unchanged state: the same arrays
    for array, shift in ((sim.positions, (0.5, -0.25)), (sim.goals, (1.0, 0.0))):
        array[2, 0] += shift
        cos, sin = sim.goal_frame()
        expected = goal_frame(sim.positions[:, 0], sim.goals[:, 0])
        np.testing.assert_array_equal(cos, expected[0])
        np.testing.assert_array_equal(sin, expected[1])
        assert cos[2] != first[0][2] and np.array_equal(cos[[0, 1, 3]], first[0][[0, 1, 3]])
        first = cos, sin
