"""Switching between a learned policy and a rule-based fallback: a gymnasium shield, an SB3-style policy and the
paper's random-switching baseline.

Both :class:`SwitchingShield` (inside an env) and :class:`SwitchingPolicy` (around ``predict``, for deployment and
batched evaluation) make the same decision with the same code: score the observation with an administrator
(:class:`~sb3_crowdswitch.FlowAdministrator` or :class:`RandomSwitch`), feed the score to a
:class:`HysteresisSwitch`, and execute the fallback's action (default ``ORCAPolicy``) while it is active.
"""

from __future__ import annotations

import warnings
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy

from crowdsim.actions import ACTION_SHAPE, check_actions, limit_norm
from crowdsim.observation import finite_rows
from crowdsim.policies import ORCAPolicy
from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.awac.policies import AWACPolicy
from sb3_crowdswitch.observations import SpaceFitted, fit_to_space
from sb3_crowdswitch.tracing import ShapeTraces


class Administrator(Protocol):
    """What a switching administrator provides: ``score(obs)`` (higher = less familiar) and a ``threshold``;
    optionally ``exit_threshold`` and ``min_dwell`` as defaults for the switch."""

    threshold: float

    def score(self, observation: Any) -> Any: ...


class HysteresisSwitch:
    """
    Per-row switching state: enter the fallback when ``score > enter_threshold`` (eq. 9), leave it when
    ``score <= exit_threshold`` once it has driven at least ``min_dwell`` consecutive steps.

    ``exit_threshold == enter_threshold`` and ``min_dwell == 1`` is the paper's memoryless switch.  A NaN
    score or a forced row (fail safe) puts the row on the fallback and restarts its dwell count.

    :param enter_threshold: score above which the fallback takes over.
    :param exit_threshold: score at or below which control returns (<= ``enter_threshold``); default
        ``enter_threshold``.
    :param min_dwell: minimum consecutive steps on the fallback each time it takes over (>= 1).
    :param batch_size: number of rows (independent episodes).
    """

    def __init__(
        self,
        enter_threshold: float,
        exit_threshold: float | None = None,
        min_dwell: int = 1,
        batch_size: int = 1,
    ) -> None:
        exit_threshold = enter_threshold if exit_threshold is None else exit_threshold
        if np.isnan(enter_threshold) or np.isnan(exit_threshold):
            raise ValueError("switch thresholds must not be NaN (is the administrator fitted?)")
        if exit_threshold > enter_threshold:
            raise ValueError(
                f"exit_threshold ({exit_threshold}) must be <= enter_threshold ({enter_threshold})"
            )
        if int(min_dwell) < 1:
            raise ValueError(f"min_dwell must be >= 1, got {min_dwell}")
        self.enter_threshold = float(enter_threshold)
        self.exit_threshold = float(exit_threshold)
        self.min_dwell = int(min_dwell)
        self.resize(batch_size, force=True)

    @classmethod
    def from_administrator(
        cls,
        administrator: Administrator,
        threshold: float | None = None,
        exit_threshold: float | None = None,
        min_dwell: int | None = None,
        batch_size: int = 1,
    ) -> HysteresisSwitch:
        """Thresholds and dwell from the arguments, else from the administrator (``threshold``,
        ``exit_threshold``, ``min_dwell``). An explicit ``threshold`` without ``exit_threshold`` means no
        hysteresis (the administrator's exit threshold belongs to its own threshold)."""
        if threshold is None:
            threshold = float(administrator.threshold)
            if exit_threshold is None:
                exit_threshold = getattr(administrator, "exit_threshold", None)
        if min_dwell is None:
            min_dwell = getattr(administrator, "min_dwell", 1)
        return cls(threshold, exit_threshold, min_dwell, batch_size)

    @property
    def memoryless(self) -> bool:
        return self.exit_threshold == self.enter_threshold and self.min_dwell == 1

    def resize(self, batch_size: int, force: bool = False) -> None:
        """Set the number of rows; a new size resets every row."""
        if force or batch_size != len(self.active):
            self.active = np.zeros(batch_size, dtype=bool)
            self.held = np.zeros(batch_size, dtype=np.int64)  # consecutive steps on the fallback so far
            self.switches = np.zeros(batch_size, dtype=np.int64)  # mode changes since the row's reset
            self.fallback_steps = np.zeros(batch_size, dtype=np.int64)

    def reset(self, rows: np.ndarray | None = None) -> None:
        """Back to the learned policy for ``rows`` (a bool mask; all rows when None)."""
        rows = slice(None) if rows is None else np.asarray(rows, dtype=bool)
        self.active[rows] = False
        self.held[rows] = 0
        self.switches[rows] = 0
        self.fallback_steps[rows] = 0

    def peek(self, scores: np.ndarray, force: np.ndarray | None = None) -> np.ndarray:
        """The ``active`` (B,) mask :meth:`update` would return for these scores, without changing any state."""
        return self._next(scores, force)[0]

    def update(self, scores: np.ndarray, force: np.ndarray | None = None) -> np.ndarray:
        """Decide every row for this step; returns a copy of the new ``active`` (B,) mask.

        :param scores: (B,) administrator scores.
        :param force: (B,) bool, rows that must use the fallback whatever their score (fail safe).
        """
        new_active, restart = self._next(scores, force)
        self.switches += new_active != self.active
        self.held = np.where(restart, 1, np.where(new_active, self.held + 1, 0))
        self.active = new_active
        self.fallback_steps += new_active
        return new_active.copy()

    def _next(self, scores: np.ndarray, force: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        scores = np.asarray(scores, dtype=np.float64).reshape(len(self.active))
        forced = np.isnan(scores)
        if force is not None:
            forced |= np.asarray(force, dtype=bool)
        with np.errstate(invalid="ignore"):
            enter = ~self.active & (scores > self.enter_threshold)
            leave = self.active & (self.held >= self.min_dwell) & (scores <= self.exit_threshold)
        new_active = (self.active & ~leave) | enter | forced
        return new_active, enter | forced  # a forced row starts a fresh dwell

    def force(self, rows: np.ndarray) -> None:
        """Put ``rows`` on the fallback now (e.g. the agent proposed a non-finite action)."""
        rows = np.asarray(rows, dtype=bool)
        newly = rows & ~self.active
        self.switches += newly
        self.fallback_steps += newly  # the step was already counted as a learned one
        self.active = self.active | rows
        self.held = np.where(rows, 1, self.held)


# ------------------------------------------------------------------------------------------ shared steps
def as_batch(observation: dict) -> tuple[dict[str, np.ndarray], bool]:
    """A crowd observation with a leading batch axis, and whether it was a single observation."""
    if not isinstance(observation, dict) or "humans" not in observation:
        raise TypeError(
            "expected a crowd observation dict (the shield goes before any observation flattening)"
        )
    single = np.ndim(observation["humans"]) == 2
    batched = {k: np.asarray(v) for k, v in observation.items()}
    if single:
        batched = {k: v[None] for k, v in batched.items()}
    return batched, single


def score_rows(
    administrator: Administrator, obs: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Scores (B,) and fail-safe rows (B,): non-finite observations and administrator errors go to the fallback.

    :return: ``(scores, failsafe, error)``; scores are NaN where no score could be computed.
    """
    ok = finite_rows(obs)
    batch = len(ok)
    scores = np.full(batch, np.nan)
    error = None
    if ok.any():
        subset = obs if ok.all() else {k: v[ok] for k, v in obs.items()}
        try:
            values = np.asarray(administrator.score(subset), dtype=np.float64).reshape(-1)
            if len(values) != int(ok.sum()):
                raise ValueError(
                    f"administrator returned {len(values)} scores for {int(ok.sum())} observations"
                )
            scores[ok] = values
        except Exception as err:  # fail safe: any administrator failure hands control to the fallback
            error = f"{type(err).__name__}: {err}"
            warnings.warn(
                f"switching administrator failed, using the fallback: {error}", RuntimeWarning, stacklevel=3
            )
    return scores, np.isnan(scores), error


def fallback_actions(
    fallback: Any, obs: dict[str, np.ndarray], shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """The fallback's actions for the rows of ``obs``, with rows it cannot plan replaced by zeros (stop).

    :param shape: per-row action shape.
    :return: ``(actions (B, *shape) float64, failed (B,) bool)``.
    """
    batch = len(next(iter(obs.values())))
    try:
        actions = np.asarray(fallback.predict(obs, deterministic=True)[0], dtype=np.float64).reshape(
            batch, *shape
        )
    except Exception as err:
        warnings.warn(f"fallback failed, stopping: {type(err).__name__}: {err}", RuntimeWarning, stacklevel=3)
        return np.zeros((batch, *shape)), np.ones(batch, dtype=bool)
    failed = ~np.isfinite(actions).reshape(batch, -1).all(axis=1)
    actions[failed] = 0.0
    return actions, failed


def checked_actions(actions: Any, batch: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The env's own action check (:func:`crowdsim.actions.check_actions`: same inputs refused with the same
    TypeError / ValueError), except that a well-formed action with a non-finite entry is not an error here
    but a fail-safe row: the fallback drives it.

    :param actions: one action (``batch=None``) or ``(batch, 2)`` actions.
    :return: ``(float64 actions of the input's shape, non-finite rows (B,) -- (1,) for one action)``;
        non-finite rows hold zeros.
    """
    try:
        return check_actions(actions, batch), np.zeros(1 if batch is None else batch, dtype=bool)
    except ValueError:
        arr = np.asarray(actions)  # numeric (check_actions raised TypeError otherwise)
        if arr.shape != (ACTION_SHAPE if batch is None else (batch, *ACTION_SHAPE)):
            raise
        rows = arr.reshape(-1, *ACTION_SHAPE)
        bad = ~np.isfinite(rows).all(axis=1)
        return check_actions(rows, len(rows), ignore=bad).reshape(arr.shape), bad


# ---------------------------------------------------------------------------------------------- shield
class SwitchingShield(gym.ActionWrapper):
    """
    Post-posed shield around a crowd env: each step the agent's action is executed unless the administrator
    finds the current observation unfamiliar, in which case the fallback's (default ``ORCAPolicy``) is.

    ``ActionWrapper.action()`` alone does not see the observation, so :meth:`reset` and :meth:`step` record
    the latest observation, score it and decide the next step's mode; :meth:`action` then applies that
    decision. The caller's action array is never modified (the executed action is a new array).

    ``info["shield"]`` on every step holds ``active`` (the fallback drove this step), ``score`` (of the
    observation this step was decided on), ``threshold``, ``exit_threshold``, ``failsafe``,
    ``proposed_action``, ``executed_action``, ``switches`` and ``fallback_steps`` (this episode). On
    :meth:`reset` it announces the decision for the first step (same keys, no actions).

    Wrapper order: the shield goes directly on the crowd env, *before* any observation flattening or
    normalisation (the administrator and ORCA read the crowd ``Dict`` observation), e.g.
    ``FlattenObservation(SwitchingShield(gym.make("crowdsim/CircleCrossing-v0"), adm))``. When an SB3 model
    trains on a shielded env it stores the action it *proposed*, not the executed one; use
    ``info["shield"]["executed_action"]`` if an algorithm needs the latter.

    Actions: the proposed action is checked exactly as the crowd env checks it
    (:func:`crowdsim.actions.check_actions`), whoever drives: a scalar, a wrong shape, a bool, string or object
    array raises the env's TypeError / ValueError before anything runs. The executed action is limited as the
    env limits it (:func:`crowdsim.actions.limit_norm`: a vector longer than 1 is scaled back to norm 1, its
    direction kept) and cast to the action space's dtype, so it always lies in the action space.

    Fail safe: a non-finite observation, an administrator exception, a NaN score or a well-formed proposed
    action with a non-finite entry (which the bare env would refuse) switches to the fallback and sets
    ``info["shield"]["failsafe"]``; when the fallback cannot plan (exception or non-finite action) the robot
    stops (zero action) and ``fallback_failed`` is set.

    Crowd sizes: an observation without pedestrians (``human_num=0``) scores the administrator's
    ``empty_score`` (a :class:`~sb3_crowdswitch.FlowAdministrator`'s default, ``-inf``, leaves the learned
    policy in control) and the fallback plans around no one.

    The defaults of ``threshold``, ``exit_threshold`` and ``min_dwell`` are the administrator's (for a
    ``FlowAdministrator.paper()``: the mean threshold and a memoryless switch); they are read when the
    shield is built.

    :param env: a crowdsim env (Dict observation with ``humans`` and ``mask``).
    :param administrator: ``FlowAdministrator``, ``RandomSwitch`` or anything with ``score`` and ``threshold``.
    :param fallback: policy with ``predict(obs, deterministic=True)`` on crowd observations (default ORCA).
    :param threshold: enter the fallback above this score (default: the administrator's).
    :param exit_threshold: leave the fallback at or below this score (hysteresis; default: the administrator's
        when ``threshold`` is not given, else ``threshold``).
    :param min_dwell: minimum consecutive fallback steps once it takes over (default: the administrator's, 1).
    """

    def __init__(
        self,
        env: gym.Env,
        administrator: Administrator,
        fallback: Any = None,
        threshold: float | None = None,
        exit_threshold: float | None = None,
        min_dwell: int | None = None,
    ) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or not {"humans", "mask"} <= set(space.spaces):
            raise ValueError(
                "SwitchingShield needs the crowd Dict observation (humans, mask): wrap the crowd env with the "
                "shield first and flatten / normalise observations outside it"
            )
        if not (isinstance(env.action_space, spaces.Box) and env.action_space.shape == ACTION_SHAPE):
            raise ValueError(
                f"SwitchingShield needs the crowd env's Box{ACTION_SHAPE} action, got {env.action_space}"
            )
        self.administrator = administrator
        self.fallback = ORCAPolicy() if fallback is None else fallback
        self.switch = HysteresisSwitch.from_administrator(administrator, threshold, exit_threshold, min_dwell)
        self.last_observation: dict[str, np.ndarray] | None = None
        self._score = float("nan")
        self._failsafe = False
        self._error: str | None = None

    @property
    def threshold(self) -> float:
        return self.switch.enter_threshold

    @property
    def exit_threshold(self) -> float:
        return self.switch.exit_threshold

    def _decide(self, observation: dict[str, np.ndarray]) -> None:
        self.last_observation = observation
        obs, single = as_batch(observation)
        if single:
            scores, failsafe, self._error = score_rows(self.administrator, obs)
        else:  # the env broke its contract (a batch from a single env): fail safe, the robot stops
            scores, failsafe = np.full(1, np.nan), np.ones(1, dtype=bool)
            self._error = f"expected one crowd observation, got humans of shape {np.shape(obs['humans'])}"
        self._score, self._failsafe = float(scores[0]), bool(failsafe[0])
        self.switch.update(scores, failsafe)

    def _info(self) -> dict[str, Any]:
        info = {
            "active": bool(self.switch.active[0]),
            "score": self._score,
            "threshold": self.threshold,
            "exit_threshold": self.exit_threshold,
            "failsafe": self._failsafe,
            "switches": int(self.switch.switches[0]),
            "fallback_steps": int(self.switch.fallback_steps[0]),
        }
        if self._error is not None:
            info["error"] = self._error
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        observation, info = self.env.reset(seed=seed, options=options)
        self.switch.reset()
        self._decide(observation)
        info["shield"] = self._info()
        return observation, info

    def action(self, action: Any) -> np.ndarray:
        """The action executed for ``action`` in the current (last recorded) observation; a new array."""
        return self._execute(action)[0]

    def _execute(self, action: Any) -> tuple[np.ndarray, bool]:
        if self.last_observation is None:
            raise RuntimeError("call reset() before step()")
        proposed, non_finite = checked_actions(action, None)  # the env's errors, whoever drives
        if non_finite[0]:
            self._failsafe = True
            self.switch.force(non_finite)
        fallback_failed = False
        if self.switch.active[0]:
            obs, single = as_batch(self.last_observation)
            if single:
                actions, failed = fallback_actions(self.fallback, obs, ACTION_SHAPE)
                executed, fallback_failed = actions[0], bool(failed[0])
            else:
                executed, fallback_failed = np.zeros(ACTION_SHAPE), True
        else:
            executed = proposed
        # the env's own norm limit (direction kept), so the executed action lies in the action space
        return limit_norm(executed).astype(self.action_space.dtype), fallback_failed

    def step(self, action: Any):
        executed, fallback_failed = self._execute(action)
        proposed = np.array(action, copy=True)
        info_shield = self._info()
        info_shield.update(
            proposed_action=proposed, executed_action=executed.copy(), fallback_failed=fallback_failed
        )
        observation, reward, terminated, truncated, info = self.env.step(executed)
        info["shield"] = info_shield
        self._decide(observation)
        return observation, reward, terminated, truncated, info


# ---------------------------------------------------------------------------------------------- policy
class SwitchingPolicy:
    """
    The shield's decision behind SB3's ``predict``: the model's action, or the fallback's where the
    administrator finds the observation unfamiliar. For deployment without an env and for batched
    evaluation: works with ``stable_baselines3.common.evaluation.evaluate_policy`` and with
    ``crowdsim.rollout.rollout``.

    Each row of a batch has its own switching state (hysteresis, dwell), reset where ``episode_start`` is
    True, when the batch size changes, and by :meth:`start` (which ``rollout`` calls for each chunk of cases).
    After each call, ``last_active`` (B,) tells which rows the fallback drove -- e.g. for
    ``rollout(policy, seeds, on_step=lambda obs, act, alive: {"switched": policy.last_active.copy()})`` --
    with ``last_scores`` and ``last_failsafe`` beside it. Fail safe as :class:`SwitchingShield` (a model
    exception sends every row to the fallback).

    :param model: an SB3 model (or anything with SB3's ``predict``) trained on the crowd Dict observation.
    :param administrator: ``FlowAdministrator``, ``RandomSwitch`` or anything with ``score`` and ``threshold``.
    :param fallback: rule-based policy with ``predict`` (default ``ORCAPolicy()``).
    :param threshold: enter the fallback above this score (default: the administrator's).
    :param exit_threshold: hysteresis exit threshold (default as :class:`SwitchingShield`).
    :param min_dwell: minimum consecutive fallback steps (default: the administrator's, 1).
    """

    def __init__(
        self,
        model: Any,
        administrator: Administrator,
        fallback: Any = None,
        threshold: float | None = None,
        exit_threshold: float | None = None,
        min_dwell: int | None = None,
    ) -> None:
        self.model = model
        self.administrator = administrator
        self.fallback = ORCAPolicy() if fallback is None else fallback
        self.switch = HysteresisSwitch.from_administrator(administrator, threshold, exit_threshold, min_dwell)
        self._direct = direct_policy(model.model if isinstance(model, SpaceFitted) else model)
        self.last_active = np.zeros(0, dtype=bool)
        self.last_scores = np.zeros(0)
        self.last_failsafe = np.zeros(0, dtype=bool)

    @property
    def threshold(self) -> float:
        return self.switch.enter_threshold

    def start(self, case_seeds: Any) -> None:
        """A new batch of episodes is starting (``crowdsim.rollout`` calls this): reset every row."""
        self.switch.resize(len(case_seeds), force=True)
        for policy in (self.model, self.fallback):
            if hasattr(policy, "start"):
                policy.start(case_seeds)

    def reset(self) -> None:
        """Forget all switching state."""
        self.switch.resize(len(self.switch.active), force=True)

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3's ``predict`` for one crowd observation or a batch; returns ``(actions, state)``.

        The model's actions are checked as the crowd env checks actions (a malformed one raises the env's
        TypeError / ValueError; a non-finite one is a fail-safe row); the fallback's are norm-limited as the env
        does. An empty batch (0 rows) returns an empty ``(0, 2)`` array. When the fallback drives every row of
        a feed-forward SB3 model (its action would not be used), the model is not evaluated.
        """
        obs, single = as_batch(observation)
        batch = len(obs["humans"])
        self.switch.resize(batch)
        if batch == 0:
            self.last_active, self.last_scores = np.zeros(0, dtype=bool), np.zeros(0)
            self.last_failsafe = np.zeros(0, dtype=bool)
            return np.zeros((0, *ACTION_SHAPE), dtype=np.float32), state
        if episode_start is not None:
            self.switch.reset(np.asarray(episode_start, dtype=bool).reshape(batch))
        scores, failsafe, _ = score_rows(self.administrator, obs)
        proposed = None
        if self._direct is None or not self.switch.peek(scores, failsafe).all():
            proposed, state, failed = self._propose(
                observation, single, batch, state, episode_start, deterministic
            )
            failsafe = failsafe | failed
        active = self.switch.update(scores, failsafe)
        # nothing proposed: start from "stop" and let the fallback fill every row
        actions = np.zeros((batch, *ACTION_SHAPE), dtype=np.float32) if proposed is None else proposed
        if active.any():
            subset = obs if active.all() else {k: v[active] for k, v in obs.items()}
            fallback, _ = fallback_actions(self.fallback, subset, ACTION_SHAPE)
            actions[active] = limit_norm(fallback).astype(actions.dtype)
        self.last_active, self.last_scores, self.last_failsafe = active, scores, failsafe
        return (actions[0] if single else actions), state

    def _propose(
        self, observation: Any, single: bool, batch: int, state: Any, episode_start: Any, deterministic: bool
    ) -> tuple[np.ndarray | None, Any, np.ndarray]:
        """The model's (B, 2) actions checked as the env checks actions, its state and its non-finite rows;
        ``None`` and every row fail safe when the model raises."""
        view = _model_view(self.model, observation)
        try:
            if self._direct is not None:
                proposed = self._direct.predict(view, single, deterministic)
            else:
                proposed, state = self.model.predict(
                    view, state=state, episode_start=episode_start, deterministic=deterministic
                )
        except Exception as err:
            warnings.warn(
                f"model failed, using the fallback: {type(err).__name__}: {err}", RuntimeWarning, stacklevel=3
            )
            return None, state, np.ones(batch, dtype=bool)
        proposed = np.asarray(proposed)
        dtype = proposed.dtype if proposed.dtype.kind == "f" else np.dtype(np.float32)
        checked, non_finite = checked_actions(proposed, None if single else batch)
        return checked.reshape(batch, *ACTION_SHAPE).astype(dtype), state, non_finite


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
        self.shapes = {key: sub.shape for key, sub in model.observation_space.spaces.items()}
        self.action_shape = model.action_space.shape
        self.low, self.high = model.action_space.low, model.action_space.high
        self._traces = (
            ShapeTraces(_Deterministic(self.policy)) if isinstance(self.policy, AWACPolicy) else None
        )

    def predict(self, view: dict[str, np.ndarray], single: bool, deterministic: bool) -> np.ndarray:
        """Actions for the model's view of a crowd observation ((2,) for one observation, else (B, 2))."""
        policy = self.policy
        if policy.training:  # SB3's predict switches to evaluation mode on every call; once is enough
            policy.set_training_mode(False)
        tensors = {}
        for key, shape in self.shapes.items():
            value = np.asarray(view[key])
            if value.shape[value.ndim - len(shape) :] != shape:
                raise ValueError(f"observation[{key!r}] has shape {value.shape}, the model expects {shape}")
            tensors[key] = torch.as_tensor(value.reshape(-1, *shape), device=self.device)
        with torch.inference_mode():
            if single and deterministic and self._traces is not None:
                actions = self._traces(tensors)
            else:
                actions = policy._predict(tensors, deterministic=deterministic)
        actions = actions.cpu().numpy().reshape(-1, *self.action_shape)
        if policy.squash_output:
            actions = policy.unscale_action(actions)
        else:
            actions = np.clip(actions, self.low, self.high)
        return actions[0] if single else actions


class _Deterministic(torch.nn.Module):
    """A policy's deterministic ``_predict`` as a module's forward, for tracing."""

    def __init__(self, policy: BasePolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, observation: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.policy._predict(observation, deterministic=True)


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


def _model_view(model: Any, observation: Any) -> Any:
    """What the model may see: the keys it was trained on and as many (nearest) pedestrians as it has slots;
    the administrator and the fallback see the whole observation."""
    return fit_to_space(observation, getattr(model, "observation_space", None))


# ------------------------------------------------------------------------------------- random baseline
class RandomSwitch:
    """
    The paper's random-switching baseline as a drop-in administrator: each step the fallback is chosen with
    probability ``rate`` (score 1 with probability ``rate``, else 0; threshold 0.5; memoryless).

    :param rate: probability of using the fallback at each step (the paper matches its method's 60.4 %).
    :param seed: seed of the draws (the paper averages over 100 seeds).
    """

    threshold = 0.5
    exit_threshold = 0.5
    min_dwell = 1

    def __init__(self, rate: float, seed: int | None = None) -> None:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate must be in [0, 1], got {rate}")
        self.rate = float(rate)
        self.reseed(seed)

    def reseed(self, seed: int | None = None) -> None:
        """Restart the random stream."""
        self._rng = np.random.default_rng(seed)

    def score(self, observation: Any):
        """1.0 (switch) with probability ``rate`` per observation, else 0.0; a scalar for one observation."""
        obs, single = as_batch(observation)
        draws = (self._rng.random(len(obs["humans"])) < self.rate).astype(np.float64)
        return np.float64(draws[0]) if single else draws

    def __repr__(self) -> str:
        return f"RandomSwitch(rate={self.rate})"
