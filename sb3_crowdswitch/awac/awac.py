"""Advantage Weighted Actor-Critic (AWAC) for offline RL, as an SB3 ``OffPolicyAlgorithm``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import get_parameters_by_name, polyak_update
from torch.nn import functional as F

from sb3_crowdswitch.awac.losses import (
    awac_actor_loss,
    awac_weights,
    batch_statistics,
    check_hyperparameters,
    td_target,
)
from sb3_crowdswitch.awac.policies import (
    Actor,
    AWACPolicy,
    Critic,
    MlpPolicy,
    MultiInputPolicy,
    check_observation,
)
from sb3_crowdswitch.dataset_files import env_id_of, load_transitions, make_dataset_env, open_dataset
from sb3_crowdswitch.replay import BufferTensors, buffer_capacity, fill_buffer, sampler, scale_dataset_actions

SelfAWAC = TypeVar("SelfAWAC", bound="AWAC")

# Room for online transitions when fine-tuning and no buffer_size was given (SB3's default buffer size).
DEFAULT_ONLINE_BUFFER_SIZE = 1_000_000
# Offline learn(): dump the logger every this many gradient steps unless log_interval is given.
DEFAULT_OFFLINE_LOG_INTERVAL = 1000


class AWAC(OffPolicyAlgorithm):
    """
    Advantage Weighted Actor-Critic (AWAC), offline first, with optional online fine-tuning.

    Paper: Nair et al., "AWAC: Accelerating Online Reinforcement Learning with Offline Datasets" (2020,
    https://arxiv.org/abs/2006.09359); this follows Algorithm 1 of Matsumoto et al., "Crowd-Aware Robot Navigation
    with Switching Between Learning-Based and Rule-Based Methods Using Normalizing Flows". Each gradient step:

    1. ``a' ~ pi(.|s')``, ``y = r + gamma (1 - done) min_i Q'_i(s', a')`` (the paper omits ``(1 - done)``;
       goal and collision are terminal), and each critic minimises ``mean_B (Q_i(s, a) - y)^2``;
    2. ``a_hat ~ pi(.|s)``, ``W = max(0, min_i Q_i(s, a) - min_i Q_i(s, a_hat))`` with the updated critics.
       This is Algorithm 1's sign (the advantage of the dataset action). The paper's eq. (6) writes the
       difference the other way round, ``min Q(s, pi) - min Q(s, a)``, which would up-weight dataset actions
       that are *worse* than the policy; we take eq. (6) for a typo;
    3. the actor minimises ``-mean_B[log pi(a|s) * min(exp(W / lambda), max_weight)]``, weight detached;
    4. polyak update of the target critics, ``phi' <- (1 - tau) phi' + tau phi`` (the paper's ``rho = 1 - tau``).

    ``advantage="unclipped"`` uses ``W = A`` (the original AWAC and CORL); ``weighting="softmax"`` uses
    ``B * softmax_batch(W / lambda)`` (Nair et al.'s rlkit code and d3rlpy). With the clipped advantage every
    weight is >= 1: worse-than-policy actions keep plain behaviour-cloning weight 1, and a large ``lambda`` is
    plain behaviour cloning.

    Offline mode (the default): ``learn(total_timesteps)`` does ``total_timesteps`` gradient steps on the replay
    buffer filled from ``dataset`` -- no env interaction. ``num_timesteps`` counts gradient steps; callbacks'
    ``on_step`` runs after each one (so ``EvalCallback(eval_freq=...)`` counts gradient steps) and the env is used
    only for its spaces and by callbacks. Online mode (``offline=False`` or :meth:`set_online`): ``learn`` is
    SB3's off-policy loop (collect ``train_freq`` steps, then ``gradient_steps`` updates) and the dataset, if
    any, stays in the replay buffer, as in AWAC's offline-to-online fine-tuning.

    The dataset is never pickled: a saved model stores its id or path (``dataset_ref``) and reloads it on the
    first offline ``learn()`` or :meth:`set_online`; ``predict()`` needs no dataset.

    :param policy: The policy model to use (``MlpPolicy``, ``MultiInputPolicy``; on the crowd observation space
        ``MultiInputPolicy`` uses :class:`~sb3_crowdswitch.extractors.RelationalGraphExtractor` by default)
    :param env: The environment: its spaces must equal the dataset's. It is not stepped in offline mode, but
        callbacks (evaluation, progress bar) use it. ``None`` with a dataset: the env the dataset names, built
        from our registry (a ``crowdsim`` id; the dataset's stored entry point is never imported, see
        :func:`~sb3_crowdswitch.dataset_files.make_dataset_env`)
    :param dataset: A ``minari.MinariDataset``, a local Minari dataset id (``minari.load_dataset``) or a path to
        a dataset folder. Observations, actions, rewards, terminations (truncation is not terminal) and next
        observations are copied into the replay buffer once; actions are clipped to the action Box and scaled
        to [-1, 1] as SB3 stores them. A dataset whose metadata would make Minari build an env is refused
        (:func:`~sb3_crowdswitch.dataset_files.open_dataset`).
    :param learning_rate: learning rate for the actor and critic Adam optimisers (3e-4: CORL, d3rlpy, rlkit),
        it can be a function of the current progress remaining (from 1 to 0)
    :param buffer_size: replay buffer capacity (transitions). ``None``: the dataset size in offline mode, the
        dataset size + 1e6 in online mode. A given size is raised to the dataset size if that is larger.
    :param learning_starts: online mode: steps to collect before training starts (0: the buffer holds the
        dataset already; with a random warm-up, SB3 samples uniform actions before that)
    :param batch_size: Minibatch size for each gradient update (256: CORL; d3rlpy/rlkit use 1024)
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1; 0.005 in all references)
    :param gamma: the discount factor (0.99 in CORL/d3rlpy/rlkit; CrowdNav's value network uses 0.9)
    :param train_freq: online mode: update the model every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: online mode: how many gradient steps after each rollout (-1: as many as env steps)
    :param awac_lambda: the temperature ``lambda`` of ``exp(W / lambda)`` (1.0: CORL's and d3rlpy's default;
        CORL's configs use 0.1-0.33, rlkit 0.5-2). Larger is closer to behaviour cloning.
    :param advantage: ``"clipped"`` (the paper: ``W = max(0, A)``) or ``"unclipped"`` (original AWAC, CORL)
    :param weighting: ``"exp"`` (the paper, CORL) or ``"softmax"`` (rlkit, d3rlpy: batch-normalised weights)
    :param max_weight: upper clamp of ``exp(W / lambda)`` (100: CORL's ``exp_adv_max``; ``None``: no clamp as in
        the paper, risky). Not applied to ``"softmax"`` weights, which are at most the batch size.
    :param allow_env_mismatch: accept a dataset collected in an env with another id than the model's env
        (the spaces must match all the same); by default that is a ValueError
    :param offline: whether ``learn()`` trains on the fixed buffer without env interaction (see :meth:`set_online`)
    :param action_noise: online mode: action noise added to the (already stochastic) policy actions
    :param replay_buffer_class: Replay buffer class (default: ``DictReplayBuffer`` for Dict observations, else
        ``ReplayBuffer``)
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation.
    :param optimize_memory_usage: memory efficient replay buffer variant (not supported with a dataset)
    :param stats_window_size: Window size for the rollout logging (online mode)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation (see :class:`AWACPolicy`)
    :param verbose: Verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: AWACPolicy
    actor: Actor
    critic: Critic
    critic_target: Critic
    replay_buffer: ReplayBuffer

    def __init__(
        self,
        policy: str | type[AWACPolicy],
        env: GymEnv | str | None,
        dataset: Any = None,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int | None = None,
        learning_starts: int = 0,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        awac_lambda: float = 1.0,
        advantage: str = "clipped",
        weighting: str = "exp",
        max_weight: float | None = 100.0,
        offline: bool = True,
        allow_env_mismatch: bool = False,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        check_hyperparameters(awac_lambda, advantage, weighting, max_weight)
        opened = open_dataset(dataset) if dataset is not None else None
        if env is None and opened is not None:
            env = make_dataset_env(opened[0])
        # with a dataset the buffer is rebuilt at the dataset's size right after setup: start it tiny
        initial_buffer_size = 1 if opened is not None else (buffer_size or DEFAULT_ONLINE_BUFFER_SIZE)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]  # None only when loading (SB3 convention)
            learning_rate,
            initial_buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
            support_multi_env=True,
        )
        self.awac_lambda = awac_lambda
        self.advantage = advantage
        self.weighting = weighting
        self.max_weight = max_weight
        self.offline = offline
        self.allow_env_mismatch = allow_env_mismatch
        # kept with the model: a loaded model has no env but still checks the datasets it is given
        self.env_id = env_id_of(self.env)
        self.dataset_ref: str | None = None
        self._requested_buffer_size = buffer_size
        self._dataset: Any = None  # the open MinariDataset; never saved (a loaded model reopens dataset_ref)
        self._buffer_tensors: BufferTensors | None = None  # offline minibatch source, rebuilt with the buffer

        if _init_setup_model:
            self._setup_model()
            if opened is not None:
                self._load_opened_dataset(*opened)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()
        # running mean/var of batch norm layers, copied to the target with tau = 1 (SB3 GH#996)
        self.batch_norm_stats = get_parameters_by_name(self.critic, ["running_"])
        self.batch_norm_stats_target = get_parameters_by_name(self.critic_target, ["running_"])

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    # ----------------------------------------------------------------------------------------------------------
    # dataset and modes
    # ----------------------------------------------------------------------------------------------------------

    def load_dataset(self, dataset: Any, allow_env_mismatch: bool | None = None) -> None:
        """
        Replace the replay buffer by one holding ``dataset`` (a ``minari.MinariDataset``, id or path).

        Raises ``ValueError`` when the dataset's spaces differ from the model's (naming what differs), when it
        was collected in an env with another id than the model's (unless ``allow_env_mismatch``), when its
        arrays hold NaN/inf or its metadata would run code, ``FileNotFoundError`` for an unknown id or a missing
        path.

        :param allow_env_mismatch: override the model's ``allow_env_mismatch`` for this dataset
        """
        self._load_opened_dataset(*open_dataset(dataset), allow_env_mismatch=allow_env_mismatch)

    def _load_opened_dataset(
        self, dataset: Any, reference: str, allow_env_mismatch: bool | None = None
    ) -> None:
        if self.optimize_memory_usage:
            raise ValueError("optimize_memory_usage=True is not supported when loading a dataset")
        allow = self.allow_env_mismatch if allow_env_mismatch is None else allow_env_mismatch
        data = load_transitions(
            dataset, reference, self.observation_space, self.action_space, self.env_id, allow
        )
        data["actions"] = scale_dataset_actions(data["actions"], self.action_space, self.policy.scale_action)
        n = len(data["rewards"])
        self.replay_buffer = self._make_buffer(self._buffer_capacity(n))
        fill_buffer(self.replay_buffer, data)
        self._dataset, self.dataset_ref = dataset, reference
        if self.verbose >= 1:
            print(f"Loaded {n} transitions from {dataset.total_episodes} episodes of {reference!r}")

    def _buffer_capacity(self, n_transitions: int) -> int:
        extra = 0 if self.offline else DEFAULT_ONLINE_BUFFER_SIZE
        return buffer_capacity(n_transitions, self._requested_buffer_size, extra, self.n_envs)

    def _make_buffer(self, capacity: int) -> ReplayBuffer:
        assert self.replay_buffer_class is not None  # set by _setup_model
        self.buffer_size = capacity
        return self.replay_buffer_class(
            capacity,
            self.observation_space,
            self.action_space,
            device=self.device,
            n_envs=self.n_envs,
            optimize_memory_usage=self.optimize_memory_usage,
            **self.replay_buffer_kwargs,
        )

    def set_online(self: SelfAWAC, buffer_size: int | None = None, keep_dataset: bool = True) -> SelfAWAC:
        """
        Switch to online fine-tuning: from now on ``learn()`` interacts with the env (SB3's off-policy loop).

        The replay buffer is rebuilt: with ``keep_dataset`` (AWAC's offline-to-online recipe) it starts with the
        dataset's transitions (reloaded from ``dataset_ref`` if needed) and online transitions are appended,
        overwriting the oldest once it is full. Use ``learn(..., reset_num_timesteps=False)`` to keep counting.
        Set ``model.offline = True`` to go back to training on the buffer alone.

        :param buffer_size: total capacity; default: the dataset size + 1e6 (or the constructor's buffer_size)
        :param keep_dataset: start the online buffer with the dataset
        """
        self.offline = False
        if buffer_size is not None:
            self._requested_buffer_size = buffer_size
        source = self._dataset if self._dataset is not None else self.dataset_ref
        if keep_dataset and source is not None:
            self.load_dataset(source)
        else:
            self.replay_buffer = self._make_buffer(self._buffer_capacity(0))
        return self

    def _ensure_offline_data(self) -> None:
        buffer = self.replay_buffer
        if buffer is not None and (buffer.full or buffer.pos > 0):
            return  # the dataset, or data the user put in the buffer
        if self.dataset_ref is None:
            raise ValueError(
                "AWAC is in offline mode but has no data: pass dataset=..., call load_dataset(), "
                "fill model.replay_buffer, or call set_online() to learn from env interaction"
            )
        self.load_dataset(self.dataset_ref)

    # ----------------------------------------------------------------------------------------------------------
    # training
    # ----------------------------------------------------------------------------------------------------------

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        sample = self._sampler()
        for _ in range(gradient_steps):
            self._record_stats(self._gradient_step(sample(batch_size)))
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _sampler(self) -> Callable[[int], ReplayBufferSamples]:
        """Offline, minibatches from tensors viewing the (fixed) buffer (:func:`~sb3_crowdswitch.replay.sampler`)."""
        if not self.offline:
            return lambda batch_size: self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
        sample, self._buffer_tensors = sampler(
            self.replay_buffer, self._vec_normalize_env, self._buffer_tensors
        )
        return sample

    def _record_stats(self, stats: dict[str, th.Tensor]) -> None:
        """Batch means (and the largest weight) into the logger, averaged until the next dump."""
        clip = self.max_weight if self.weighting == "exp" else None
        logged = batch_statistics(stats, clip)
        # one device->host copy per step rather than one per value
        for key, value in zip(logged, th.stack(list(logged.values())).tolist(), strict=True):
            self.logger.record_mean(f"train/{key}", value)

    def _gradient_step(self, replay_data: ReplayBufferSamples) -> dict[str, th.Tensor]:
        """One step of Algorithm 1 on a batch; returns detached per-sample tensors ``(B, 1)`` and the losses."""
        obs, actions, next_obs = replay_data.observations, replay_data.actions, replay_data.next_observations
        discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

        # Algorithm 1 l.5-7: critics towards y = r + gamma (1 - done) min_i Q'_i(s', a'), a' ~ pi(.|s')
        with th.no_grad():
            next_actions = self.actor(next_obs, deterministic=False)
            next_q = self.critic_target.min_q(next_obs, next_actions)
            target_q = td_target(replay_data.rewards, replay_data.dones, next_q, discounts)
        current_q = self.critic(obs, actions)
        critic_loss = sum(F.mse_loss(q, target_q) for q in current_q)
        assert isinstance(critic_loss, th.Tensor)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()
        self.critic.optimizer.step()

        # l.8-9: W from the updated critics; one actor pass gives a_hat (no grad) and log pi(a|s)
        dist = self.actor.distribution(obs)
        with th.no_grad():
            pi_actions = th.clamp(dist.sample(), -1.0, 1.0)
            q_data, q_pi = self.critic.min_q_pair(obs, actions, pi_actions)
            advantages = q_data - q_pi
            weights = awac_weights(
                advantages, self.awac_lambda, self.advantage, self.weighting, self.max_weight
            )
        # l.10: weighted maximum likelihood of the dataset actions
        log_prob = dist.log_prob(actions).sum(dim=-1).reshape(-1, 1)
        actor_loss = awac_actor_loss(log_prob, weights)
        self.actor.optimizer.zero_grad()
        actor_loss.backward()
        self.actor.optimizer.step()

        # l.11: polyak averaging of the target critics
        # SB3's polyak_update, target <- (1 - tau) target + tau param, as two fused multi-tensor ops
        with th.no_grad():
            targets = list(self.critic_target.parameters())
            th._foreach_mul_(targets, 1.0 - self.tau)
            th._foreach_add_(targets, list(self.critic.parameters()), alpha=self.tau)
        polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
        return {
            "actor_loss": actor_loss.detach(),
            "critic_loss": critic_loss.detach(),
            "target_q": target_q,
            "next_q": next_q,
            "q_values": q_data,
            "q_pi": q_pi,
            "advantage": advantages,
            "weights": weights,
            "log_prob": log_prob.detach(),
            "std": dist.stddev.detach().mean(dim=-1, keepdim=True),
        }

    def learn(
        self: SelfAWAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = None,
        tb_log_name: str = "AWAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfAWAC:
        """
        Offline mode: ``total_timesteps`` gradient steps on the replay buffer (no env interaction), logging
        every ``log_interval`` gradient steps (default 1000). Online mode: SB3's off-policy ``learn`` with
        ``total_timesteps`` env steps and ``log_interval`` in episodes (default 4).
        """
        if not self.offline:
            return super().learn(
                total_timesteps,
                callback=callback,
                log_interval=4 if log_interval is None else log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        self._ensure_offline_data()
        log_interval = DEFAULT_OFFLINE_LOG_INTERVAL if log_interval is None else log_interval
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            self.train(gradient_steps=1, batch_size=self.batch_size)
            self.num_timesteps += 1
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval > 0 and self.num_timesteps % log_interval == 0:
                self.dump_logs()
        callback.on_training_end()
        return self

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``, after checking the observation's keys, shapes and values (clear ValueErrors).

        Keys the policy was not trained on are ignored: the unseen obstacle scenarios add ``obstacles`` /
        ``obstacle_mask`` to the crowd observation, which a policy trained in open space never sees.
        """
        check_observation(observation, self.observation_space)
        if isinstance(observation, dict) and isinstance(self.observation_space, spaces.Dict):
            observation = {key: observation[key] for key in self.observation_space.spaces}
        return super().predict(observation, state, episode_start, deterministic)

    def _excluded_save_params(self) -> list[str]:
        # the dataset is referenced by dataset_ref, never pickled (the replay buffer is excluded by SB3)
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "critic_target",
            "_dataset",
            "_buffer_tensors",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer"], []
