"""Fuzz suite (hypothesis): fuzzed observations for ORCAPolicy, FlowAdministrator, SwitchingPolicy and
SwitchingShield, fuzzed actions for SwitchingShield, fuzzed bytes of administrator files.

A few dozen examples per property keep the CI cost to seconds; ``benchmarks/fuzz_long.py`` runs the same
properties (tests/fuzzing.py) on 10,000 observations and 10,000 actions and prints the counts.
"""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from crowds import TINY, crowd_states
from fuzzing import (
    ACTIONS,
    ENV_ID,
    FuzzedCrowdEnv,
    base_observations,
    check_orca,
    check_score,
    check_shield_action,
    check_shield_observation,
    check_switching_policy,
    observations,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from stable_baselines3 import PPO
from test_administrator_files import flip_outcomes

from crowdsim.policies import ORCAPolicy
from sb3_crowdswitch import FlowAdministrator, SwitchingPolicy, SwitchingShield

torch.set_num_threads(1)
FUZZ = settings(max_examples=40, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
POOL = base_observations(per_count=2)


@pytest.fixture(scope="module")
def adm():
    return FlowAdministrator(**TINY).fit(crowd_states(200, seed=3))


@pytest.fixture(scope="module")
def model():
    return PPO("MultiInputPolicy", gym.make(ENV_ID), policy_kwargs=dict(net_arch=[8]), seed=0)


@pytest.fixture(autouse=True)
def quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fail-safe notices are expected here
        yield


@FUZZ
@given(obs=observations(POOL))
def test_orca_policy_on_fuzzed_observations(obs):
    check_orca(ORCAPolicy(), obs)


@FUZZ
@given(obs=observations(POOL))
def test_administrator_on_fuzzed_observations(adm, obs):
    check_score(adm, obs)


@FUZZ
@given(obs=observations(POOL), threshold=st.sampled_from([None, -np.inf, np.inf]))
def test_switching_policy_on_fuzzed_observations(adm, model, obs, threshold):
    check_switching_policy(SwitchingPolicy(model, adm, threshold=threshold), obs)


@FUZZ
@given(obs=observations(POOL))
def test_shield_on_fuzzed_observations(adm, obs):
    check_shield_observation(SwitchingShield(FuzzedCrowdEnv(), adm, threshold=np.inf), obs)


@pytest.fixture(scope="module")
def shields(adm):
    """The shield with the learned policy and with the fallback driving, and the bare env."""
    return {t: SwitchingShield(gym.make(ENV_ID), adm, threshold=t) for t in (-np.inf, np.inf)}, gym.make(
        ENV_ID
    )


@FUZZ
@given(action=ACTIONS, threshold=st.sampled_from([-np.inf, np.inf]))
def test_shield_on_fuzzed_actions(shields, action, threshold):
    check_shield_action(shields[0][threshold], shields[1], action)


@settings(max_examples=10, deadline=None, database=None)
@given(seed=st.integers(0, 2**16))
def test_fuzzed_administrator_file_bytes(adm, tmp_path_factory, seed):
    outcome = flip_outcomes(
        adm,
        FlowAdministrator.load,
        tmp_path_factory.mktemp("flips") / "flow.pt",
        crowd_states(8, seed=1),
        count=5,
        seed=seed,
    )
    assert outcome["changed"] == 0
