"""SB3's ``predict`` of a feed-forward model on the crowd observation, without SB3's per-call machinery."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy

from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.awac.policies import Actor, AWACPolicy
from sb3_crowdswitch.tracing import ShapeTraces, inference_mode


class DirectSB3Policy:
    """
    ``model.predict`` of a feed-forward SB3 model on the crowd Dict observation, without SB3's per-call
    machinery (deep copy of the observation, vectorisation checks, mode switch, autograd bookkeeping): the same
    network on the same float32 tensors under ``torch.inference_mode``, then SB3's own post-processing
    (``unscale_action`` for squashed policies, else the clip to the action space), so the actions are the ones
    ``model.predict`` returns, bit for bit (tested). :func:`direct_policy` says which models qualify.

    For one observation, an AWAC policy's deterministic action runs through a trace of its network
    (:class:`~sb3_crowdswitch.tracing.ShapeTraces`: the same kernels without the Python around them); AWAC's
    networks have no data-dependent branches, which tracing needs. Other policies run eagerly.

    :param model: the SB3 model.
    """

    def __init__(self, model: Any) -> None:
        self.policy = model.policy
        self.device = model.policy.device  # a property that walks the parameters: read it once
        self._cpu = self.device.type == "cpu"
        self.shapes = {key: sub.shape for key, sub in model.observation_space.spaces.items()}
        self._layout = tuple((key, shape, (-1, *shape)) for key, shape in self.shapes.items())
        self.action_shape = model.action_space.shape
        self.low, self.high = model.action_space.low, model.action_space.high
        self._span = self.high - self.low  # what SB3's unscale_action computes on every call
        self._traces = (
            ShapeTraces(_Deterministic(self.policy)) if isinstance(self.policy, AWACPolicy) else None
        )

    def predict(self, view: dict[str, np.ndarray], single: bool, deterministic: bool) -> np.ndarray:
        """Actions for the model's view of a crowd observation ((2,) for one observation, else (B, 2))."""
        policy = self.policy
        if policy.training:  # SB3's predict switches to evaluation mode on every call; once is enough
            policy.set_training_mode(False)
        tensors = {}
        for key, shape, flat in self._layout:
            value = np.asarray(view[key])
            if value.shape[value.ndim - len(shape) :] != shape:
                raise ValueError(f"observation[{key!r}] has shape {value.shape}, the model expects {shape}")
            tensors[key] = self._tensor(value.reshape(flat))
        with inference_mode():
            if single and deterministic and self._traces is not None:
                actions = self._traces(tensors)
            else:
                actions = policy._predict(tensors, deterministic=deterministic)
        actions = (actions.numpy() if self._cpu else actions.cpu().numpy()).reshape(-1, *self.action_shape)
        if policy.squash_output:  # policy.unscale_action's arithmetic, with the span computed once
            actions = self.low + (0.5 * (actions + 1.0) * self._span)
        else:
            actions = np.clip(actions, self.low, self.high)
        return actions[0] if single else actions

    def _tensor(self, value: np.ndarray) -> torch.Tensor:
        """``torch.as_tensor(value, device=...)``: on the CPU a writeable array is shared as it is (what
        ``as_tensor`` does too, at a third of its cost per call)."""
        if self._cpu and value.flags.writeable and value.dtype in _SHAREABLE:
            try:
                return torch.from_numpy(value)
            except ValueError:  # negative strides: as_tensor copies
                pass
        return torch.as_tensor(value, device=self.device)


#: numpy dtypes torch.from_numpy shares (the observation spaces' float types)
_SHAREABLE = frozenset(np.dtype(t) for t in (np.float32, np.float64, np.float16))


class _Deterministic(torch.nn.Module):
    """A policy's deterministic ``_predict`` as a module's forward, for tracing: for an AWAC policy whose
    ``_predict`` is AWAC's own, its actor's :meth:`~sb3_crowdswitch.awac.policies.Actor.deterministic_action`
    (the same action), so that the module holds the actor's weights alone (the ones a frozen trace watches)."""

    def __init__(self, policy: BasePolicy) -> None:
        super().__init__()
        own = type(policy)._predict is AWACPolicy._predict and type(policy.actor).forward is Actor.forward
        self.net = policy.actor if own else policy
        self.own = own
        self.training = False  # this wrapper's own flag: the networks' modes are the policy's

    def forward(self, observation: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.own:
            return self.net.deterministic_action(observation)
        return self.net._predict(observation, deterministic=True)


def direct_policy(model: Any) -> DirectSB3Policy | None:
    """A :class:`DirectSB3Policy` for ``model`` when its ``predict`` is SB3's own (or AWAC's, which adds
    observation checks the switching policy makes itself) on a feed-forward policy with Dict-of-Box
    observations and a Box action; None otherwise (recurrent or custom models keep their own ``predict``)."""
    policy = getattr(model, "policy", None)
    if not (isinstance(model, BaseAlgorithm) and isinstance(policy, BasePolicy)):
        return None
    if type(model).predict not in (BaseAlgorithm.predict, AWAC.predict) or type(policy).predict is not (
        BasePolicy.predict
    ):
        return None
    obs_space, action_space = model.observation_space, model.action_space
    if not isinstance(obs_space, spaces.Dict) or not isinstance(action_space, spaces.Box):
        return None
    if not all(isinstance(sub, spaces.Box) and sub.dtype.kind == "f" for sub in obs_space.spaces.values()):
        return None
    return DirectSB3Policy(model)
