"""``crowdswitch reproduce``: the paper's simulation study, stage by stage.

Stages so far: the rule-based baselines (ORCA, straight line) over the test cases of every scenario of the
preset.  Each stage prints its wall time; results land in ``DIR/results.json``, ``DIR/tables.md`` and
``DIR/figures/``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
from crowdsim import LinearPolicy, ORCAPolicy
from crowdsim.rollout import Episode, case_seeds, rollout, summarize

from sb3_crowdswitch.recipes import preset as load_preset

TABLE_COLUMNS = (
    "success",
    "collision",
    "timeout",
    "nav_time_mean",
    "nav_time_std",
    "path_length",
    "min_dist",
)


def evaluate_baselines(
    settings: dict, progress: bool = True
) -> tuple[dict, dict[str, dict[str, list[Episode]]]]:
    """ORCA and straight-line policies on every scenario of the preset."""
    seeds = case_seeds(settings["n_cases"])
    methods = {"ORCA": ORCAPolicy(), "Linear": LinearPolicy()}
    results: dict[str, dict[str, dict]] = {}
    episodes: dict[str, dict[str, list[Episode]]] = {}
    for scenario, options in settings["scenario_options"].items():
        results[scenario], episodes[scenario] = {}, {}
        for name, policy in methods.items():
            start = time.perf_counter()
            runs = rollout(
                policy, seeds, env_kwargs=options, batch_size=settings["batch_size"], progress=progress
            )
            metrics = summarize(runs)
            metrics["wall_time_s"] = time.perf_counter() - start
            results[scenario][name] = metrics
            episodes[scenario][name] = runs
            print(
                f"  {scenario:>22s} {name:<8s} success {metrics['success']:.3f}  "
                f"nav time {metrics['nav_time_mean']:.2f} +- {metrics['nav_time_std']:.2f} s  "
                f"({metrics['wall_time_s']:.1f} s)",
                flush=True,
            )
    return results, episodes


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def render_tables(results: dict, paper: dict, settings: dict) -> str:
    """Markdown tables, one per scenario, with the paper's numbers beside ours where it has them."""
    lines = [
        "# Results",
        "",
        f"{settings['n_cases']} test cases per scenario (seeds 1000 .. {999 + settings['n_cases']}). "
        "`paper` rows are the published numbers (Tables I and II).",
        "",
    ]
    for scenario, methods in results.items():
        lines += [f"## {scenario}", "", "| method | " + " | ".join(TABLE_COLUMNS) + " |"]
        lines.append("|" + "---|" * (len(TABLE_COLUMNS) + 1))
        for method, metrics in methods.items():
            lines.append(f"| {method} | " + " | ".join(_fmt(metrics.get(c)) for c in TABLE_COLUMNS) + " |")
        for method, metrics in paper.get(scenario, {}).items():
            lines.append(
                f"| {method} (paper) | " + " | ".join(_fmt(metrics.get(c)) for c in TABLE_COLUMNS) + " |"
            )
        lines.append("")
    return "\n".join(lines)


def plot_trajectories(episodes: dict[str, list[Episode]], path: Path, n_examples: int, title: str) -> None:
    """Figure 6 style: the first ``n_examples`` episodes of each method, one row per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from crowdsim.render import plot_trajectory

    methods = list(episodes)
    fig, axes = plt.subplots(
        len(methods), n_examples, figsize=(3.2 * n_examples, 3.2 * len(methods)), squeeze=False
    )
    for row, method in enumerate(methods):
        for col, episode in enumerate(episodes[method][:n_examples]):
            ax = axes[row, col]
            plot_trajectory(ax, episode.trajectory(), title=f"{method}: case {episode.case_seed - 1000}")
            ax.text(0.02, 0.02, f"{episode.outcome} {episode.time:.2f} s", transform=ax.transAxes, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, float | np.floating):
        value = float(value)
        return None if math.isnan(value) or math.isinf(value) else value
    return value


def run(out: str | Path, preset: str = "paper", progress: bool = True) -> dict:
    """Run the reproduction with a preset of ``zoo/experiments/reproduce.yml``; returns the results."""
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    settings = load_preset(preset)
    timings: dict[str, float] = {}
    print(
        f"[reproduce] preset {preset!r}: {settings['n_cases']} cases x {len(settings['scenarios'])} scenarios"
    )

    start = time.perf_counter()
    results, episodes = evaluate_baselines(settings, progress=progress)
    timings["baselines"] = time.perf_counter() - start
    print(f"[reproduce] stage baselines: {timings['baselines']:.1f} s")

    start = time.perf_counter()
    for scenario, per_method in episodes.items():
        plot_trajectories(
            per_method,
            out / "figures" / f"trajectories_{scenario}.png",
            settings["trajectory_examples"],
            f"{scenario}: rule-based baselines",
        )
    timings["figures"] = time.perf_counter() - start
    print(f"[reproduce] stage figures: {timings['figures']:.1f} s")

    document = {"preset": preset, "n_cases": settings["n_cases"], "results": results, "timings_s": timings}
    (out / "results.json").write_text(json.dumps(_jsonable(document), indent=2))
    (out / "tables.md").write_text(render_tables(results, settings["paper_results"], settings))
    print(f"[reproduce] wrote {out / 'results.json'}, {out / 'tables.md'} and {out / 'figures'}/")
    return document
