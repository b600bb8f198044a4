"""The switching shield as rl_zoo3 runs see it: the ``flow_shield`` env wrapper and the ``--shield-*`` options.

``flow_shield`` is what a recipe's ``env_wrapper`` names (``sb3_crowdswitch.zoo.flow_shield``, re-exported by
:mod:`sb3_crowdswitch.zoo`) and what ``--shield-flow`` / ``--shield-setting`` put innermost around rl_zoo3's test
envs; :func:`split_shield_options` takes those options off an rl_zoo3 command line. Nothing here needs rl_zoo3:
the wrapper also serves a plain ``gymnasium`` loop.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym

from crowdsim import LinearPolicy, ORCAPolicy
from sb3_crowdswitch.shield.log import ShieldLog
from sb3_crowdswitch.shield.protocols import Fallback

__all__ = ["FALLBACKS", "SHIELD_OPTIONS", "flow_shield", "split_shield_options"]

#: the fallbacks ``flow_shield(fallback=...)`` may name (a recipe is a file: it names no class to import); each
#: makes a :class:`~sb3_crowdswitch.shield.Fallback`
FALLBACKS: dict[str, Callable[[], Fallback]] = {
    "orca": ORCAPolicy,
    "linear": LinearPolicy,
    "crowdsim.ORCAPolicy": ORCAPolicy,
    "crowdsim.LinearPolicy": LinearPolicy,
    "crowdsim.policies.ORCAPolicy": ORCAPolicy,
    "crowdsim.policies.LinearPolicy": LinearPolicy,
}


def _fallback(name: str) -> Fallback:
    if name not in FALLBACKS:
        raise ValueError(f"unknown fallback {name!r}; known: {sorted(FALLBACKS)}")
    return FALLBACKS[name]()


def flow_shield(
    env: gym.Env,
    flow: str | None = None,
    threshold: float | None = None,
    exit_threshold: float | None = None,
    min_dwell: int | None = None,
    fallback: str | None = None,
    verbose: int = 1,
    setting: str | None = None,
) -> gym.Env:
    """``SwitchingShield(env, load_administrator(flow), ...)`` for rl_zoo3's ``env_wrapper`` hyperparameter;
    with ``setting``, the administrator and triggers of that named setting of ``zoo/hyperparams/flow.yml``
    (:func:`sb3_crowdswitch.switch_setting`, which takes the loaded ``flow`` where the setting needs one).

    rl_zoo3 builds wrappers from YAML as ``wrapper(env, **kwargs)``, so everything is a plain value here: the
    administrator is a file written by ``FlowAdministrator.save`` or ``FlowEnsemble.save`` and ``fallback`` a name
    of :data:`FALLBACKS` (``orca``, ``linear`` or their class paths; default: the shield's own, ``ORCAPolicy``). The shield must be the
    innermost wrapper (first in an ``env_wrapper`` list): it reads the crowd ``Dict`` observation.

    :return: the shield inside a :class:`ShieldLog`, which prints how often the fallback drove on ``close()``.
    """
    # imported here: the shield and the flows are optional for train-only use of this module
    from sb3_crowdswitch.flows import load_administrator
    from sb3_crowdswitch.shield import SwitchingShield
    from sb3_crowdswitch.switch_settings import switch_setting

    if flow is None and setting is None:
        raise ValueError("flow_shield needs flow= (an administrator file) or setting= (a flow.yml setting)")
    administrator = None if flow is None else load_administrator(flow)
    triggers = []
    if setting is not None:
        administrator, triggers = switch_setting(setting, administrator)
    fallback_policy = _fallback(fallback) if fallback else None
    shield = SwitchingShield(
        env,
        administrator,
        fallback=fallback_policy,
        threshold=threshold,
        exit_threshold=exit_threshold,
        min_dwell=min_dwell,
        triggers=triggers,
    )
    return ShieldLog(shield, verbose=verbose)


SHIELD_OPTIONS = argparse.ArgumentParser(
    prog="python -m sb3_crowdswitch.zoo enjoy|record_video",
    add_help=False,
    allow_abbrev=False,
    description="Options added to rl_zoo3's (every other argument goes to rl_zoo3 unchanged):",
)
SHIELD_OPTIONS.add_argument(
    "--shield-flow",
    metavar="PATH",
    help="wrap the env in SwitchingShield(env, load_administrator(PATH)) (a FlowAdministrator or FlowEnsemble file)",
)
SHIELD_OPTIONS.add_argument(
    "--shield-setting",
    metavar="NAME",
    help="shield with the named setting of zoo/hyperparams/flow.yml (e.g. clearance: triggers alone, no "
    "--shield-flow; a fitted setting or a rule on one also needs its --shield-flow file)",
)
SHIELD_OPTIONS.add_argument(
    "--trust-zip",
    action="store_true",
    help="load a run's SB3 zip when no .safetensors model file lies beside it (unpickles: trusted input only)",
)
SHIELD_OPTIONS.add_argument("--shield-threshold", type=float, help="enter the fallback above this score")
SHIELD_OPTIONS.add_argument(
    "--shield-exit-threshold", type=float, help="leave the fallback at/below this score"
)
SHIELD_OPTIONS.add_argument("--shield-min-dwell", type=int, help="minimum consecutive steps on the fallback")
SHIELD_OPTIONS.add_argument(
    "--shield-fallback", metavar="CLASS", help="fallback policy class (default crowdsim.policies.ORCAPolicy)"
)


def split_shield_options(args: Sequence[str]) -> tuple[dict[str, Any] | None, bool, list[str]]:
    """Our ``--shield-*`` options as ``flow_shield`` kwargs (None without ``--shield-flow`` or
    ``--shield-setting``), ``--trust-zip``, and the rest.

    :raises ValueError: an unknown ``--shield-setting``, or a ``--shield-flow`` it needs and lacks (or refuses).
    """
    if "-h" in args or "--help" in args:
        SHIELD_OPTIONS.print_help()
        print()
    options, rest = SHIELD_OPTIONS.parse_known_args(list(args))
    extra = {
        "threshold": options.shield_threshold,
        "exit_threshold": options.shield_exit_threshold,
        "min_dwell": options.shield_min_dwell,
        "fallback": options.shield_fallback,
    }
    if options.shield_flow is None and options.shield_setting is None:
        given = [f"--shield-{k.replace('_', '-')}" for k, v in extra.items() if v is not None]
        if given:
            SHIELD_OPTIONS.error(f"{', '.join(given)} need(s) --shield-flow or --shield-setting")
        return None, options.trust_zip, rest
    shield: dict[str, Any] = {}
    if options.shield_setting is not None:
        from sb3_crowdswitch.switch_settings import needs_administrator

        needed = needs_administrator(options.shield_setting)  # an unknown name fails here, before rl_zoo3
        if needed != (options.shield_flow is not None):
            raise ValueError(
                f"--shield-setting {options.shield_setting}: "
                + (
                    "needs its fitted administrator file as --shield-flow"
                    if needed
                    else "takes no --shield-flow"
                )
            )
        shield["setting"] = options.shield_setting
    if options.shield_flow is not None:
        flow = Path(options.shield_flow).expanduser().resolve()
        if not flow.is_file():
            raise FileNotFoundError(f"--shield-flow: no administrator file at {str(flow)!r}")
        shield["flow"] = str(flow)
    return {**shield, **{k: v for k, v in extra.items() if v is not None}}, options.trust_zip, rest
