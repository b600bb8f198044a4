"""Locating and reading the YAML recipes under ``zoo/`` (the only copy of experiment numbers)."""

from __future__ import annotations

import os
from pathlib import Path

import yaml

ZOO_ENV = "CROWDSWITCH_ZOO"


def zoo_dir() -> Path:
    """The recipe folder: ``$CROWDSWITCH_ZOO``, else the repository's ``zoo/`` next to the package."""
    override = os.environ.get(ZOO_ENV)
    path = Path(override) if override else Path(__file__).resolve().parent.parent / "zoo"
    if not path.is_dir():
        raise FileNotFoundError(f"recipe folder {path} not found; set ${ZOO_ENV} to the zoo/ directory")
    return path


def load_recipe(relative: str) -> dict:
    """Read ``zoo/<relative>`` (YAML) as a dict, with a clear error when it is missing or malformed."""
    path = zoo_dir() / relative
    if not path.is_file():
        raise FileNotFoundError(f"recipe {path} not found")
    with path.open() as handle:
        data = yaml.safe_load(handle)
    if not isinstance(data, dict):
        raise ValueError(f"recipe {path} must hold a mapping, got {type(data).__name__}")
    return data


def preset(name: str) -> dict:
    """One preset of ``zoo/experiments/reproduce.yml`` with its scenario table attached."""
    recipe = load_recipe("experiments/reproduce.yml")
    presets = recipe.get("presets", {})
    if name not in presets:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(presets)}")
    chosen = dict(presets[name])
    unknown = [s for s in chosen["scenarios"] if s not in recipe["scenarios"]]
    if unknown:
        raise ValueError(f"preset {name!r} names undefined scenario(s) {unknown}")
    chosen["scenario_options"] = {s: recipe["scenarios"][s] for s in chosen["scenarios"]}
    chosen["paper_results"] = recipe.get("paper_results", {})
    chosen["paper_outcome_changes"] = recipe.get("paper_outcome_changes", {})
    return chosen
