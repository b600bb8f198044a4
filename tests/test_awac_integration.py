"""AWAC with the crowd simulator: TensorBoard logs offline, observations of the unseen scenarios."""

import gymnasium as gym
import pytest
import torch

from sb3_crowdswitch import AWAC
from sb3_crowdswitch.datasets import collect


def test_offline_training_writes_tensorboard_events(tmp_path, monkeypatch):
    pytest.importorskip("tensorboard")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    torch.set_num_threads(1)
    dataset = collect("crowdsim/SquareCrossing-v0", 3, dataset_id="test/tb-v0")
    model = AWAC(
        "MultiInputPolicy",
        gym.make("crowdsim/SquareCrossing-v0"),
        dataset=dataset,
        batch_size=16,
        tensorboard_log=str(tmp_path / "tb"),
        seed=0,
    )
    model.learn(6, log_interval=2)
    events = list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


def test_predict_ignores_observation_keys_the_policy_never_saw(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    dataset = collect("crowdsim/CircleCrossing-v0", 2, dataset_id="test/keys-v0")
    model = AWAC("MultiInputPolicy", gym.make("crowdsim/CircleCrossing-v0"), dataset=dataset, seed=0)
    pillar_obs, _ = gym.make("crowdsim/PillarCrossing-v0").reset(seed=1000)
    assert "obstacles" in pillar_obs
    plain = {k: pillar_obs[k] for k in ("robot", "humans", "mask")}
    assert (
        model.predict(pillar_obs, deterministic=True)[0] == model.predict(plain, deterministic=True)[0]
    ).all()
