"""Reading a finished sweep back from its storage: per-seed results, mean +- std over seeds, the tables and
the figures with error bars."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crowdsim.rollout import Episode
from sb3_crowdswitch.evaluation import metrics, outcome_changes
from sb3_crowdswitch.sweep.storage import Cache
from sb3_crowdswitch.sweep.tasks import Graph

TABLE_COLUMNS = (
    "success",
    "collision",
    "timeout",
    "nav_time_mean",
    "nav_time_std",
    "switching_rate",
    "path_length",
)
EXTRA_COLUMNS = ("min_dist", "personal_space_share", "jerk")
OUTCOMES = ("S-S", "S-F", "F-S", "F-F")


@dataclass
class SeedResults:
    """One seed's numbers: ``{scenario: {method: metrics}}``, outcome changes against learning-only, and
    (when asked for) the episodes behind them."""

    results: dict[str, dict[str, dict]] = field(default_factory=dict)
    changes: dict[str, dict[str, dict]] = field(default_factory=dict)
    episodes: dict[str, dict[str, list[Episode]]] = field(default_factory=dict)


def _entry(cache: Cache, stage: str, key: str) -> tuple[Any, list[Episode]]:
    path = cache.path(stage, key, ".npz")
    if not path.is_file():
        raise RuntimeError(f"the sweep's {stage} entry {path} is missing: run the sweep to completion first")
    return cache.stored(stage, key, lambda: None)


def seed_results(graph: Graph, cache: Cache, seed: int, keep_episodes: bool = False) -> SeedResults:
    """What the sweep stored for ``seed``."""
    out = SeedResults()
    methods = graph.methods
    for scenario in graph.preset.scenarios:
        results, changes, episodes = {}, {}, {}
        for method in methods:
            key = graph.evals[seed, scenario, method.name]
            if method.kind == "random":
                document, runs = _entry(cache, "random", key)
                results[method.name], changes[method.name] = document["summary"], document["changes"]
            else:
                runs = _entry(cache, "eval", key)[1]
                results[method.name] = metrics(runs)
            episodes[method.name] = runs
        for method in methods:
            if method.kind == "proposed":  # before random switching, as the tables list them
                changes[method.name] = outcome_changes(episodes["learning"], episodes[method.name])
        out.results[scenario] = results
        out.changes[scenario] = {m.name: changes[m.name] for m in methods if m.name in changes}
        if keep_episodes:
            out.episodes[scenario] = episodes
    return out


def _number(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else math.nan


def mean_std(values: list[Any]) -> dict[str, float | int]:
    """Mean and population std over the finite values, and how many there were."""
    finite = [v for v in map(_number, values) if math.isfinite(v)]
    if not finite:
        return {"mean": math.nan, "std": math.nan, "n": 0}
    return {"mean": float(np.mean(finite)), "std": float(np.std(finite)), "n": len(finite)}


def summarize(per_seed: dict[int, SeedResults]) -> dict[str, dict[str, dict[str, dict]]]:
    """``{scenario: {method: {metric: {mean, std, n}}}}`` over the seeds, for every numeric metric."""
    first = next(iter(per_seed.values()))
    summary: dict[str, dict[str, dict[str, dict]]] = {}
    for scenario, methods in first.results.items():
        summary[scenario] = {}
        for method, m in methods.items():
            names = [k for k, v in m.items() if isinstance(v, int | float) and not isinstance(v, bool)]
            summary[scenario][method] = {
                k: mean_std([s.results[scenario][method].get(k) for s in per_seed.values()]) for k in names
            }
    return summary


def summarize_changes(per_seed: dict[int, SeedResults]) -> dict[str, dict[str, dict[str, dict]]]:
    """Table III's counts, mean +- std over seeds."""
    first = next(iter(per_seed.values()))
    return {
        scenario: {
            method: {
                k: mean_std([s.changes[scenario][method][k] for s in per_seed.values()]) for k in OUTCOMES
            }
            for method in methods
        }
        for scenario, methods in first.changes.items()
    }


def _pm(cell: dict, seeds: int) -> str:
    """``mean ± std``, with the number of seeds behind it when some had no value (no success: no time)."""
    if cell["n"] == 0:
        return "-"
    return f"{cell['mean']:.3f} ± {cell['std']:.3f}" + ("" if cell["n"] == seeds else f" (n={cell['n']})")


def render_sweep_tables(summary: dict, changes: dict, per_seed: dict[int, SeedResults], meta: dict) -> str:
    """Markdown: mean ± std over seeds per scenario, Table III likewise, then each seed's success rates."""
    seeds = list(per_seed)
    lines = [
        "# Sweep results",
        "",
        f"Preset `{meta['preset']}`, {meta['n_cases']} test cases per scenario, seeds {seeds}: mean ± std "
        "(population std) over the seeds. ORCA and Linear do not depend on the seed (std 0).",
        "",
    ]
    columns = TABLE_COLUMNS + EXTRA_COLUMNS
    for scenario, methods in summary.items():
        lines += [
            f"## {scenario}",
            "",
            "| method | " + " | ".join(columns) + " |",
            "|" + "---|" * (len(columns) + 1),
        ]
        for method, m in methods.items():
            cells = [_pm(m[c], len(seeds)) if c in m else "-" for c in columns]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Outcome changes against learning-only (mean ± std over seeds)", ""]
    lines += ["| scenario | method | " + " | ".join(OUTCOMES) + " |", "|---|---|---|---|---|---|"]
    for scenario, methods in changes.items():
        for method, c in methods.items():
            lines.append(
                f"| {scenario} | {method} | " + " | ".join(_pm(c[k], len(seeds)) for k in OUTCOMES) + " |"
            )
    lines += ["", "## Success per seed", ""]
    lines += ["| scenario | method | " + " | ".join(f"seed {s}" for s in seeds) + " |"]
    lines.append("|---|---|" + "---|" * len(seeds))
    for scenario, methods in summary.items():
        for method in methods:
            cells = [f"{per_seed[s].results[scenario][method]['success']:.3f}" for s in seeds]
            lines.append(f"| {scenario} | {method} | " + " | ".join(cells) + " |")
    lines += ["", "## Task time (s, computed in this run)", ""]
    lines += [f"- {stage}: {seconds:.1f}" for stage, seconds in meta["timings_s"].items()]
    return "\n".join(lines) + "\n"


def errorbar_figures(summary: dict, figures: Path) -> list[Path]:
    """Per scenario: success rate and navigation time of every method, mean ± std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures.mkdir(parents=True, exist_ok=True)
    written = []
    for scenario, methods in summary.items():
        names = list(methods)
        fig, axes = plt.subplots(1, 2, figsize=(12, 0.45 * len(names) + 1.5), sharey=True)
        for ax, metric, label in zip(
            axes, ("success", "nav_time_mean"), ("success rate", "navigation time (s)"), strict=True
        ):
            means = [methods[n][metric]["mean"] for n in names]
            stds = [methods[n][metric]["std"] for n in names]
            ax.barh(range(len(names)), means, xerr=stds, capsize=3, color="tab:blue", alpha=0.8)
            ax.set_xlabel(label)
            ax.grid(axis="x", alpha=0.3)
        axes[0].set_yticks(range(len(names)), names)
        axes[0].invert_yaxis()
        fig.suptitle(f"{scenario}: mean ± std over seeds")
        fig.tight_layout()
        path = figures / f"sweep_{scenario}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
