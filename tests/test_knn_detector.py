"""KNNDetector: the k-nearest-neighbour familiarity baseline with the administrator's interface."""

import numpy as np
import pytest

from sb3_crowdswitch.knn_detector import KNNDetector


def _states(rng, n, spread=1.0, shift=0.0, humans=3):
    """Stacked crowd observations: pedestrians around (2 + shift, 0) walking at about 1 m/s."""
    rows = np.zeros((n, humans, 7), dtype=np.float32)
    rows[..., 0] = 2.0 + shift + spread * rng.normal(size=(n, humans))
    rows[..., 1] = spread * rng.normal(size=(n, humans))
    rows[..., 2] = -1.0 + 0.1 * rng.normal(size=(n, humans))
    rows[..., 4], rows[..., 6] = 0.3, 0.6
    rows[..., 5] = np.hypot(rows[..., 0], rows[..., 1])
    return {"humans": rows, "mask": np.ones((n, humans), dtype=np.float32)}


def test_unfamiliar_states_score_higher_and_the_threshold_holds_its_false_alarms():
    rng = np.random.default_rng(0)
    detector = KNNDetector(k=3, sensing_radius=None, false_alarm=0.1).fit(_states(rng, 800))
    familiar = detector.score(_states(rng, 400))
    odd = _states(rng, 400, shift=0.0)
    odd["humans"][:, 0, 2] = 1.5  # one pedestrian walking away fast: nothing like it in training
    unfamiliar = detector.score(odd)
    assert np.mean(unfamiliar) > np.mean(familiar)
    assert 0.02 < np.mean(familiar > detector.threshold) < 0.25
    assert np.mean(unfamiliar > detector.threshold) > 0.5
    single = detector.score({k: v[0] for k, v in odd.items()})
    assert isinstance(single, np.float64) and single == pytest.approx(unfamiliar[0])


def test_match_rate_sensing_radius_empty_nonfinite_and_obstacles():
    rng = np.random.default_rng(1)
    detector = KNNDetector(k=2, sensing_radius=4.0).fit(_states(rng, 300))
    states = _states(rng, 200)
    detector.match_rate(states, 0.3)
    assert np.mean(detector.score(states) > detector.threshold) == pytest.approx(0.3, abs=0.02)
    far = _states(rng, 1)
    far["humans"][0, :, 0] = 50.0  # nobody within 4 m: empty, familiar
    assert detector.score(far)[0] == -np.inf
    broken = _states(rng, 1)
    broken["humans"][0, 0, 0] = np.nan
    assert np.isnan(detector.score(broken)[0])
    walled = {**_states(rng, 1), "obstacles": np.array([[[1.0, -1.0, 1.0, 1.0]]], dtype=np.float32)}
    walled["obstacle_mask"] = np.ones((1, 1), dtype=np.float32)
    assert detector.score(walled)[0] == np.inf


def test_bad_arguments_and_unfitted_use():
    with pytest.raises(ValueError, match="k must"):
        KNNDetector(k=0)
    with pytest.raises(ValueError, match="features"):
        KNNDetector(features="polar")
    with pytest.raises(ValueError, match="sensing_radius"):
        KNNDetector(sensing_radius=-1.0)
    with pytest.raises(RuntimeError, match="fit"):
        KNNDetector().score(_states(np.random.default_rng(2), 2))
    with pytest.raises(ValueError, match="rate"):
        KNNDetector().match_rate(_states(np.random.default_rng(2), 2), 1.5)
