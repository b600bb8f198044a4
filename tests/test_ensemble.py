"""FlowEnsemble: members, calibration split, mean score, persistence, and use behind the shield."""

import math

import numpy as np
import pytest
import torch
from crowds import TINY, assert_round_trip, crowd_states, row

from sb3_crowdswitch import FlowAdministrator, FlowEnsemble, SwitchingPolicy
from sb3_crowdswitch.flows import load_administrator, make_administrator

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ensemble() -> FlowEnsemble:
    return FlowEnsemble(3, seed=5, false_alarm=0.1, exit_false_alarm=0.3, **TINY).fit(
        crowd_states(400, seed=1)
    )


def test_members_differ_by_seed_and_never_see_the_calibration_states(ensemble):
    assert [flow.seed for flow in ensemble.flows] == [5, 6, 7]
    held = round(0.25 * 400)
    assert all(flow.fit_info_["states"] == 400 - held for flow in ensemble.flows)
    assert len(ensemble.calibration_) == 3 and all(len(s["count"]) == held for s in ensemble.calibration_)
    probe = crowd_states(6, seed=2)
    scores = [flow.score(probe) for flow in ensemble.flows]
    assert not np.allclose(scores[0], scores[1])  # different fits


def test_score_is_the_members_mean_and_thresholds_are_calibrated(ensemble):
    probe = crowd_states(9, seed=3)
    members = np.mean([flow.score(probe) for flow in ensemble.flows], axis=0)
    np.testing.assert_array_equal(ensemble.score(probe), members)  # the observation is read once for all
    single = ensemble.score(row(probe, 0))
    assert isinstance(single, float) and single == members[0]
    # split conformal on the held-out states: at most the false-alarm share of them is above
    calibration = np.mean(
        [f.scores_of(s) for f, s in zip(ensemble.flows, ensemble.calibration_, strict=True)],
        axis=0,
    )
    assert np.mean(calibration > ensemble.threshold) <= 0.1
    assert (
        np.mean(calibration > ensemble.exit_threshold) <= 0.3 and ensemble.exit_threshold < ensemble.threshold
    )
    assert ensemble.min_dwell == ensemble.flows[0].min_dwell
    empty = {k: v.copy() for k, v in row(probe, 1).items()}
    empty["mask"][:] = 0.0
    assert ensemble.score(empty) == -math.inf  # the members' empty-crowd rule carries through
    broken = {k: v.copy() for k, v in probe.items()}
    broken["humans"][2, 0, 0] = np.nan
    assert np.isnan(ensemble.score(broken)[2])


def test_configure_shares_the_flows_and_moves_the_thresholds(ensemble):
    strict = ensemble.configure(false_alarm=0.02, exit_false_alarm=None)
    assert strict.threshold > ensemble.threshold and strict.exit_threshold == strict.threshold
    assert all(a.flow is b.flow for a, b in zip(strict.flows, ensemble.flows, strict=True))
    assert ensemble.false_alarm == 0.1  # the original is untouched


def test_save_load_and_load_administrator(ensemble, tmp_path):
    path = tmp_path / "ensemble.pt"
    assert_round_trip(ensemble, FlowEnsemble.load, path, crowd_states(8, seed=4))
    assert isinstance(load_administrator(path), FlowEnsemble)
    single = tmp_path / "single.pt"
    ensemble.flows[0].save(single)
    assert isinstance(load_administrator(single), FlowAdministrator)
    with pytest.raises(ValueError, match="not a FlowAdministrator file"):
        FlowAdministrator.load(path)
    with pytest.raises(FileNotFoundError, match="no FlowAdministrator or FlowEnsemble file"):
        load_administrator(tmp_path / "missing.pt")
    blob = torch.load(path, weights_only=True)
    del blob["flows"][1]
    torch.save(blob, tmp_path / "damaged.pt")
    with pytest.raises(ValueError, match="damaged FlowEnsemble"):
        load_administrator(tmp_path / "damaged.pt")
    with pytest.raises(RuntimeError, match="fit"):
        FlowEnsemble(2, **TINY).save(tmp_path / "unfitted.pt")


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="members >= 2"):
        FlowEnsemble(1)
    with pytest.raises(ValueError, match="calibration_fraction"):
        FlowEnsemble(2, calibration_fraction=1.0)
    with pytest.raises(RuntimeError, match="not fitted"):
        FlowEnsemble(2, **TINY).score(crowd_states(2))
    assert isinstance(make_administrator(**TINY), FlowAdministrator)
    made = make_administrator(members=2, seed=4, setting="local", **{k: v for k, v in TINY.items()})
    assert isinstance(made, FlowEnsemble) and made.seed == 4 and made.flows[1].sensing_radius == 4.0


def test_switching_policy_takes_an_ensemble(ensemble):
    class Forward:
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            n = len(observation["humans"]) if np.ndim(observation["humans"]) == 3 else 1
            return np.tile([1.0, 0.0], (n, 1)).astype(np.float32), state

    obs = crowd_states(12, seed=6)
    policy = SwitchingPolicy(Forward(), ensemble)
    policy.predict(obs)
    np.testing.assert_array_equal(policy.last_active, ensemble.score(obs) > ensemble.threshold)
    assert policy.switch.min_dwell == ensemble.min_dwell
