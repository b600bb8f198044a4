"""Locating and reading the YAML recipes under ``zoo/`` (the only copy of experiment numbers).

The recipes live once, in the repository's ``zoo/`` folder; the wheel ships that folder as the data package
:data:`RECIPE_PACKAGE` (``pyproject.toml`` maps it onto ``zoo/``), read with :mod:`importlib.resources`. A
source checkout (an editable install included) reads ``zoo/`` beside the package; ``$CROWDSWITCH_ZOO`` points
anywhere else (your own copy of the recipes).
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

import yaml

ZOO_ENV = "CROWDSWITCH_ZOO"
#: the import name under which an installed wheel holds the ``zoo/`` files
RECIPE_PACKAGE = "sb3_crowdswitch.zoo_recipes"
#: the recipe files the package ships (paths relative to the recipe folder)
RECIPE_FILES = (
    "experiments/reproduce.yml",
    "experiments/online_agents.yml",
    "hyperparams/awac.yml",
    "hyperparams/flow.yml",
    "hyperparams/ppo.yml",
    "hyperparams/sac.yml",
    "hyperparams/tqc.yml",
)


def _installed_dir() -> Path | None:
    """The wheel's recipe folder, or None when the package data is absent (a source checkout)."""
    try:
        folder = importlib.resources.files(RECIPE_PACKAGE)
    except ModuleNotFoundError:
        return None
    # a wheel installs the package as plain files; a zipped install would give no folder to hand to rl_zoo3
    path = Path(str(folder)) if isinstance(folder, Path) else None
    return path if path is not None and path.is_dir() else None


def zoo_dir() -> Path:
    """The recipe folder: ``$CROWDSWITCH_ZOO``, else the installed package data, else ``zoo/`` beside the
    source tree.

    :raises FileNotFoundError: the chosen folder does not exist
    """
    override = os.environ.get(ZOO_ENV)
    if override:
        path = Path(override).expanduser()
        if not path.is_dir():
            raise FileNotFoundError(f"${ZOO_ENV} = {override!r} is not a folder")
        return path
    installed = _installed_dir()
    if installed is not None:
        return installed
    path = Path(__file__).resolve().parent.parent / "zoo"
    if not path.is_dir():
        raise FileNotFoundError(
            f"no recipe folder: the package data {RECIPE_PACKAGE} is missing and {path} does not exist; "
            f"reinstall the package or set ${ZOO_ENV} to a zoo/ directory"
        )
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


def check_recipes() -> dict[str, Path]:
    """Read every recipe of :data:`RECIPE_FILES` (and each reproduction preset); returns name -> path.

    :raises FileNotFoundError | ValueError: the first recipe that is missing or malformed
    """
    found = {}
    for relative in RECIPE_FILES:
        load_recipe(relative)
        found[relative] = zoo_dir() / relative
    for name in load_recipe("experiments/reproduce.yml").get("presets", {}):
        preset(name)
    return found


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
