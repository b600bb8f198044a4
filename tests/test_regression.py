"""The paper's ORCA rows and the research notes' measurements (crowdnav.md §2.10) over 500 test cases."""

import numpy as np
import pytest

from crowdsim import LinearPolicy, ORCAPolicy
from crowdsim.rollout import case_seeds, rollout, summarize

SEEDS = case_seeds(500)


def _summary(policy, **env_kwargs):
    return summarize(rollout(policy, SEEDS, env_kwargs=env_kwargs))


def test_orca_circle_crossing_matches_table_ii():
    s = _summary(ORCAPolicy(), scenario="circle_crossing")
    assert s["success"] == 1.0 and s["collision"] == 0.0
    assert s["nav_time_mean"] == pytest.approx(10.02, abs=0.1)
    assert s["nav_time_std"] == pytest.approx(0.96, abs=0.1)


def test_orca_square_crossing_matches_table_i():
    s = _summary(ORCAPolicy(), scenario="square_crossing")
    assert s["success"] == 1.0 and s["collision"] == 0.0
    assert s["nav_time_mean"] == pytest.approx(8.49, abs=0.1)
    assert s["nav_time_std"] == pytest.approx(1.13, abs=0.1)


def test_straight_line_in_circle_crossing_succeeds_about_98_percent():
    s = _summary(LinearPolicy(), scenario="circle_crossing")
    assert s["success"] == pytest.approx(0.984, abs=0.01)
    assert s["nav_time_mean"] == pytest.approx(7.75)


def test_invisible_robot_orca_matches_sarls_43_percent():
    s = _summary(ORCAPolicy(), scenario="circle_crossing", robot_visible=False)
    assert s["success"] == pytest.approx(0.426, abs=0.03)
    assert s["collision"] == pytest.approx(0.568, abs=0.03)


def test_rollout_order_and_lengths():
    episodes = rollout(ORCAPolicy(), SEEDS[:20], env_kwargs={"scenario": "square_crossing"}, batch_size=7)
    assert [e.case_seed for e in episodes] == SEEDS[:20]
    for e in episodes:
        assert len(e.robot) == len(e.rewards) + 1 == round(e.time / 0.25) + 1
        assert np.all(np.isfinite(e.separations))
