import gymnasium as gym
import minari
import numpy as np
import pytest

from sb3_crowdswitch.dataset_files import episode_observations
from sb3_crowdswitch.datasets import BEHAVIORS, Behavior, collect

ENV_ID = "crowdsim/SquareCrossing-v0"


@pytest.fixture(autouse=True)
def local_minari(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))


def _arrays(dataset):
    episodes = list(dataset.iterate_episodes())
    return (
        np.concatenate([e.observations["humans"] for e in episodes]),
        np.concatenate([e.actions for e in episodes]),
        np.concatenate([e.rewards for e in episodes]),
    )


def test_collect_writes_a_local_minari_dataset_that_load_dataset_reads():
    dataset = collect(ENV_ID, 6, dataset_id="test/square/mix-v0")
    again = minari.load_dataset("test/square/mix-v0")
    assert again.total_episodes == 6 and again.total_steps == dataset.total_steps
    env = gym.make(ENV_ID)
    assert again.observation_space == env.observation_space and again.action_space == env.action_space
    meta = again.storage.metadata
    assert meta["crowdswitch_behavior"] == "default" and meta["crowdswitch_seed"] == 2000
    assert meta["crowdswitch_version"] and meta["env_spec"]
    seeds = [m["seed"] for m in again.storage.get_episode_metadata(range(6))]
    assert seeds == [2000 + k for k in range(6)]
    for episode in again.iterate_episodes():
        steps = len(episode.actions)
        assert episode.observations["robot"].shape == (steps + 1, 6)
        assert episode.terminations[-1] or episode.truncations[-1]
        assert not (episode.terminations[:-1].any() or episode.truncations[:-1].any())
        assert np.all(np.hypot(*episode.actions.T) <= 1 + 1e-6)


def test_same_arguments_same_dataset():
    a = _arrays(collect(ENV_ID, 4, dataset_id="test/a-v0"))
    b = _arrays(collect(ENV_ID, 4, dataset_id="test/b-v0"))
    c = _arrays(collect(ENV_ID, 4, dataset_id="test/c-v0", seed=3000))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])


def test_mixture_picks_one_policy_per_episode():
    dataset = collect(
        ENV_ID, 12, behavior={"weights": {"orca": 0.5, "linear": 0.5}}, dataset_id="test/mix-v0"
    )
    kinds = []
    for episode in dataset.iterate_episodes():
        straight = np.allclose(episode.actions, [1.0, 0.0])
        kinds.append(straight)
    assert any(kinds) and not all(kinds)


def test_noise_changes_actions_and_stays_in_the_box():
    clean = collect(ENV_ID, 3, behavior="linear", dataset_id="test/clean-v0")
    noisy = collect(ENV_ID, 3, behavior="noisy_linear", dataset_id="test/noisy-v0")
    assert np.allclose(_arrays(clean)[1], [1.0, 0.0])
    actions = _arrays(noisy)[1]
    assert actions.std(axis=0)[1] > 0.05 and np.all(np.abs(actions) <= 1)


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ValueError, match="unknown behavior"):
        collect(ENV_ID, 2, behavior="expert")
    with pytest.raises(ValueError, match="unknown environment"):
        collect("crowdsim/Nowhere-v0", 2)
    with pytest.raises(ValueError, match="bad dataset_id"):
        collect(ENV_ID, 2, dataset_id="no/version")
    with pytest.raises(ValueError, match="n_episodes"):
        collect(ENV_ID, 0)
    with pytest.raises(ValueError, match="weights"):
        Behavior({"sarl": 1.0})
    collect(ENV_ID, 1, dataset_id="test/once-v0")
    with pytest.raises(FileExistsError, match="overwrite"):
        collect(ENV_ID, 1, dataset_id="test/once-v0")
    assert collect(ENV_ID, 2, dataset_id="test/once-v0", overwrite=True).total_episodes == 2


def test_awac_rejects_a_dataset_from_a_different_crowd():
    from sb3_crowdswitch import AWAC

    dataset = collect(ENV_ID, 2, dataset_id="test/five-v0")
    with pytest.raises(ValueError, match="humans"):
        AWAC("MultiInputPolicy", gym.make(ENV_ID, human_num=10), dataset=dataset)


def test_default_behavior_is_documented():
    assert "default" in BEHAVIORS


def test_episode_observations_keeps_every_stored_state_with_its_episode():
    dataset = collect(ENV_ID, 3, dataset_id="test/square/states-v0")
    states, groups = episode_observations(dataset, ("humans", "mask"))
    episodes = list(dataset.iterate_episodes())
    lengths = [len(e.actions) + 1 for e in episodes]  # Minari keeps T + 1 observations
    assert states["humans"].shape[0] == states["mask"].shape[0] == len(groups) == sum(lengths)
    assert np.array_equal(groups, np.repeat(np.arange(3), lengths))
    assert np.array_equal(states["humans"], np.concatenate([e.observations["humans"] for e in episodes]))
    with pytest.raises(TypeError, match="not_a_key"):
        episode_observations(dataset, ("humans", "not_a_key"))


def test_recorded_episodes_replay_case_by_case():
    from sb3_crowdswitch.dataset_files import recorded_episodes

    dataset = collect(ENV_ID, 2, dataset_id="test/square/replay-v0", seed=2100)
    env = gym.make(ENV_ID)
    for case_seed, actions, recorded in recorded_episodes(dataset):
        obs, _ = env.reset(seed=case_seed)
        assert np.allclose(obs["humans"], recorded["humans"][0])
        for action in actions:
            obs, *_ = env.step(action)
        assert np.allclose(obs["robot"], recorded["robot"][-1], atol=1e-5)
    dataset.storage.update_metadata({"crowdswitch_seed": "2100"})
    with pytest.raises(ValueError, match="crowdswitch_seed"):
        next(recorded_episodes(minari.load_dataset("test/square/replay-v0")))
