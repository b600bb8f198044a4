import gymnasium as gym
import numpy as np

import crowdsim  # noqa: F401
from sb3_crowdswitch.model_view import SpaceFitted, fit_to_space

SPACE = gym.make("crowdsim/CircleCrossing-v0").observation_space  # 5 pedestrian slots


def _dense_obs():
    obs, _ = gym.make("crowdsim/DenseCircleCrossing-v0").reset(seed=1000)
    return obs


def test_keeps_the_nearest_pedestrians_that_fit():
    obs = _dense_obs()
    view = fit_to_space(obs, SPACE)
    assert view["humans"].shape == (5, 7) and view["mask"].tolist() == [1.0] * 5
    nearest = np.sort(obs["humans"][:, 5])[:5]
    np.testing.assert_array_equal(view["humans"][:, 5], nearest)
    assert SPACE.contains({k: v for k, v in view.items()})


def test_batches_drop_unknown_keys_and_ignore_padding():
    obs, _ = gym.make("crowdsim/PillarCrossing-v0", max_humans=8).reset(seed=3)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    view = fit_to_space(batch, SPACE)
    assert set(view) == {"robot", "humans", "mask"}
    assert view["humans"].shape == (2, 5, 7) and view["mask"].sum() == 10  # the 3 padded rows went


def test_observations_that_fit_pass_through_and_models_get_the_view():
    obs = gym.make("crowdsim/CircleCrossing-v0").reset(seed=0)[0]
    assert fit_to_space(obs, SPACE)["humans"] is obs["humans"]

    class Recorder:
        observation_space = SPACE

        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            self.seen = observation
            return np.zeros(2), None

    model = Recorder()
    SpaceFitted(model).predict(_dense_obs())
    assert model.seen["humans"].shape == (5, 7)


def test_fewer_rows_than_slots_are_padded_with_empty_rows():
    for human_num in (3, 0):
        obs = gym.make("crowdsim/CircleCrossing-v0", human_num=human_num).reset(seed=0)[0]
        view = fit_to_space(obs, SPACE)
        assert SPACE.contains(view)
        np.testing.assert_array_equal(view["humans"][:human_num], obs["humans"])
        assert view["mask"].tolist() == [1.0] * human_num + [0.0] * (5 - human_num)
        assert not view["humans"][human_num:].any()
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    assert fit_to_space(batch, SPACE)["humans"].shape == (2, 5, 7)
    empty = {k: v[:0] for k, v in batch.items()}
    assert fit_to_space(empty, SPACE)["mask"].shape == (0, 5)


def test_finite_rows_fast_path_equals_the_general_one():
    from crowdsim.observation import finite_rows

    rng = np.random.default_rng(3)
    batch, n = 400, 5
    obs = {
        "robot": rng.standard_normal((batch, 6)),
        "humans": rng.standard_normal((batch, n, 7)),
        "mask": (rng.random((batch, n)) < 0.7).astype(np.float64),
    }
    for key, rate in (("robot", 0.02), ("humans", 0.01), ("mask", 0.01)):
        value = obs[key]
        value[rng.random(value.shape) < rate] = rng.choice([np.nan, np.inf, -np.inf])
    fast = finite_rows(obs)  # float64, the three crowd keys: the fused kernel
    fast32 = finite_rows({k: v.astype(np.float32) for k, v in obs.items()})  # the env's float32: fused too
    mixed = {**obs, "mask": obs["mask"].astype(np.float32)}  # dtypes differ: the per-key loop
    assert 0 < fast.sum() < batch
    np.testing.assert_array_equal(fast, finite_rows(mixed))
    np.testing.assert_array_equal(fast32, fast)
    padded_nan = {k: v.copy() for k, v in obs.items()}
    padded_nan["mask"][:] = 0.0
    padded_nan["humans"][:] = np.nan  # padded slots are ignored, their content may be anything
    robot_ok = np.isfinite(obs["robot"]).all(axis=1)
    np.testing.assert_array_equal(finite_rows(padded_nan), robot_ok)
