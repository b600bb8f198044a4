"""AWAC: Algorithm 1, offline learning from Minari datasets, SB3 integration (callbacks, logger, save/load)."""

import copy
import json
import os
import zipfile

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv
from toy_envs import (
    MixedBanditEnv,
    ToyCrowdEnv,
    bandit_reward,
    collect_episodes,
    make_dataset,
    mixed_bandit_policy,
    noisy_goal_policy,
)

from sb3_crowdswitch import AWAC
from sb3_crowdswitch.awac.losses import awac_actor_loss, awac_weights, td_target
from sb3_crowdswitch.extractors import RelationalGraphExtractor
from sb3_crowdswitch.replay import BufferTensors

th.set_num_threads(1)

BANDIT_ID = "toy/bandit/mixed-v0"
CROWD_ID = "toy/crowd/noisy-v0"
SMALL = dict(net_arch=[32, 32])
SMALL_GRAPH = dict(net_arch=[32], features_extractor_kwargs=dict(x_dim=16, features_dim=16))


@pytest.fixture(scope="module", autouse=True)
def minari_root(tmp_path_factory):
    """A private MINARI_DATASETS_PATH holding the two datasets the tests share."""
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        bandit = MixedBanditEnv()
        make_dataset(
            BANDIT_ID,
            collect_episodes(bandit, mixed_bandit_policy, 512),
            bandit.observation_space,
            bandit.action_space,
        )
        crowd = ToyCrowdEnv()
        make_dataset(
            CROWD_ID,
            collect_episodes(crowd, noisy_goal_policy, 20),
            crowd.observation_space,
            crowd.action_space,
        )
        yield root


def crowd_model(**kwargs) -> AWAC:
    kwargs.setdefault("policy_kwargs", SMALL_GRAPH)
    kwargs.setdefault("dataset", CROWD_ID)
    return AWAC("MultiInputPolicy", ToyCrowdEnv(), batch_size=32, seed=0, **kwargs)


# ------------------------------------------------------------------------------------------------------------
# Algorithm 1
# ------------------------------------------------------------------------------------------------------------

EVAL_OBS = np.random.default_rng(1).uniform(-1, 1, (256, 2)).astype(np.float32)


def bandit_score(**kwargs) -> float:
    model = AWAC(
        "MlpPolicy",
        MixedBanditEnv(),
        dataset=BANDIT_ID,
        policy_kwargs=SMALL,
        batch_size=128,
        learning_rate=3e-3,
        seed=0,
        **kwargs,
    )
    model.learn(300)
    actions, _ = model.predict(EVAL_OBS, deterministic=True)
    return float(bandit_reward(actions).mean())


@pytest.fixture(scope="module")
def bc_score() -> float:
    # lambda -> infinity: every weight exp(W / lambda) = 1, i.e. plain behaviour cloning on the same data
    return bandit_score(awac_lambda=1e9)


@pytest.mark.parametrize(
    ("advantage", "weighting"), [("clipped", "exp"), ("unclipped", "exp"), ("clipped", "softmax")]
)
def test_advantage_weighting_beats_behaviour_cloning(bc_score, advantage, weighting):
    # Half the dataset actions are good (+0.5, reward ~1), half bad (-0.5, reward ~0): BC fits their mean
    # (reward ~0.5); AWAC up-weights the good half.
    awac = bandit_score(awac_lambda=0.1, advantage=advantage, weighting=weighting)
    assert bc_score < 0.6
    assert awac > 0.85 and awac > bc_score + 0.3


def test_weights_follow_algorithm_1():
    adv = th.tensor([[-2.0], [0.0], [0.05], [10.0]])
    clipped = awac_weights(adv, awac_lambda=0.1)
    # W = max(0, A): worse-than-policy actions keep weight exactly 1; the clamp holds without overflow
    assert th.allclose(clipped, th.tensor([[1.0], [1.0], [float(np.exp(0.5))], [100.0]]))
    huge = awac_weights(th.tensor([[1e6]]), awac_lambda=1e-3)
    assert th.isfinite(huge).all() and huge.item() == pytest.approx(100.0)
    unclipped = awac_weights(adv, awac_lambda=1.0, advantage="unclipped", max_weight=None)
    assert th.allclose(unclipped, adv.exp())
    soft = awac_weights(adv, awac_lambda=1.0, advantage="unclipped", weighting="softmax")
    assert soft.mean().item() == pytest.approx(1.0) and th.allclose(soft, 4 * th.softmax(adv, dim=0))


def test_loss_pieces_reject_the_broadcasting_trap():
    log_prob, weights = th.randn(8), th.rand(8, 1) + 0.5
    loss = awac_actor_loss(log_prob, weights)
    assert loss.item() == pytest.approx(-(log_prob * weights[:, 0]).mean().item())
    assert loss.item() != pytest.approx(-(log_prob * weights).mean().item())  # the (8, 8) broadcast
    with pytest.raises(ValueError, match="weights"):
        awac_actor_loss(log_prob, weights[:, 0])
    rewards, dones, next_q = th.randn(8, 1), th.zeros(8, 1), th.randn(8, 1)
    assert td_target(rewards, dones, next_q, 0.9).shape == (8, 1)
    with pytest.raises(ValueError, match="rewards"):
        td_target(rewards[:, 0], dones, next_q, 0.9)
    with pytest.raises(ValueError, match="next_q"):
        td_target(rewards, dones, next_q[:, 0], 0.9)


def test_gradient_step_is_per_sample():
    """A regression to (B,) x (B, 1) anywhere in the step changes these per-sample identities."""
    model = crowd_model(advantage="unclipped", awac_lambda=0.01, gamma=0.9)
    batch = model.replay_buffer.sample(64)
    assert batch.rewards.shape == batch.dones.shape == (64, 1)
    assert 0 < batch.dones.sum() < 64  # terminal and non-terminal transitions
    stats = model._gradient_step(batch)
    for key in ("target_q", "next_q", "q_values", "q_pi", "advantage", "weights", "log_prob"):
        assert stats[key].shape == (64, 1), key
    assert th.allclose(stats["target_q"], batch.rewards + 0.9 * (1 - batch.dones) * stats["next_q"])
    assert th.equal(stats["target_q"][batch.dones[:, 0] == 1], batch.rewards[batch.dones[:, 0] == 1])
    assert th.allclose(stats["advantage"], stats["q_values"] - stats["q_pi"])  # Algorithm 1's sign
    weights, log_prob = stats["weights"][:, 0], stats["log_prob"][:, 0]
    assert weights.std() > 0  # non-uniform weights, else a broadcast would give the same loss
    expected = -(log_prob * weights).mean()
    assert stats["actor_loss"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert stats["actor_loss"].item() != pytest.approx(-(log_prob[:, None] * weights[None, :]).mean().item())


def test_target_critics_start_equal_and_follow_polyak():
    model = crowd_model(tau=0.25)
    for p, q in zip(model.critic.parameters(), model.critic_target.parameters(), strict=True):
        assert th.equal(p, q)
    old_target = copy.deepcopy(model.critic_target.state_dict())
    model._gradient_step(model.replay_buffer.sample(32))
    new_critic, new_target = model.critic.state_dict(), model.critic_target.state_dict()
    for key, old in old_target.items():
        assert th.allclose(new_target[key], 0.75 * old + 0.25 * new_critic[key], atol=1e-6), key


def test_dataset_actions_have_finite_log_probs_at_the_bounds():
    model = AWAC("MlpPolicy", MixedBanditEnv(), dataset=BANDIT_ID, policy_kwargs=SMALL)
    obs = th.zeros(3, 2)
    log_prob = model.actor.log_prob(obs, th.tensor([[-1.0], [0.0], [1.0]]))
    assert log_prob.shape == (3,) and th.isfinite(log_prob).all()
    sampled = model.actor(th.zeros(1000, 2))
    assert sampled.min() >= -1 and sampled.max() <= 1


# ------------------------------------------------------------------------------------------------------------
# Datasets
# ------------------------------------------------------------------------------------------------------------


def test_dataset_fills_the_replay_buffer_exactly():
    import minari

    dataset = minari.load_dataset(CROWD_ID)
    model = crowd_model()
    buffer = model.replay_buffer
    n = dataset.total_steps
    assert buffer.full and buffer.buffer_size == n and model.dataset_ref == CROWD_ID
    episode = dataset[0]
    t = len(episode.actions)
    for key in ("robot", "humans", "mask"):
        np.testing.assert_array_equal(buffer.observations[key][:t, 0], episode.observations[key][:-1])
        np.testing.assert_array_equal(buffer.next_observations[key][:t, 0], episode.observations[key][1:])
    np.testing.assert_allclose(buffer.rewards[:t, 0], episode.rewards, rtol=1e-6)
    np.testing.assert_array_equal(buffer.dones[:t, 0], episode.terminations)
    terminal = sum(int(ep.terminations.sum()) for ep in dataset.iterate_episodes())
    truncated = sum(int(ep.truncations.sum()) for ep in dataset.iterate_episodes())
    assert buffer.dones.sum() == terminal and truncated > 0  # truncation is not terminal


def test_dataset_as_object_path_or_folder():
    import minari

    dataset = minari.load_dataset(CROWD_ID)
    assert crowd_model(dataset=dataset).dataset_ref == CROWD_ID
    data_path = dataset.spec.data_path
    for path in (data_path, os.path.dirname(data_path)):
        model = AWAC("MultiInputPolicy", ToyCrowdEnv(), dataset=path, policy_kwargs=SMALL_GRAPH)
        assert model.dataset_ref == os.path.realpath(data_path) and model.replay_buffer.full


def test_several_envs_share_the_dataset():
    model = AWAC(
        "MlpPolicy", DummyVecEnv([MixedBanditEnv] * 3), dataset=BANDIT_ID, policy_kwargs=SMALL, batch_size=16
    )
    buffer = model.replay_buffer
    assert buffer.n_envs == 3 and buffer.full and buffer.buffer_size == int(np.ceil(512 / 3))
    stored = np.sort(buffer.rewards.reshape(-1))
    assert len(np.unique(stored)) == 512  # every transition, the last row padded with repeats
    model.learn(5)


@pytest.mark.parametrize("n_envs", [1, 3])
def test_offline_minibatches_are_sb3s_batches_for_the_same_seed(n_envs):
    model = AWAC(
        "MultiInputPolicy",
        DummyVecEnv([ToyCrowdEnv] * n_envs),
        dataset=CROWD_ID,
        policy_kwargs=SMALL_GRAPH,
        batch_size=32,
    )
    buffer = model.replay_buffer
    buffer.dones[:3] = 1.0
    buffer.timeouts[:2] = 1.0  # a truncated transition is not terminal, as in SB3's sample()
    np.random.seed(7)  # noqa: NPY002  (SB3 samples with the global np.random)
    expected = buffer.sample(64)
    np.random.seed(7)  # noqa: NPY002  (SB3 samples with the global np.random)
    got = BufferTensors(buffer).sample(64)
    for field in ("actions", "dones", "rewards"):
        assert th.equal(getattr(got, field), getattr(expected, field)), field
    for part in ("observations", "next_observations"):
        for key, value in getattr(expected, part).items():
            assert th.equal(getattr(got, part)[key], value), (part, key)
    assert model._sampler().__self__.matches(buffer)
    buffer.pos = 1  # a changed buffer gets a fresh view
    assert not model._buffer_tensors.matches(buffer)


def _bandit_like(tmp_id: str, env, episodes=None, **space_overrides):
    episodes = (
        episodes if episodes is not None else collect_episodes(env, lambda o, r: env.action_space.sample(), 4)
    )
    obs_space = space_overrides.get("observation_space", env.observation_space)
    act_space = space_overrides.get("action_space", env.action_space)
    return make_dataset(tmp_id, episodes, obs_space, act_space)


class WideBanditEnv(MixedBanditEnv):
    action_space = spaces.Box(-2.0, 2.0, (1,), np.float32)


def test_dataset_actions_are_scaled_like_sb3():
    env = WideBanditEnv()
    episodes = collect_episodes(env, lambda o, r: np.array([1.0], np.float32), 3)
    _bandit_like("toy/bandit/wide-v0", env, episodes)
    model = AWAC("MlpPolicy", env, dataset="toy/bandit/wide-v0", policy_kwargs=SMALL)
    np.testing.assert_allclose(model.replay_buffer.actions[:, 0, 0], 0.5)  # 1.0 in [-2, 2] -> 0.5 in [-1, 1]
    actions, _ = model.predict(EVAL_OBS, deterministic=True)
    assert np.abs(actions).max() <= 2.0


def test_mismatched_spaces_are_named():
    with pytest.raises(ValueError, match="observation_space.*Dict.*Box"):
        AWAC("MultiInputPolicy", ToyCrowdEnv(), dataset=BANDIT_ID)
    wide = MixedBanditEnv()
    episodes = collect_episodes(wide, lambda o, r: np.zeros(2, np.float32), 2)
    _bandit_like(
        "toy/bandit/two-actions-v0", wide, episodes, action_space=spaces.Box(-1, 1, (2,), np.float32)
    )
    with pytest.raises(ValueError, match=r"action_space: env shape \(1,\), dataset shape \(2,\)"):
        AWAC("MlpPolicy", MixedBanditEnv(), dataset="toy/bandit/two-actions-v0")
    small_crowd = ToyCrowdEnv(max_humans=3)
    _bandit_like("toy/crowd/three-v0", small_crowd, collect_episodes(small_crowd, noisy_goal_policy, 2))
    with pytest.raises(
        ValueError, match=r"observation_space\['humans'\]: env shape \(5, 7\), dataset shape \(3, 7\)"
    ):
        AWAC("MultiInputPolicy", ToyCrowdEnv(), dataset="toy/crowd/three-v0")


@pytest.mark.parametrize("field", ["rewards", "observations", "actions"])
def test_nan_in_the_data_is_rejected(field):
    env = ToyCrowdEnv()
    episodes = collect_episodes(env, noisy_goal_policy, 3)
    if field == "rewards":
        episodes[1].rewards[2] = float("nan")
    elif field == "observations":
        episodes[1].observations["humans"][-1, 0, 0] = float("inf")
    else:
        episodes[1].actions[0, 1] = float("nan")
    _bandit_like(f"toy/crowd/nan-{field}-v0", env, episodes)
    with pytest.raises(ValueError, match=f"{field}.*NaN or inf.*episode 1"):
        AWAC("MultiInputPolicy", env, dataset=f"toy/crowd/nan-{field}-v0")


def test_missing_or_unreadable_datasets(tmp_path):
    with pytest.raises(FileNotFoundError, match="toy/nothing-v0"):
        AWAC("MlpPolicy", MixedBanditEnv(), dataset="toy/nothing-v0")
    with pytest.raises(FileNotFoundError, match="no-such-dir"):
        AWAC("MlpPolicy", MixedBanditEnv(), dataset=tmp_path / "no-such-dir")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a readable Minari dataset"):
        AWAC("MlpPolicy", MixedBanditEnv(), dataset=str(tmp_path / "empty"))
    with pytest.raises(TypeError, match="dataset must be"):
        AWAC("MlpPolicy", MixedBanditEnv(), dataset=3)


def test_offline_learning_needs_data_and_an_env():
    model = AWAC("MlpPolicy", MixedBanditEnv(), policy_kwargs=SMALL)
    with pytest.raises(ValueError, match="no data"):
        model.learn(10)
    with pytest.raises(ValueError, match="names no environment"):  # this dataset stores no env spec
        AWAC("MlpPolicy", None, dataset=BANDIT_ID)


@pytest.mark.parametrize(
    "kwargs", [dict(awac_lambda=0.0), dict(advantage="eq6"), dict(weighting="rank"), dict(max_weight=-1.0)]
)
def test_bad_hyperparameters(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        AWAC("MlpPolicy", MixedBanditEnv(), **kwargs)


def test_bad_observations_are_clear_errors():
    model = crowd_model()
    obs, _ = ToyCrowdEnv().reset(seed=0)
    with pytest.raises(ValueError, match=r"observation\['humans'\] has shape \(3, 7\)"):
        model.predict({**obs, "humans": obs["humans"][:3]})
    with pytest.raises(ValueError, match=r"missing \['mask'\]"):
        model.predict({"robot": obs["robot"], "humans": obs["humans"]})
    with pytest.raises(ValueError, match=r"observation\['robot'\] holds NaN"):
        model.predict({**obs, "robot": np.full(6, np.nan, np.float32)})
    # NaN in a padded human row is ignored (the row has no influence), as in a real valid observation
    padded = {k: v.copy() for k, v in obs.items()}
    padded["mask"][:] = 0.0
    padded["humans"][:] = np.nan
    assert np.isfinite(model.predict(padded, deterministic=True)[0]).all()


# ------------------------------------------------------------------------------------------------------------
# SB3 integration
# ------------------------------------------------------------------------------------------------------------


def test_multi_input_policy_defaults_to_the_graph_extractor():
    model = crowd_model(policy_kwargs=dict(net_arch=[32]))
    assert isinstance(model.actor.features_extractor, RelationalGraphExtractor)
    assert all(isinstance(e, RelationalGraphExtractor) for e in model.critic.extractors)


def test_deterministic_action_is_the_distributions_clipped_mean_and_draws_nothing():
    model = crowd_model(policy_kwargs=dict(net_arch=[32]))
    obs = model.policy.obs_to_tensor(model.observation_space.sample())[0]
    with th.no_grad():
        mean = th.clamp(model.actor.distribution(obs).mean, -1.0, 1.0)
        state = th.random.get_rng_state()
        assert th.equal(model.actor(obs, deterministic=True), mean)
        assert th.equal(model.actor.deterministic_action(obs), mean)
        assert th.equal(th.random.get_rng_state(), state)  # the sampling path alone draws


class CountSteps(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.seen: list[int] = []

    def _on_step(self) -> bool:
        self.seen.append(self.model.num_timesteps)
        return True


def test_learn_counts_gradient_steps_with_callbacks_logger_and_progress_bar(tmp_path):
    model = crowd_model()
    model.set_logger(configure(str(tmp_path), ["csv"]))
    counter = CountSteps()
    model.learn(20, callback=counter, log_interval=10, progress_bar=True)
    assert counter.seen == list(range(1, 21)) and model.num_timesteps == 20 and model._n_updates == 20
    assert model.env.envs[0].unwrapped.t == 0  # reset by learn(), never stepped
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("train/actor_loss", "train/critic_loss", "train/mean_weight", "train/q_values", "time/fps"):
        assert key in header, key


def test_eval_callback_saves_the_best_model(tmp_path):
    model = crowd_model()
    eval_callback = EvalCallback(
        Monitor(ToyCrowdEnv()),
        n_eval_episodes=2,
        eval_freq=10,
        best_model_save_path=str(tmp_path),
        log_path=str(tmp_path),
    )
    model.learn(30, callback=eval_callback)
    assert np.load(tmp_path / "evaluations.npz")["timesteps"].tolist() == [10, 20, 30]
    best = AWAC.load(tmp_path / "best_model.zip")
    obs, _ = ToyCrowdEnv().reset(seed=3)
    assert best.predict(obs, deterministic=True)[0].shape == (2,)


def test_save_load_gives_identical_actions_and_references_the_dataset(tmp_path):
    model = crowd_model()
    model.learn(10)
    model.save(tmp_path / "awac.zip")
    with zipfile.ZipFile(tmp_path / "awac.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["dataset_ref"] == CROWD_ID
    assert "_dataset" not in data and "replay_buffer" not in data
    assert (tmp_path / "awac.zip").stat().st_size < 500_000

    env = ToyCrowdEnv()
    batch = [env.reset(seed=s)[0] for s in range(8)]
    obs = {k: np.stack([o[k] for o in batch]) for k in batch[0]}
    expected, _ = model.predict(obs, deterministic=True)
    for loaded in (AWAC.load(tmp_path / "awac.zip"), AWAC.load(tmp_path / "awac.zip", env=ToyCrowdEnv())):
        np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], expected)
    # training resumes from the referenced dataset, reloaded lazily
    loaded = AWAC.load(tmp_path / "awac.zip", env=ToyCrowdEnv())
    assert not (loaded.replay_buffer.full or loaded.replay_buffer.pos)
    loaded.learn(5)
    assert loaded.replay_buffer.full and loaded.num_timesteps == 5


def test_online_fine_tuning_after_offline_training():
    model = crowd_model()
    model.learn(10)
    n = model.replay_buffer.buffer_size
    model.set_online(buffer_size=n + 100)
    assert not model.offline and model.replay_buffer.pos == n and not model.replay_buffer.full
    model.learn(40, reset_num_timesteps=False)
    assert model.num_timesteps == 50 and model.replay_buffer.pos == n + 40
    assert model._n_updates == 10 + 40  # train_freq=1, gradient_steps=1
    assert model._episode_num > 0


def test_online_from_scratch():
    model = AWAC(
        "MlpPolicy", MixedBanditEnv(), offline=False, policy_kwargs=SMALL, batch_size=16, learning_starts=8
    )
    model.learn(30)
    assert model.replay_buffer.pos == 30 and model._n_updates > 0
