"""Switching between a learned policy and a rule-based fallback: a gymnasium shield, an SB3-style policy and the
paper's random-switching baseline.

Both :class:`SwitchingShield` (inside an env) and :class:`SwitchingPolicy` (around ``predict``, for deployment and
batched evaluation) make the same decision with the same steps (:mod:`~sb3_crowdswitch.shield.decision`): score
the observation with an :class:`Administrator` (:class:`~sb3_crowdswitch.FlowAdministrator` or
:class:`RandomSwitch`), feed the score to a :class:`HysteresisSwitch`, ask the extra :class:`SwitchTrigger` s
about the proposed action, and execute the :class:`Fallback`'s action (default ``ORCAPolicy``) while it is active.

Modules: :mod:`~sb3_crowdswitch.shield.protocols` (what is accepted), :mod:`~sb3_crowdswitch.shield.hysteresis`
(the switch), :mod:`~sb3_crowdswitch.shield.switching` (the parts both are built from, out of their shared
options), :mod:`~sb3_crowdswitch.shield.decision` (the shared steps), :mod:`~sb3_crowdswitch.shield.wrapper`
(the gymnasium wrapper), :mod:`~sb3_crowdswitch.shield.policy` (the policy), :mod:`~sb3_crowdswitch.shield.direct`
(SB3's ``predict`` without its per-call machinery), :mod:`~sb3_crowdswitch.shield.random_switch` (the baseline),
:mod:`~sb3_crowdswitch.shield.log` (a run-long count of what a shield did).
"""

from sb3_crowdswitch.shield.decision import Triggers, checked_actions, fallback_actions, score_rows
from sb3_crowdswitch.shield.direct import DirectSB3Policy, direct_policy
from sb3_crowdswitch.shield.hysteresis import HysteresisSwitch
from sb3_crowdswitch.shield.log import ShieldLog
from sb3_crowdswitch.shield.policy import SwitchingPolicy
from sb3_crowdswitch.shield.protocols import Administrator, Fallback, SwitchTrigger
from sb3_crowdswitch.shield.random_switch import RandomSwitch
from sb3_crowdswitch.shield.switching import Switching, SwitchOptions, SwitchSettings
from sb3_crowdswitch.shield.wrapper import SwitchingShield

__all__ = [
    "Administrator",
    "DirectSB3Policy",
    "Fallback",
    "HysteresisSwitch",
    "RandomSwitch",
    "ShieldLog",
    "SwitchOptions",
    "SwitchSettings",
    "SwitchTrigger",
    "Switching",
    "SwitchingPolicy",
    "SwitchingShield",
    "Triggers",
    "checked_actions",
    "direct_policy",
    "fallback_actions",
    "score_rows",
]
