"""``crowdswitch reproduce --check``: read every recipe the reproduction (and its optional stages) use, build
its task graph and print the plan -- each task, cached or to run -- without running anything.

A malformed or missing recipe, an unknown preset or setting fails here as it would at the start of the real
run (a ValueError or FileNotFoundError naming it), so a new install or an edited recipe is checked in seconds.
"""

from __future__ import annotations

import os
from pathlib import Path

from sb3_crowdswitch.recipes import check_recipes, zoo_dir
from sb3_crowdswitch.sweep import Preset, Storage, build_graph


def reproduction_plan(
    out: str | os.PathLike,
    preset: str,
    seed: int | None = None,
    storage: str | os.PathLike | None = None,
    with_online_agents: bool = False,
) -> list[str]:
    """The plan of ``crowdswitch reproduce --out OUT --preset PRESET`` as lines of text.

    :param out: the output folder (its ``cache`` says what is done)
    :param preset: a preset of ``zoo/experiments/reproduce.yml``
    :param seed: the seed (default: the preset's)
    :param storage: the cache directory's parent (default ``out``)
    :param with_online_agents: also plan the shielded-agents study (its recipes are read either way)
    """
    found = check_recipes()
    chosen = Preset.load(preset, None if seed is None else [seed])
    graph = build_graph(chosen)
    stores = Storage.at(Path(storage or out))
    lines = [f"[check] {len(found)} recipe files read from {zoo_dir()}"]
    lines.append(
        f"[check] preset {preset}: seeds {list(chosen.seeds)}, {len(chosen.scenarios)} scenarios x "
        f"{chosen.n_cases} cases, settings {', '.join(graph.settings)}; {len(graph.tasks)} tasks"
    )
    for task in graph.tasks.values():
        lines.append(f"  {'cached' if task.done(stores) else 'to run':<7} {task.label}  [{task.key}]")
    if with_online_agents:
        from sb3_crowdswitch.online_agents import study_plan

        lines += study_plan(preset, stores)
    return lines


def print_plan(*args, **kwargs) -> int:
    """Print :func:`reproduction_plan` (same arguments); returns the exit status 0."""
    print("\n".join(reproduction_plan(*args, **kwargs)), flush=True)
    return 0
