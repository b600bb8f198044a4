"""The typed experiment preset (one entry of ``zoo/experiments/reproduce.yml``) and the method record.

The preset file is the only copy of the experiment's numbers, its seeds included: the code reads them
through :class:`Preset` and never repeats them.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, field
from typing import Any

from crowdsim import ORCAPolicy
from sb3_crowdswitch.recipes import preset as read_preset

METHOD_KINDS = ("orca", "linear", "learning", "proposed", "random")


@dataclass(frozen=True)
class Method:
    """One evaluated method: a rule-based policy, the learned policy alone, the proposed switch in one
    administrator setting, or random switching at the rate that setting measured.

    :param kind: one of :data:`METHOD_KINDS`.
    :param setting: the administrator setting (``proposed`` and ``random`` only).
    """

    kind: str
    setting: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in METHOD_KINDS:
            raise ValueError(f"unknown method kind {self.kind!r}; known: {METHOD_KINDS}")
        if (self.setting is None) != (self.kind in ("orca", "linear", "learning")):
            raise ValueError(f"method kind {self.kind!r} takes a setting exactly when it switches")

    @property
    def name(self) -> str:
        """The name the tables and ``results.json`` use."""
        return {
            "orca": "ORCA",
            "linear": "Linear",
            "learning": "learning",
            "proposed": f"proposed ({self.setting})",
            "random": f"random switching ({self.setting} rate)",
        }[self.kind]

    @property
    def per_seed(self) -> bool:
        """Whether the method depends on the sweep seed (the learned model or an administrator)."""
        return self.kind not in ("orca", "linear")


@dataclass(frozen=True)
class Preset:
    """One preset of ``zoo/experiments/reproduce.yml``.

    :param name: the preset's name.
    :param n_cases: test cases per scenario (seeds 1000 .. 999 + n_cases).
    :param batch_size: cases simulated side by side.
    :param scenarios: scenario name -> ``CrowdNavEnv`` options, in the preset's order.
    :param train_env: the env id of the training data (AWAC and administrators).
    :param seeds: the sweep seeds: seed s trains AWAC with seed s and fits every administrator setting
        with flow seed s.
    :param n_timesteps: AWAC gradient steps (None: the AWAC recipe's).
    :param dataset_overrides: on top of the recipes' ``dataset`` blocks (AWAC and flow alike).
    :param flow_overrides: ``FlowAdministrator`` arguments on top of ``zoo/hyperparams/flow.yml``.
    :param flow_settings: the administrator settings to fit (None: all of ``flow.yml``).
    :param rule_settings: the ``rules`` of ``flow.yml`` to evaluate (None: all of them; they fit nothing).
    :param orca: ``ORCAPolicy`` options of the ORCA method and of the switching fallback.
    :param random_switch_seeds: random-switching seeds per scenario, or ``default``.
    :param random_switch_match: settings whose measured rate random switching copies.
    :param trajectory_examples: episodes per method in the trajectory figures.
    :param train_threads: torch threads of the AWAC and administrator fits. A fit's numbers depend on it
        (floating-point sums split across threads), so it is fixed by the preset, not taken from the machine,
        and is part of those tasks' keys; evaluations run on one thread.
    :param workers: local worker processes (a positive integer or ``auto``: one per core).
    :param paper_results: the published Tables I-II printed beside ours.
    :param paper_outcome_changes: the published Table III.
    """

    name: str
    n_cases: int
    batch_size: int
    scenarios: dict[str, dict]
    train_env: str
    seeds: tuple[int, ...]
    n_timesteps: int | None = None
    dataset_overrides: dict = field(default_factory=dict)
    flow_overrides: dict = field(default_factory=dict)
    flow_settings: tuple[str, ...] | None = None
    rule_settings: tuple[str, ...] | None = None
    orca: dict = field(default_factory=dict)
    random_switch_seeds: dict = field(default_factory=lambda: {"default": 1})
    random_switch_match: tuple[str, ...] = ()
    trajectory_examples: int = 4
    train_threads: int = 1
    workers: int | str = "auto"
    paper_results: dict = field(default_factory=dict)
    paper_outcome_changes: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("n_cases", "batch_size", "trajectory_examples", "train_threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"preset {self.name!r}: {name} must be a positive integer, got {value!r}")
        if not self.seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in self.seeds):
            raise ValueError(f"preset {self.name!r}: seeds must be a non-empty list of integers")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"preset {self.name!r}: seeds {list(self.seeds)} repeat a seed")
        if self.n_timesteps is not None and (not isinstance(self.n_timesteps, int) or self.n_timesteps < 1):
            raise ValueError(f"preset {self.name!r}: n_timesteps must be null or a positive integer")
        if "default" not in self.random_switch_seeds:
            raise ValueError(f"preset {self.name!r}: random_switch_seeds needs a 'default' entry")
        if self.workers != "auto" and (not isinstance(self.workers, int) or self.workers < 1):
            raise ValueError(f"preset {self.name!r}: workers must be a positive integer or 'auto'")
        known = set(inspect.signature(ORCAPolicy).parameters)
        unknown = set(self.orca) - known
        if unknown:
            raise ValueError(f"preset {self.name!r}: orca has unknown option(s) {sorted(unknown)}")

    @classmethod
    def load(cls, name: str, seeds: list[int] | tuple[int, ...] | None = None) -> Preset:
        """The preset ``name`` of ``zoo/experiments/reproduce.yml``, its seeds replaced by ``seeds`` if given.

        :raises ValueError: unknown preset, unknown key or a malformed value.
        """
        entry = read_preset(name)
        entry["scenarios"] = entry.pop("scenario_options")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(entry) - fields
        if unknown:
            raise ValueError(f"preset {name!r} has unknown key(s) {sorted(unknown)}; known: {sorted(fields)}")
        for key in ("seeds", "flow_settings", "rule_settings", "random_switch_match"):
            if entry.get(key) is not None:
                entry[key] = tuple(entry[key])
        if seeds is not None:
            entry["seeds"] = tuple(int(s) for s in seeds)
        return cls(name=name, **entry)

    def with_seeds(self, seeds: list[int] | tuple[int, ...]) -> Preset:
        """The same preset over other seeds."""
        return dataclasses.replace(self, seeds=tuple(int(s) for s in seeds))

    def orca_options(self) -> dict[str, Any]:
        """Every ``ORCAPolicy`` option, the preset's over the defaults: the key of what the fallback does."""
        defaults = {
            name: p.default
            for name, p in inspect.signature(ORCAPolicy).parameters.items()
            if p.default is not p.empty
        }
        return {**defaults, **self.orca}

    def switch_seeds(self, scenario: str) -> int:
        """Random-switching seeds in ``scenario``."""
        return int(self.random_switch_seeds.get(scenario, self.random_switch_seeds["default"]))

    def methods(self, settings: list[str]) -> list[Method]:
        """Every evaluated method, in the tables' order, for the administrator ``settings`` (fitted ones,
        then rules)."""
        return (
            [Method("orca"), Method("linear"), Method("learning")]
            + [Method("proposed", s) for s in settings]
            + [Method("random", s) for s in self.random_switch_match]
        )

    def legacy_settings(self) -> dict[str, Any]:
        """The preset as the plain dict older callers read (``recipes.preset``'s layout, first seed as
        ``train_seed``)."""
        document = dataclasses.asdict(self)
        document["scenario_options"] = document.pop("scenarios")
        document["scenarios"] = list(self.scenarios)
        document["train_seed"] = self.seeds[0]
        return document


def as_preset(settings: Preset | dict[str, Any], name: str = "custom") -> Preset:
    """A :class:`Preset` from itself or from ``recipes.preset``'s plain dict (``train_seed`` or ``seeds``)."""
    if isinstance(settings, Preset):
        return settings
    entry = {k: v for k, v in settings.items() if k in {f.name for f in dataclasses.fields(Preset)}}
    entry["scenarios"] = dict(settings["scenario_options"])
    entry["seeds"] = tuple(settings["seeds"]) if "seeds" in settings else (int(settings["train_seed"]),)
    for key in ("flow_settings", "rule_settings", "random_switch_match"):
        if entry.get(key) is not None:
            entry[key] = tuple(entry[key])
    entry.pop("name", None)
    return Preset(name=settings.get("name", name), **entry)
