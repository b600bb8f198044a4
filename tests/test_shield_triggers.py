"""Extra switch triggers (SwitchTrigger) and the Fallback protocol of SwitchingShield and SwitchingPolicy."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

import crowdsim  # noqa: F401  (registers the envs)
from crowdsim.observation import stack_observations
from crowdsim.policies import ORCAPolicy
from sb3_crowdswitch.shield import SwitchingPolicy, SwitchingShield

torch.set_num_threads(1)

ENV_ID = "crowdsim/CircleCrossing-v0"


class ConstantAdmin:
    """Every observation scores ``value``; threshold 0.5."""

    threshold = 0.5

    def __init__(self, value=0.0):
        self.value = value

    def score(self, observation):
        humans = np.asarray(observation["humans"])
        return np.full(len(humans), self.value) if humans.ndim == 3 else np.float64(self.value)


class RecordingTrigger:
    """Fires for the rows given; records what it was called with."""

    name = "recording"

    def __init__(self, rows):
        self.rows = np.asarray(rows, dtype=bool)
        self.calls = []

    def __call__(self, observation, actions):
        self.calls.append(({k: v.copy() for k, v in observation.items()}, actions.copy()))
        return self.rows.copy()


def fast_forward(observation, actions):
    """Fires where the proposed action is faster than 0.5 along x."""
    return actions[:, 0] > 0.5


@pytest.fixture(scope="module")
def model():
    return PPO("MultiInputPolicy", gym.make(ENV_ID), policy_kwargs=dict(net_arch=[16]), seed=0)


@pytest.fixture(scope="module")
def batch():
    env = gym.make(ENV_ID)
    return stack_observations([env.reset(seed=1000 + i)[0] for i in range(3)])


def test_policy_hands_triggered_rows_to_the_fallback(model, batch):
    trigger = RecordingTrigger([False, True, False])
    policy = SwitchingPolicy(model, ConstantAdmin(0.0), triggers=[trigger])
    actions, _ = policy.predict(batch)
    learned, _ = model.predict(batch, deterministic=True)
    orca, _ = ORCAPolicy().predict(batch)
    np.testing.assert_array_equal(actions[[0, 2]], learned[[0, 2]])
    np.testing.assert_allclose(actions[1], orca[1], atol=1e-6)
    assert policy.last_active.tolist() == [False, True, False]
    assert policy.last_triggered.tolist() == [[False], [True], [False]]
    assert policy.trigger_names == ("recording",)
    seen_obs, seen_actions = trigger.calls[0]  # the batched observation and the proposed (B, 2) actions
    assert seen_obs["humans"].shape == batch["humans"].shape and seen_actions.shape == (3, 2)
    np.testing.assert_array_equal(seen_actions, learned)


def test_no_trigger_or_a_silent_one_changes_nothing(model, batch):
    plain = SwitchingPolicy(model, ConstantAdmin(0.0))
    silent = SwitchingPolicy(model, ConstantAdmin(0.0), triggers=[RecordingTrigger([False] * 3)])
    np.testing.assert_array_equal(plain.predict(batch)[0], silent.predict(batch)[0])
    assert not silent.last_active.any() and plain.last_triggered.shape == (3, 0)


def test_trigger_is_not_asked_when_the_fallback_drives_anyway(model, batch):
    trigger = RecordingTrigger([True] * 3)
    policy = SwitchingPolicy(model, ConstantAdmin(1.0), triggers=[trigger])
    policy.predict(batch)
    assert trigger.calls == [] and policy.last_active.all() and not policy.last_triggered.any()


def test_shield_reports_the_trigger_and_executes_the_fallback():
    shield = SwitchingShield(gym.make(ENV_ID), ConstantAdmin(0.0), triggers=[fast_forward])
    obs, info = shield.reset(seed=1000)
    assert info["shield"]["triggered"] == ()
    slow = np.array([0.2, 0.0], dtype=np.float32)
    _, _, _, _, info = shield.step(slow)
    assert not info["shield"]["active"] and info["shield"]["triggered"] == ()
    last = shield.last_observation
    _, _, _, _, info = shield.step(np.array([0.9, 0.0], dtype=np.float32))
    assert info["shield"]["active"] and info["shield"]["triggered"] == ("fast_forward",)
    np.testing.assert_allclose(info["shield"]["executed_action"], ORCAPolicy().predict(last)[0], atol=1e-6)
    _, _, _, _, info = shield.step(slow)  # memoryless: back to the learned policy
    assert not info["shield"]["active"] and info["shield"]["switches"] == 2


def test_trigger_errors_fail_safe():
    def exploding(observation, actions):
        raise RuntimeError("trigger exploded")

    def nan_mask(observation, actions):
        return np.full(len(actions), np.nan)

    for trigger in (exploding, nan_mask):
        shield = SwitchingShield(gym.make(ENV_ID), ConstantAdmin(0.0), triggers=[trigger])
        shield.reset(seed=1000)
        if trigger is exploding:
            with pytest.warns(RuntimeWarning, match="exploded"):
                _, _, _, _, info = shield.step(np.array([0.2, 0.0], dtype=np.float32))
            assert "exploded" in info["shield"]["trigger_error"]
        else:
            _, _, _, _, info = shield.step(np.array([0.2, 0.0], dtype=np.float32))
        assert info["shield"]["active"] and info["shield"]["triggered"] == (trigger.__name__,)


def test_trigger_of_the_wrong_shape_is_refused_on_its_first_call_then_fails_safe(model, batch):
    answers = [np.zeros(2, dtype=bool)]
    policy = SwitchingPolicy(model, ConstantAdmin(0.0), triggers=[lambda obs, act: answers[0]])
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        policy.predict(batch)
    answers[0] = np.zeros(3, dtype=bool)
    policy.predict(batch)
    assert not policy.last_active.any()
    answers[0] = np.array(["no"] * 3)  # a good first answer, then a wrong one: fail safe
    with pytest.warns(RuntimeWarning, match="bool mask"):
        policy.predict(batch)
    assert policy.last_active.all()


def test_triggers_and_fallback_are_checked_at_construction(model):
    with pytest.raises(TypeError, match="sequence"):
        SwitchingPolicy(model, ConstantAdmin(), triggers=fast_forward)
    with pytest.raises(TypeError, match="callable"):
        SwitchingShield(gym.make(ENV_ID), ConstantAdmin(), triggers=[3])
    with pytest.raises(TypeError, match="Fallback protocol"):
        SwitchingShield(gym.make(ENV_ID), ConstantAdmin(), fallback=object())
