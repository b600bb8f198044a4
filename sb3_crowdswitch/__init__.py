"""sb3-crowdswitch: offline AWAC for SB3, the flow-based switching administrator and the shield.

The names below are imported on first use (PEP 562): ``import sb3_crowdswitch`` alone loads neither torch
nor Stable-Baselines3, so a process that needs only part of the package (a worker drawing figures, the
command line's help) starts in about a second instead of four. ``crowdsim`` is imported at once, so its
environments are registered with gymnasium as before.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

import crowdsim  # noqa: F401  (registers the crowdsim/... environments)

if TYPE_CHECKING:  # what type checkers and IDEs see: the same names, imported eagerly
    from sb3_crowdswitch.awac import AWAC
    from sb3_crowdswitch.extractors import RelationalGraphExtractor
    from sb3_crowdswitch.flows import FlowAdministrator, FlowEnsemble
    from sb3_crowdswitch.shield import RandomSwitch, SwitchingPolicy, SwitchingShield
    from sb3_crowdswitch.switch_settings import switch_setting

#: each public name and the module it comes from
_SOURCES = {
    "AWAC": "sb3_crowdswitch.awac",
    "FlowAdministrator": "sb3_crowdswitch.flows",
    "FlowEnsemble": "sb3_crowdswitch.flows",
    "RandomSwitch": "sb3_crowdswitch.shield",
    "RelationalGraphExtractor": "sb3_crowdswitch.extractors",
    "SwitchingPolicy": "sb3_crowdswitch.shield",
    "SwitchingShield": "sb3_crowdswitch.shield",
    "switch_setting": "sb3_crowdswitch.switch_settings",
}

__all__ = [  # the keys of _SOURCES, spelled out for linters and star-imports
    "AWAC",
    "FlowAdministrator",
    "FlowEnsemble",
    "RandomSwitch",
    "RelationalGraphExtractor",
    "SwitchingPolicy",
    "SwitchingShield",
    "switch_setting",
]


def __getattr__(name: str) -> Any:
    source = _SOURCES.get(name)
    if source is None:
        raise AttributeError(f"module 'sb3_crowdswitch' has no attribute {name!r}")
    value = getattr(import_module(source), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
