"""Policies for AWAC: a Gaussian actor and twin critics, each with its own features extractor."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    create_mlp,
    get_actor_critic_arch,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn
from torch.distributions import Normal

from sb3_crowdswitch.extractors import RelationalGraphExtractor, is_crowd_observation_space

# The std of an action in [-1, 1] has no use above 1; exp(-6) ~ 2.5e-3 keeps log-probs of dataset actions
# bounded (rlkit / d3rlpy AWAC: log-std in [-6, 0]).
LOG_STD_MIN = -6.0
LOG_STD_MAX = 0.0


def check_observation(observation: Any, observation_space: spaces.Space) -> None:
    """
    Raise a ValueError naming the key when an observation (single or batched) does not fit the space or holds
    NaN/inf. Padded rows of the crowd observation (``mask == 0``) may hold anything: they have no influence.
    """
    subspaces = observation_space.spaces if isinstance(observation_space, spaces.Dict) else None
    if subspaces is None:
        if isinstance(observation_space, spaces.Box):
            _check_finite("observation", np.asarray(observation))
        return
    if not isinstance(observation, dict):
        raise ValueError(
            f"Expected a dict observation with keys {list(subspaces)}, got {type(observation).__name__}"
        )
    missing = sorted(set(subspaces) - set(observation))
    if missing:
        raise ValueError(f"Observation is missing {missing} (expected keys {list(subspaces)})")
    values = {key: np.asarray(observation[key]) for key in subspaces}
    for key, sub in subspaces.items():
        shape = values[key].shape
        if isinstance(sub, spaces.Box) and shape != sub.shape and shape[1:] != sub.shape:
            raise ValueError(
                f"observation[{key!r}] has shape {shape}, expected {sub.shape} or (n_env, *{sub.shape})"
            )
    padded = None
    if is_crowd_observation_space(observation_space):
        padded = values["mask"] <= 0.5
    for key, sub in subspaces.items():
        if isinstance(sub, spaces.Box):
            value = values[key]
            if key == "humans" and padded is not None:
                value = np.where(padded[..., None], 0.0, value)
            _check_finite(f"observation[{key!r}]", value)


def _check_finite(name: str, value: np.ndarray) -> None:
    if np.issubdtype(value.dtype, np.floating) and not np.isfinite(value).all():
        raise ValueError(f"{name} holds NaN or inf values")


class Actor(BasePolicy):
    """
    Gaussian actor for AWAC: ``pi(a|s) = N(mu(s), diag(sigma(s)^2))`` without tanh squashing.

    The mean is bounded by ``tanh`` and the log-std by a sigmoid into ``[log_std_min, log_std_max]``
    (as rlkit's and d3rlpy's AWAC, which use a state-independent log-std; here it is state dependent, and the
    paper's actor "outputs the mean and variance"). Because the Gaussian itself is not squashed, the
    log-likelihood of any dataset action in ``[-1, 1]`` is finite -- bounds included, where a tanh-squashed
    Gaussian would need ``atanh(+-1) = +-inf``. Sampled actions are clipped to ``[-1, 1]``; the deterministic
    action is the mean. Actions are in SB3's scaled space; ``predict()`` maps them to the Box bounds.

    :param observation_space: Observation space
    :param action_space: Action space (a Box)
    :param net_arch: Hidden layer sizes after the features extractor
    :param features_extractor: Network to extract features
    :param features_dim: Number of features
    :param activation_fn: Activation function
    :param log_std_min: Lower bound of the log standard deviation
    :param log_std_max: Upper bound of the log standard deviation
    :param normalize_images: Whether to normalize images or not, dividing by 255.0
    """

    action_space: spaces.Box

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
        normalize_images: bool = True,
    ) -> None:
        # squash_output=True makes predict() unscale [-1, 1] to the Box bounds (outputs are kept in [-1, 1]).
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
            squash_output=True,
        )
        if not log_std_min < log_std_max:
            raise ValueError(f"log_std_min ({log_std_min}) must be < log_std_max ({log_std_max})")
        self.net_arch = net_arch
        self.features_dim = features_dim
        self.activation_fn = activation_fn
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        action_dim = get_action_dim(self.action_space)
        self.latent_pi = nn.Sequential(*create_mlp(features_dim, -1, net_arch, activation_fn))
        last_dim = net_arch[-1] if len(net_arch) > 0 else features_dim
        self.mu = nn.Linear(last_dim, action_dim)
        self.log_std = nn.Linear(last_dim, action_dim)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                features_dim=self.features_dim,
                activation_fn=self.activation_fn,
                log_std_min=self.log_std_min,
                log_std_max=self.log_std_max,
                features_extractor=self.features_extractor,
            )
        )
        return data

    def distribution(self, obs: PyTorchObs) -> Normal:
        """The action distribution ``N(mu(s), sigma(s))`` (per action dimension)."""
        latent = self.latent_pi(self.extract_features(obs, self.features_extractor))
        mean = th.tanh(self.mu(latent))
        log_std = self.log_std_min + (self.log_std_max - self.log_std_min) * th.sigmoid(self.log_std(latent))
        # the parameters are finite and positive by construction: skip torch.distributions' argument checks
        return Normal(mean, log_std.exp(), validate_args=False)

    def log_prob(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """``log pi(a|s)`` of (scaled) actions, summed over action dimensions: shape ``(B,)``."""
        return self.distribution(obs).log_prob(actions).sum(dim=-1)

    def deterministic_action(self, obs: PyTorchObs) -> th.Tensor:
        """The distribution's mean, clipped to [-1, 1]: :meth:`distribution`'s ``mu`` head alone (its ``log_std``
        head does not change the mean, so a deterministic action skips it)."""
        latent = self.latent_pi(self.extract_features(obs, self.features_extractor))
        return th.clamp(th.tanh(self.mu(latent)), -1.0, 1.0)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if deterministic:
            return self.deterministic_action(obs)
        return th.clamp(self.distribution(obs).sample(), -1.0, 1.0)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self(observation, deterministic)


class Critic(BaseModel):
    """
    ``n_critics`` Q-networks ``Q_i(s, a)``, each with **its own** features extractor.

    Unlike SB3's ``ContinuousCritic`` (where all Q-networks share one extractor), every Q-network here owns a
    features extractor, as the paper gives each network its own graph network; independent twins also keep the
    min-double-Q estimate from sharing one representation's errors.

    :param observation_space: Observation space
    :param action_space: Action space
    :param net_arch: Hidden layer sizes of each Q-network after its features extractor
    :param features_extractor_class: Features extractor class (one instance per Q-network)
    :param features_extractor_kwargs: Keyword arguments for the features extractor
    :param activation_fn: Activation function
    :param normalize_images: Whether to normalize images or not, dividing by 255.0
    :param n_critics: Number of Q-networks
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
        )
        action_dim = get_action_dim(self.action_space)
        self.n_critics = n_critics
        self.extractors = nn.ModuleList()
        self.q_networks = nn.ModuleList()
        for _ in range(n_critics):
            extractor = self.make_features_extractor()
            self.extractors.append(extractor)
            q_net = create_mlp(extractor.features_dim + action_dim, 1, net_arch, activation_fn)
            self.q_networks.append(nn.Sequential(*q_net))

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        """One ``(B, 1)`` tensor per Q-network."""
        return tuple(
            q_net(th.cat([self.extract_features(obs, extractor), actions], dim=1))
            for extractor, q_net in zip(self.extractors, self.q_networks, strict=True)
        )

    def min_q(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """``min_i Q_i(s, a)``, shape ``(B, 1)``."""
        return th.min(th.cat(self(obs, actions), dim=1), dim=1, keepdim=True).values

    def features(self, obs: PyTorchObs, repeat: int = 1) -> tuple[th.Tensor, ...]:
        """Each Q-network's features of ``obs``, every row repeated ``repeat`` times as a block
        (``[f; f]`` for 2): the features of one state serve several actions."""
        return tuple(self.extract_features(obs, extractor).repeat(repeat, 1) for extractor in self.extractors)

    def min_q_from_features(self, features: tuple[th.Tensor, ...], actions: th.Tensor) -> th.Tensor:
        """``min_i Q_i`` from :meth:`features` and actions with as many rows, shape ``(B, 1)``."""
        q = [
            q_net(th.cat([feature, actions], dim=1))
            for feature, q_net in zip(features, self.q_networks, strict=True)
        ]
        return th.min(th.cat(q, dim=1), dim=1, keepdim=True).values

    def min_q_pair(
        self, obs: PyTorchObs, actions: th.Tensor, other_actions: th.Tensor
    ) -> tuple[th.Tensor, th.Tensor]:
        """``min_i Q_i(s, a)`` and ``min_i Q_i(s, a')``: each Q-network's features of ``s`` once, then its
        Q-network over the doubled batch ``[a; a']``."""
        q = self.min_q_from_features(self.features(obs, repeat=2), th.cat([actions, other_actions]))
        return q[: len(actions)], q[len(actions) :]


class AWACPolicy(BasePolicy):
    """
    Policy class (actor, twin critics and target critics) for AWAC.

    The actor, every critic and every target critic have their own features extractor
    (no sharing, as the paper gives the actor and the critic each its own graph network).

    :param observation_space: Observation space
    :param action_space: Action space
    :param lr_schedule: Learning rate schedule (could be constant)
    :param net_arch: The specification of the actor and critic networks after the features extractor:
        a list (same for both) or ``dict(pi=[...], qf=[...])``. Default ``[256, 256]`` (SB3's SAC and d3rlpy's
        AWAC; CORL uses 3 x 256).
    :param activation_fn: Activation function
    :param log_std_min: Lower bound of the actor's log standard deviation (rlkit/d3rlpy: -6)
    :param log_std_max: Upper bound of the actor's log standard deviation (rlkit/d3rlpy: 0)
    :param features_extractor_class: Features extractor to use.
    :param features_extractor_kwargs: Keyword arguments to pass to the features extractor.
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer
    :param n_critics: Number of critic networks (2 for min-double-Q)
    """

    actor: Actor
    critic: Critic
    critic_target: Critic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        if net_arch is None:
            net_arch = [256, 256]
        actor_arch, critic_arch = get_actor_critic_arch(net_arch)
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.actor_kwargs = {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "net_arch": actor_arch,
            "activation_fn": activation_fn,
            "log_std_min": log_std_min,
            "log_std_max": log_std_max,
            "normalize_images": normalize_images,
        }
        self.critic_kwargs = {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "net_arch": critic_arch,
            "features_extractor_class": self.features_extractor_class,
            "features_extractor_kwargs": self.features_extractor_kwargs,
            "activation_fn": activation_fn,
            "normalize_images": normalize_images,
            "n_critics": n_critics,
        }
        self._build(lr_schedule)

    def _build_optimizer_kwargs(self) -> dict[str, Any]:
        """The optimiser's keywords: Adam(W) runs fused unless the user chose an implementation.

        The default per-tensor Adam launches ~10 small ops per parameter tensor, a sixth of a CPU gradient step
        with the graph networks; the fused kernel does the same update in one pass per tensor.
        """
        kwargs = dict(self.optimizer_kwargs)
        if self.optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & set(kwargs):
            kwargs["fused"] = True
        return kwargs

    def _build(self, lr_schedule: Schedule) -> None:
        optimizer_kwargs = self._build_optimizer_kwargs()
        self.actor = self.make_actor()
        self.actor.optimizer = self.optimizer_class(
            self.actor.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **optimizer_kwargs,
        )
        self.critic = self.make_critic()
        self.critic.optimizer = self.optimizer_class(
            self.critic.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **optimizer_kwargs,
        )
        # Algorithm 1, line 2: target critics start equal to the critics.
        self.critic_target = self.make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.set_training_mode(False)
        self.critic_target.requires_grad_(False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                log_std_min=self.actor_kwargs["log_std_min"],
                log_std_max=self.actor_kwargs["log_std_max"],
                n_critics=self.critic_kwargs["n_critics"],
                lr_schedule=self._dummy_schedule,  # not needed to load the policy alone
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
            )
        )
        return data

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> Actor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return Actor(**actor_kwargs).to(self.device)

    def make_critic(self) -> Critic:
        return Critic(**self.critic_kwargs).to(self.device)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor(observation, deterministic)

    def set_training_mode(self, mode: bool) -> None:
        """Put the actor and critic in training or evaluation mode (the target critic stays in eval mode).

        A no-op when already in that mode: SB3's ``predict`` calls this on every call, and walking the five
        graph networks' module trees costs a quarter of a shielded decision's latency.
        """
        if self.training == mode and self.actor.training == mode and self.critic.training == mode:
            return
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.training = mode


MlpPolicy = AWACPolicy


class MultiInputPolicy(AWACPolicy):
    """
    AWAC policy for Dict observations.

    The default features extractor is :class:`~sb3_crowdswitch.extractors.RelationalGraphExtractor` on the crowd
    observation space (see :func:`~sb3_crowdswitch.extractors.is_crowd_observation_space`) and SB3's
    ``CombinedExtractor`` on any other Dict space.

    :param features_extractor_class: Features extractor to use; None picks it from the observation space.
    :param kwargs: The other parameters of :class:`AWACPolicy`, by keyword.
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        **kwargs: Any,
    ) -> None:
        if features_extractor_class is None:
            crowd = is_crowd_observation_space(observation_space)
            features_extractor_class = RelationalGraphExtractor if crowd else CombinedExtractor
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            features_extractor_class=features_extractor_class,
            **kwargs,
        )
