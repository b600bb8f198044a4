"""What the shield and the switching policy accept: an administrator, a fallback and extra switch triggers."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


class Administrator(Protocol):
    """What a switching administrator provides: ``score(obs)`` (higher = less familiar) and a ``threshold``;
    optionally ``exit_threshold`` and ``min_dwell`` as defaults for the switch.

    ``score`` takes one crowd observation (returns a scalar) or a batch (returns (B,) scores);
    :class:`~sb3_crowdswitch.FlowAdministrator`, :class:`~sb3_crowdswitch.FlowEnsemble` and
    :class:`~sb3_crowdswitch.RandomSwitch` are administrators.
    """

    threshold: float

    def score(self, observation: Any) -> Any: ...


@runtime_checkable
class Fallback(Protocol):
    """The rule-based policy that drives while the learned one is switched off, with SB3's ``predict``.

    ``predict`` is called with a *batched* crowd observation (a dict with a leading batch axis, the whole
    crowd: no fitting to a model's slots) and ``deterministic=True``, and returns ``(actions, state)`` with
    actions of shape (B, 2) in the env's action units; rows it cannot plan may be non-finite (the robot then
    stops). An optional ``start(case_seeds)`` is called when a batch of episodes starts
    (:func:`crowdsim.rollout.rollout`). :class:`crowdsim.ORCAPolicy` (the default) and
    :class:`crowdsim.LinearPolicy` are fallbacks.
    """

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]: ...


class SwitchTrigger(Protocol):
    """An extra reason to hand rows to the fallback, beside the administrator's score.

    Called once per decision with the *batched* crowd observation (the env's observation with a leading
    batch axis, the whole crowd) and the proposed actions (B, 2) float, it returns a bool mask (B,): True
    hands that row to the fallback for this step (as a fail-safe row: ``min_dwell`` then holds it there).
    A trigger that raises, or returns NaN for a row, hands the rows concerned to the fallback; one whose
    first answer has the wrong shape or type is refused with a ValueError (a trigger that later changes
    shape fails safe). A ``name`` attribute, if present, is how it is reported (else its function or class
    name).
    """

    def __call__(self, observation: dict[str, np.ndarray], actions: np.ndarray) -> np.ndarray: ...
