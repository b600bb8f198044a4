"""Turning a command-line policy name into a policy object."""

from __future__ import annotations

from pathlib import Path

from crowdsim import LinearPolicy, ORCAPolicy

RULE_BASED = {"orca": ORCAPolicy, "linear": LinearPolicy}


def load_policy(name: str):
    """``orca`` / ``linear`` or the path of a saved AWAC zip (loaded on the CPU)."""
    if name.lower() in RULE_BASED:
        return RULE_BASED[name.lower()]()
    path = Path(name)
    if not path.exists() and not path.with_suffix(".zip").exists():
        raise FileNotFoundError(f"policy {name!r} is neither {sorted(RULE_BASED)} nor an existing model file")
    from sb3_crowdswitch.awac import AWAC

    return AWAC.load(path, device="cpu")
