"""What :class:`SwitchingShield` and :class:`SwitchingPolicy` decide with, set up in one place: the administrator,
the fallback, the hysteresis switch and the extra triggers, from the options both take."""

from __future__ import annotations

from collections.abc import Sequence

from typing_extensions import TypedDict, Unpack

from crowdsim.policies import ORCAPolicy
from sb3_crowdswitch.shield.decision import Triggers, checked_fallback
from sb3_crowdswitch.shield.hysteresis import HysteresisSwitch
from sb3_crowdswitch.shield.protocols import Administrator, Fallback, SwitchTrigger


class SwitchSettings(TypedDict, total=False):
    """The hysteresis settings, by keyword (:meth:`HysteresisSwitch.from_administrator`'s)."""

    threshold: float | None
    exit_threshold: float | None
    min_dwell: int | None


class SwitchOptions(SwitchSettings, total=False):
    """The switching options the shield and the switching policy take by keyword (see :class:`Switching`)."""

    fallback: Fallback | None
    triggers: Sequence[SwitchTrigger]


class Switching:
    """
    The parts of a switching decision: ``administrator``, ``fallback``, ``switch`` (a
    :class:`~sb3_crowdswitch.shield.HysteresisSwitch`) and ``triggers``.

    The hysteresis settings (:class:`SwitchSettings`, by keyword): ``threshold``, enter the fallback above this
    score; ``exit_threshold``, leave it at or below this score (default: the administrator's when ``threshold``
    is not given, else ``threshold``); ``min_dwell``, the minimum consecutive fallback steps once it takes over.
    Their defaults are the administrator's (for a ``FlowAdministrator.paper()``: the mean threshold and a
    memoryless switch; ``min_dwell`` 1 where it has none), read when the shield or policy is built.

    :param administrator: ``FlowAdministrator``, ``RandomSwitch`` or anything with ``score`` and ``threshold``.
    :param fallback: a :class:`~sb3_crowdswitch.shield.Fallback` (default ``ORCAPolicy()``).
    :param triggers: extra :class:`~sb3_crowdswitch.shield.SwitchTrigger` s, asked with the (batched)
        observation and the proposed actions for the rows the learned policy would drive; any one that fires
        hands its rows to the fallback (as fail-safe rows).
    :param settings: ``threshold``, ``exit_threshold``, ``min_dwell`` (above), the keywords of
        :meth:`HysteresisSwitch.from_administrator`.
    """

    def __init__(
        self,
        administrator: Administrator,
        *,
        fallback: Fallback | None = None,
        triggers: Sequence[SwitchTrigger] = (),
        **settings: Unpack[SwitchSettings],
    ) -> None:
        self.administrator = administrator
        self.fallback = ORCAPolicy() if fallback is None else checked_fallback(fallback)
        self.switch = HysteresisSwitch.from_administrator(administrator, **settings)
        self.triggers = Triggers(triggers)

    @property
    def threshold(self) -> float:
        return self.switch.enter_threshold

    @property
    def exit_threshold(self) -> float:
        return self.switch.exit_threshold

    @property
    def trigger_names(self) -> tuple[str, ...]:
        """Names of the triggers (the columns of a switching policy's ``last_triggered``)."""
        return self.triggers.names
