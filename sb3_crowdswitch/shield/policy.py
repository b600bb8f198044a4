"""The shield's decision behind SB3's ``predict``, for deployment and batched evaluation."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from crowdsim.actions import ACTION_SHAPE, limit_norm
from crowdsim.observation import as_batch
from crowdsim.policies import ORCAPolicy
from sb3_crowdswitch.model_view import SpaceFitted, fit_to_space
from sb3_crowdswitch.shield.decision import (
    Triggers,
    checked_actions,
    checked_fallback,
    fallback_actions,
    score_rows,
)
from sb3_crowdswitch.shield.direct import direct_policy
from sb3_crowdswitch.shield.hysteresis import HysteresisSwitch
from sb3_crowdswitch.shield.protocols import Administrator, Fallback, SwitchTrigger


class SwitchingPolicy:
    """
    The shield's decision behind SB3's ``predict``: the model's action, or the fallback's where the
    administrator finds the observation unfamiliar (or a trigger fires). For deployment without an env and
    for batched evaluation: works with ``stable_baselines3.common.evaluation.evaluate_policy`` and with
    ``crowdsim.rollout.rollout``.

    Each row of a batch has its own switching state (hysteresis, dwell), reset where ``episode_start`` is
    True, when the batch size changes, and by :meth:`start` (which ``rollout`` calls for each chunk of cases).
    After each call, ``last_active`` (B,) tells which rows the fallback drove -- e.g. for
    ``rollout(policy, seeds, on_step=lambda obs, act, alive: {"switched": policy.last_active.copy()})`` --
    with ``last_scores``, ``last_failsafe`` and ``last_triggered`` ((B, T): which of :attr:`trigger_names`
    handed which row over) beside it. Fail safe as :class:`SwitchingShield` (a model exception sends every
    row to the fallback).

    :param model: an SB3 model (or anything with SB3's ``predict``) trained on the crowd Dict observation.
    :param administrator: ``FlowAdministrator``, ``RandomSwitch`` or anything with ``score`` and ``threshold``.
    :param fallback: a :class:`~sb3_crowdswitch.shield.Fallback` (default ``ORCAPolicy()``).
    :param threshold: enter the fallback above this score (default: the administrator's).
    :param exit_threshold: hysteresis exit threshold (default as :class:`SwitchingShield`).
    :param min_dwell: minimum consecutive fallback steps (default: the administrator's, 1).
    :param triggers: extra :class:`~sb3_crowdswitch.shield.SwitchTrigger` s, asked with the batched
        observation and the proposed actions for the rows the learned policy would drive; any one that fires
        hands its rows to the fallback (as fail-safe rows).
    """

    def __init__(
        self,
        model: Any,
        administrator: Administrator,
        fallback: Fallback | None = None,
        threshold: float | None = None,
        exit_threshold: float | None = None,
        min_dwell: int | None = None,
        triggers: Sequence[SwitchTrigger] = (),
    ) -> None:
        self.model = model
        self.administrator = administrator
        self.fallback = ORCAPolicy() if fallback is None else checked_fallback(fallback)
        self.switch = HysteresisSwitch.from_administrator(administrator, threshold, exit_threshold, min_dwell)
        self.triggers = Triggers(triggers)
        self._direct = direct_policy(model.model if isinstance(model, SpaceFitted) else model)
        self._space = getattr(model, "observation_space", None)
        self.last_active = np.zeros(0, dtype=bool)
        self.last_scores = np.zeros(0)
        self.last_failsafe = np.zeros(0, dtype=bool)
        self.last_triggered = np.zeros((0, len(self.triggers)), dtype=bool)

    @property
    def threshold(self) -> float:
        return self.switch.enter_threshold

    @property
    def trigger_names(self) -> tuple[str, ...]:
        """Names of the triggers, the columns of ``last_triggered``."""
        return self.triggers.names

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
        batch = len(obs["robot"])
        self.switch.resize(batch)
        if batch == 0:
            self.last_active, self.last_scores = np.zeros(0, dtype=bool), np.zeros(0)
            self.last_failsafe = np.zeros(0, dtype=bool)
            self.last_triggered = np.zeros((0, len(self.triggers)), dtype=bool)
            return np.zeros((0, *ACTION_SHAPE), dtype=np.float32), state
        if episode_start is not None:
            self.switch.reset(np.asarray(episode_start, dtype=bool).reshape(batch))
        scores, failsafe, _ = score_rows(self.administrator, obs)
        proposed = None
        triggered = np.zeros((batch, len(self.triggers)), dtype=bool)
        planned = self.switch.peek(scores, failsafe)
        if self._direct is None or not planned.all():
            proposed, state, failed = self._propose(
                observation, single, batch, state, episode_start, deterministic
            )
            failsafe = failsafe | failed
            if proposed is not None and len(self.triggers):
                triggered, _ = self.triggers.fire(obs, proposed, ~(planned | failsafe))
        active = self.switch.update(scores, failsafe | triggered.any(axis=1))
        # nothing proposed: start from "stop" and let the fallback fill every row
        actions = np.zeros((batch, *ACTION_SHAPE), dtype=np.float32) if proposed is None else proposed
        if active.any():
            subset = obs if active.all() else {k: v[active] for k, v in obs.items()}
            fallback, _ = fallback_actions(self.fallback, subset)
            actions[active] = limit_norm(fallback).astype(actions.dtype)
        self.last_active, self.last_scores, self.last_failsafe = active, scores, failsafe
        self.last_triggered = triggered
        return (actions[0] if single else actions), state

    def _propose(
        self, observation: Any, single: bool, batch: int, state: Any, episode_start: Any, deterministic: bool
    ) -> tuple[np.ndarray | None, Any, np.ndarray]:
        """The model's (B, 2) actions checked as the env checks actions, its state and its non-finite rows;
        ``None`` and every row fail safe when the model raises."""
        # what the model may see: the keys it was trained on and as many (nearest) pedestrians as it has
        # slots; the administrator and the fallback see the whole observation
        view = fit_to_space(observation, self._space)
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
