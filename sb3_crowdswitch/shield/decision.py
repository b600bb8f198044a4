"""The steps of one switching decision, shared by :class:`SwitchingShield` and :class:`SwitchingPolicy`: score the
rows, check the proposed actions as the env does, ask the extra triggers, and get the fallback's actions. Each
step fails safe: a row it cannot decide goes to the fallback, a row the fallback cannot plan stops."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from crowdsim.actions import ACTION_SHAPE, check_actions
from crowdsim.observation import finite_rows
from sb3_crowdswitch.shield.protocols import Administrator, Fallback, SwitchTrigger


def score_rows(
    administrator: Administrator, obs: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Scores (B,) and fail-safe rows (B,): non-finite observations and administrator errors go to the fallback.

    :param obs: a batched crowd observation.
    :return: ``(scores, failsafe, error)``; scores are NaN where no score could be computed.
    """
    ok = finite_rows(obs)
    batch = len(ok)
    scores = np.full(batch, np.nan)
    error = None
    every = bool(ok.all())
    if every or ok.any():
        subset = obs if every else {k: v[ok] for k, v in obs.items()}
        asked = batch if every else int(ok.sum())
        try:
            values = np.array(administrator.score(subset), dtype=np.float64).reshape(-1)  # a copy of its own
            if len(values) != asked:
                raise ValueError(f"administrator returned {len(values)} scores for {asked} observations")
            if every:
                scores = values
            else:
                scores[ok] = values
        except Exception as err:  # fail safe: any administrator failure hands control to the fallback
            error = f"{type(err).__name__}: {err}"
            warnings.warn(
                f"switching administrator failed, using the fallback: {error}", RuntimeWarning, stacklevel=3
            )
    return scores, np.isnan(scores), error


def fallback_actions(fallback: Fallback, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The fallback's actions for the rows of a batched ``obs``, with rows it cannot plan replaced by zeros (stop).

    :return: ``(actions (B, 2) float64, failed (B,) bool)``.
    """
    batch = len(obs["robot"])
    try:
        actions = np.asarray(fallback.predict(obs, deterministic=True)[0], dtype=np.float64).reshape(
            batch, *ACTION_SHAPE
        )
    except Exception as err:
        warnings.warn(f"fallback failed, stopping: {type(err).__name__}: {err}", RuntimeWarning, stacklevel=3)
        return np.zeros((batch, *ACTION_SHAPE)), np.ones(batch, dtype=bool)
    failed = ~np.isfinite(actions).all(axis=1)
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


def checked_fallback(fallback: Any) -> Fallback:
    """``fallback`` if it has a ``predict`` (the :class:`Fallback` protocol), else a TypeError."""
    if not isinstance(fallback, Fallback):
        raise TypeError(
            f"fallback must be a policy with predict(observation, state, episode_start, deterministic) "
            f"(the Fallback protocol), got {type(fallback).__name__}"
        )
    return fallback


def trigger_name(trigger: SwitchTrigger) -> str:
    """How a trigger is reported: its ``name``, else its function or class name."""
    name = getattr(trigger, "name", None) or getattr(trigger, "__name__", None) or type(trigger).__name__
    return str(name)


class Triggers:
    """The extra switch triggers of one shield or policy (:class:`SwitchTrigger`), asked together.

    :param triggers: the triggers, in the order they are reported.
    """

    def __init__(self, triggers: Sequence[SwitchTrigger]) -> None:
        if callable(triggers) or isinstance(triggers, str | bytes):
            raise TypeError("triggers must be a sequence of triggers (put a single trigger in a list)")
        self.triggers = tuple(triggers)
        for trigger in self.triggers:
            if not callable(trigger):
                raise TypeError(f"a switch trigger must be callable, got {type(trigger).__name__}")
        self.names = tuple(trigger_name(t) for t in self.triggers)
        self._answered = [False] * len(self.triggers)  # a first answer of the wrong shape is refused

    def __len__(self) -> int:
        return len(self.triggers)

    def fire(
        self, obs: dict[str, np.ndarray], actions: np.ndarray, rows: np.ndarray
    ) -> tuple[np.ndarray, str | None]:
        """Which triggers fire for which of ``rows`` (the rows the learned policy would drive).

        :param obs: the batched crowd observation (B rows).
        :param actions: the proposed (B, 2) actions.
        :param rows: (B,) bool, the rows to ask about; the others never count as triggered.
        :return: ``(fired (B, T) bool, error)``; a trigger that fails fires for every asked row.
        """
        batch = len(rows)
        fired = np.zeros((batch, len(self.triggers)), dtype=bool)
        if not rows.any():
            return fired, None
        view = {key: _read_only(value) for key, value in obs.items()}
        proposed = _read_only(np.asarray(actions, dtype=np.float64))
        errors = []
        for k, trigger in enumerate(self.triggers):
            try:
                mask = self._mask(k, trigger(view, proposed), batch)
            except _WrongShape:
                raise
            except Exception as err:  # fail safe: a trigger that cannot answer hands the rows over
                errors.append(f"{self.names[k]}: {type(err).__name__}: {err}")
                mask = np.ones(batch, dtype=bool)
            fired[:, k] = mask & rows
        error = "; ".join(errors) or None
        if error is not None:
            warnings.warn(f"switch trigger failed, using the fallback: {error}", RuntimeWarning, stacklevel=3)
        return fired, error

    def _mask(self, k: int, answer: Any, batch: int) -> np.ndarray:
        mask = np.asarray(answer)
        if mask.shape != (batch,) or mask.dtype.kind not in "bif":
            problem = (
                f"switch trigger {self.names[k]!r} must return a bool mask of shape ({batch},), "
                f"got {mask.dtype} of shape {mask.shape}"
            )
            if not self._answered[k]:
                raise _WrongShape(problem)
            raise ValueError(problem)  # after a good first answer: fail safe (caught by fire)
        self._answered[k] = True
        if mask.dtype.kind == "f":
            return np.isnan(mask) | (mask != 0)  # NaN: no answer, fail safe
        return mask.astype(bool)


class _WrongShape(ValueError):
    """A trigger's first answer has the wrong shape or type: a configuration error, raised."""


def _read_only(value: np.ndarray) -> np.ndarray:
    view = np.asarray(value).view()
    view.flags.writeable = False
    return view
