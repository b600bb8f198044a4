"""The named switch settings of ``zoo/hyperparams/flow.yml``, as one shield's administrator and triggers.

Two kinds of named settings live in an env's entry of that recipe: ``settings`` (a flow administrator to fit,
built by :func:`sb3_crowdswitch.flows.make_administrator`) and ``rules`` (settings that fit nothing: a shield
made of :mod:`~sb3_crowdswitch.triggers` on top of an administrator that never switches, or on top of a
fitted setting). A rule reads::

    clearance: {administrator: none, min_dwell: 1, triggers: [{kind: clearance, horizon: 3.0, margin: 0.2}]}

``administrator`` is ``none`` (:class:`~sb3_crowdswitch.triggers.NeverSwitch`: the triggers alone decide) or
the name of a fitted setting whose administrator the caller passes; ``min_dwell`` (``none`` only) is how long
a triggered row stays on the fallback. :func:`switch_setting` turns either kind into the
``(administrator, triggers)`` pair that ``SwitchingShield(env, administrator, triggers=triggers)``,
``SwitchingPolicy(model, administrator, triggers=triggers)``, the rl_zoo3 integration's ``--shield-setting`` and
the reproduction's sweep all take.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sb3_crowdswitch.recipes import load_recipe
from sb3_crowdswitch.triggers import NeverSwitch, SwitchTrigger, make_triggers

__all__ = [
    "DEFAULT_ENV",
    "RULE_KEYS",
    "fit_signature",
    "fitted_setting_hparams",
    "needs_administrator",
    "reuse_fit",
    "rule_settings",
    "rule_shield",
    "switch_setting",
]

#: the env id whose recipe entry is read by default: the administrators' training data
DEFAULT_ENV = "crowdsim/SquareCrossing-v0"
#: what a ``rules`` entry may hold
RULE_KEYS = ("administrator", "min_dwell", "triggers")
_RECIPE = "hyperparams/flow.yml"


def _entry(env_id: str) -> Mapping[str, Any]:
    recipe = load_recipe(_RECIPE)
    if env_id not in recipe:
        raise ValueError(f"zoo/{_RECIPE} has no entry for {env_id!r}; known: {sorted(recipe)}")
    return recipe[env_id]


def fitted_setting_hparams(
    name: str, overrides: Mapping[str, Any] | None = None, env_id: str = DEFAULT_ENV
) -> dict[str, Any]:
    """The administrator arguments of the fitted setting ``name``: the entry's ``network`` block, then
    ``overrides`` (a preset's ``flow_overrides``), then the setting's own values, later ones winning.

    :raises ValueError: ``name`` is not a ``settings`` entry of ``env_id``.
    """
    entry = _entry(env_id)
    fitted = entry.get("settings", {})
    if name not in fitted:
        raise ValueError(f"zoo/{_RECIPE} [{env_id}] has no fitted setting {name!r}; known: {sorted(fitted)}")
    return {**entry.get("network", {}), **(overrides or {}), **fitted[name]}


def _single_config(hparams: Mapping[str, Any]) -> Any:
    """The :class:`~sb3_crowdswitch.flows.config.AdministratorConfig` of one flow of ``hparams`` (its
    ``members`` count aside)."""
    from sb3_crowdswitch.flows.administrator import administrator_config

    return administrator_config(**{k: v for k, v in hparams.items() if k != "members"})


def fit_signature(hparams: Mapping[str, Any]) -> str | None:
    """What fitting a single flow administrator with ``hparams`` depends on -- its network and training
    options, not its decision options -- as a string (``None`` for an ensemble). Two settings with the same
    signature fitted on the same data give the same flow: :func:`reuse_fit` makes one from the other."""
    import dataclasses
    import json

    if int(hparams.get("members", 1)) > 1:
        return None
    config = _single_config(hparams)
    parts = {"network": dataclasses.asdict(config.network), "training": dataclasses.asdict(config.training)}
    return json.dumps(parts, sort_keys=True)


def reuse_fit(administrator: Any, hparams: Mapping[str, Any]) -> Any:
    """The fitted ``administrator`` as the setting ``hparams`` describes (same :func:`fit_signature`): a copy
    sharing its flow, with that setting's name and decision options and thresholds recomputed from the fit's
    stored scores -- what fitting ``hparams`` from scratch gives.

    :raises ValueError: ``hparams`` needs another fit (network or training options differ).
    """
    import dataclasses

    config = _single_config(hparams)
    if (config.network, config.training) != (administrator.network, administrator.training):
        raise ValueError(f"setting {config.setting!r} needs a fit of its own: its network or training differ")
    copy = administrator.configure(**dataclasses.asdict(config.decision))
    copy.config = config
    return copy


def _checked_rule(name: str, rule: Any, fitted: Mapping[str, Any]) -> dict[str, Any]:
    """``rule`` with its defaults, its trigger list built once to check it."""
    if not isinstance(rule, Mapping):
        raise ValueError(f"rule setting {name!r} must be a mapping of {RULE_KEYS}, got {rule!r}")
    unknown = sorted(set(rule) - set(RULE_KEYS))
    if unknown:
        raise ValueError(f"rule setting {name!r} has unknown key(s) {unknown}; known: {list(RULE_KEYS)}")
    administrator = rule.get("administrator", "none")
    if administrator != "none" and administrator not in fitted:
        raise ValueError(
            f"rule setting {name!r}: administrator must be 'none' or a fitted setting of {sorted(fitted)}, "
            f"got {administrator!r}"
        )
    if administrator != "none" and "min_dwell" in rule:
        raise ValueError(f"rule setting {name!r}: min_dwell belongs to the fitted setting {administrator!r}")
    if "triggers" not in rule or not rule["triggers"]:
        raise ValueError(f"rule setting {name!r} needs a non-empty 'triggers' list")
    try:
        make_triggers(rule["triggers"])
        NeverSwitch(rule.get("min_dwell", 1))
    except (TypeError, ValueError) as err:
        raise ValueError(f"rule setting {name!r}: {err}") from None
    return {
        "administrator": administrator,
        "min_dwell": rule.get("min_dwell", 1),
        "triggers": rule["triggers"],
    }


def rule_settings(env_id: str = DEFAULT_ENV) -> dict[str, dict[str, Any]]:
    """The ``rules`` of ``env_id``'s entry of ``zoo/hyperparams/flow.yml``, checked, with their defaults
    (``administrator: none``, ``min_dwell: 1``): plain values, fit for a sweep task's parameters.

    :raises ValueError: a malformed rule, a bad trigger spec, or a rule named like a fitted setting.
    """
    entry = _entry(env_id)
    fitted, rules = entry.get("settings", {}), entry.get("rules") or {}
    if not isinstance(rules, Mapping):
        raise ValueError(f"zoo/{_RECIPE} [{env_id}] rules must be a mapping of named rules")
    clash = sorted(set(rules) & set(fitted))
    if clash:
        raise ValueError(f"zoo/{_RECIPE} [{env_id}]: {clash} named both as a setting and as a rule")
    return {name: _checked_rule(name, rule, fitted) for name, rule in rules.items()}


def _rule_of(name: str, env_id: str) -> dict[str, Any]:
    """The checked rule of ``name``, a fitted setting read as a rule on itself without triggers."""
    rules = rule_settings(env_id)
    fitted = _entry(env_id).get("settings", {})
    if name not in rules and name not in fitted:
        raise ValueError(
            f"unknown switch setting {name!r}; zoo/{_RECIPE} [{env_id}] has settings {sorted(fitted)} "
            f"and rules {sorted(rules)}"
        )
    return rules.get(name, {"administrator": name, "triggers": []})


def needs_administrator(name: str, env_id: str = DEFAULT_ENV) -> bool:
    """Whether :func:`switch_setting` needs the caller's fitted administrator for ``name``.

    :raises ValueError: an unknown name or a malformed rule.
    """
    return _rule_of(name, env_id)["administrator"] != "none"


def switch_setting(
    name: str, administrator: Any = None, env_id: str = DEFAULT_ENV
) -> tuple[Any, list[SwitchTrigger]]:
    """The shield of the named setting ``name``: ``(administrator, triggers)``.

    A rule with ``administrator: none`` gives :class:`~sb3_crowdswitch.triggers.NeverSwitch` and its
    triggers; a rule on a fitted setting, or a fitted setting itself (no triggers), gives the caller's
    ``administrator`` (fitted for that setting: this function fits nothing) and the rule's triggers.

    :param name: a ``settings`` or ``rules`` entry of ``env_id`` in ``zoo/hyperparams/flow.yml``.
    :param administrator: the fitted administrator, for settings that need one; refused for an
        ``administrator: none`` rule (it would be silently dropped).
    :param env_id: whose recipe entry to read (default: the administrators' training env).
    :raises ValueError: an unknown name, a malformed rule, a missing or superfluous administrator.
    """
    return rule_shield(_rule_of(name, env_id), administrator, name)


def rule_shield(
    rule: Mapping[str, Any], administrator: Any = None, name: str = "rule"
) -> tuple[Any, list[SwitchTrigger]]:
    """``(administrator, triggers)`` of one checked rule (an entry of :func:`rule_settings`), without
    reading the recipe: what a sweep task builds from its own parameters.

    :param rule: ``{administrator, min_dwell, triggers}`` as :func:`rule_settings` gives it.
    :param administrator: the fitted administrator when ``rule["administrator"]`` names a setting.
    :param name: the setting's name, for the error messages.
    """
    if rule["administrator"] == "none":
        if administrator is not None:
            raise ValueError(f"setting {name!r} uses no administrator (triggers alone), yet one was given")
        return NeverSwitch(rule["min_dwell"]), make_triggers(rule["triggers"])
    if administrator is None:
        raise ValueError(
            f"setting {name!r} needs the fitted administrator of setting {rule['administrator']!r} "
            "(e.g. load_administrator(path))"
        )
    return administrator, make_triggers(rule["triggers"])
