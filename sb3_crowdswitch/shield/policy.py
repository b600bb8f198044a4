"""The shield's decision behind SB3's ``predict``, for deployment and batched evaluation."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from typing_extensions import Unpack

from crowdsim.actions import ACTION_SHAPE, limit_norm
from crowdsim.observation import as_batch
from crowdsim.rollout import MIN_POLICY_ROWS, padded_rows
from sb3_crowdswitch.model_view import SpaceFitted, fit_to_space
from sb3_crowdswitch.shield.decision import checked_actions, fallback_actions, score_rows
from sb3_crowdswitch.shield.direct import direct_policy
from sb3_crowdswitch.shield.protocols import Administrator
from sb3_crowdswitch.shield.switching import Switching, SwitchOptions


class SwitchingPolicy(Switching):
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
    :param options: the switching options by keyword (:class:`~sb3_crowdswitch.shield.switching.Switching`:
        ``fallback``, ``threshold``, ``exit_threshold``, ``min_dwell``, ``triggers``); the triggers are asked
        with the batched observation and the proposed actions for the rows the learned policy would drive.
    """

    def __init__(self, model: Any, administrator: Administrator, **options: Unpack[SwitchOptions]) -> None:
        super().__init__(administrator, **options)
        self.model = model
        self._direct = direct_policy(model.model if isinstance(model, SpaceFitted) else model)
        self._space = getattr(model, "observation_space", None)
        self.last_active = np.zeros(0, dtype=bool)
        self.last_scores = np.zeros(0)
        self.last_failsafe = np.zeros(0, dtype=bool)
        self.last_triggered = np.zeros((0, len(self.triggers)), dtype=bool)

    def start(self, case_seeds: Any) -> None:
        """A new batch of episodes is starting (``crowdsim.rollout`` calls this): reset every row."""
        self.switch.resize(len(case_seeds), force=True)
        for part in (self.model, self.fallback, self.administrator):
            if hasattr(part, "start"):
                part.start(case_seeds)

    def keep_rows(self, rows: np.ndarray) -> None:
        """The batch narrows to ``rows`` (indices into the current rows, in order): each kept row keeps its
        switching state, and the administrator, model and fallback are told where they have a ``keep_rows`` of
        their own (``crowdsim.rollout`` calls this as a batch's episodes end)."""
        rows = np.asarray(rows, dtype=np.int64)
        self.switch.keep(rows)
        for part in (self.administrator, self.model, self.fallback):
            if hasattr(part, "keep_rows"):
                part.keep_rows(rows)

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
        does. An empty batch (0 rows) returns an empty ``(0, 2)`` array. A feed-forward SB3 model's
        deterministic action is asked only for the rows the fallback does not drive already (with padding,
        :meth:`_rows_to_propose`), and not at all when the fallback drives every row.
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
        plan = self.switch.plan(scores, failsafe)
        if self._direct is None or not plan[0].all():
            rows = self._rows_to_propose(plan[0], deterministic)
            proposed, state, failed = self._propose(
                observation, single, batch, state, episode_start, deterministic, rows
            )
            if proposed is not None and len(self.triggers):
                triggered, _ = self.triggers.fire(obs, proposed, ~(plan[0] | failsafe | failed))
            handed_over = (failed | triggered.any(axis=1)) if len(self.triggers) else failed
            if handed_over.any():  # rows the plan did not force yet: plan again
                failsafe = failsafe | failed
                plan = self.switch.plan(scores, failsafe | handed_over)
        active = self.switch.commit(plan)
        # nothing proposed: start from "stop" and let the fallback fill every row
        dtype = np.float32 if proposed is None else proposed.dtype
        if active.all():
            fallback, _ = fallback_actions(self.fallback, obs)
            actions = limit_norm(fallback).astype(dtype)
        else:
            actions = np.zeros((batch, *ACTION_SHAPE), dtype=dtype) if proposed is None else proposed
            if active.any():
                fallback, _ = fallback_actions(self.fallback, {k: v[active] for k, v in obs.items()})
                actions[active] = limit_norm(fallback).astype(dtype)
        self.last_active, self.last_scores, self.last_failsafe = active, scores, failsafe
        self.last_triggered = triggered
        return (actions[0] if single else actions), state

    def _rows_to_propose(self, forced: np.ndarray, deterministic: bool) -> np.ndarray | None:
        """The rows a feed-forward model is asked about when the fallback already drives ``forced`` ones:
        the others, padded up to ``crowdsim.rollout.MIN_POLICY_ROWS`` so that the network runs the code paths
        of a full batch (each row's action is then the same to the bit); None for all rows. A stochastic
        action, a stateful model or a small batch is always asked about every row."""
        if self._direct is None or not deterministic or len(forced) <= MIN_POLICY_ROWS or not forced.any():
            return None
        rows = padded_rows(~forced)
        return None if len(rows) == len(forced) else rows

    def _propose(
        self,
        observation: Any,
        single: bool,
        batch: int,
        state: Any,
        episode_start: Any,
        deterministic: bool,
        rows: np.ndarray | None = None,
    ) -> tuple[np.ndarray | None, Any, np.ndarray]:
        """The model's (B, 2) actions checked as the env checks actions, its state and its non-finite rows;
        ``None`` and every row fail safe when the model raises. With ``rows`` only those are asked about
        (:meth:`_rows_to_propose`); the others get a zero action, which the fallback replaces."""
        # what the model may see: the keys it was trained on and as many (nearest) pedestrians as it has
        # slots; the administrator and the fallback see the whole observation
        view = fit_to_space(observation, self._space)
        asked = batch if rows is None else len(rows)
        try:
            if self._direct is not None:
                if rows is not None:
                    view = {key: np.asarray(value)[rows] for key, value in view.items()}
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
        checked, non_finite = checked_actions(proposed, None if single else asked)
        checked = checked.reshape(asked, *ACTION_SHAPE).astype(dtype)
        if rows is None:
            return checked, state, non_finite
        every, failed = np.zeros((batch, *ACTION_SHAPE), dtype=dtype), np.zeros(batch, dtype=bool)
        every[rows], failed[rows] = checked, non_finite
        return every, state, failed
