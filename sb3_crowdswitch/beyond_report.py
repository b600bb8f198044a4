"""The beyond-the-paper study's summaries: mean +- std over runs, its Markdown tables and the frontier figure."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_crowdswitch.evaluation import OUTCOME_CHANGES
from sb3_crowdswitch.sweep.aggregate import mean_std as finite_mean_std

__all__ = ["by_setting", "frontier_figure", "mean_std", "mean_success", "render"]


def mean_std(records: Sequence[dict]) -> dict[str, Any]:
    """Mean and population std over runs (seed pairs) of success, navigation time and switching rate."""
    out: dict[str, Any] = {
        key: finite_mean_std([r[key] for r in records])
        for key in ("success", "collision", "nav_time_mean", "switching_rate")
    }
    if records and "outcome_changes" in records[0]:
        out["outcome_changes"] = {
            k: float(np.mean([r["outcome_changes"][k] for r in records])) for k in OUTCOME_CHANGES
        }
    return out


def _pm(stat: dict, digits: int = 3) -> str:
    if not stat["n"]:
        return "-"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def render(document: dict) -> str:
    """Markdown tables of ``test.json``: circle crossing (mean ± std over runs), Table III, other scenarios."""
    lines = [
        f"Test cases {document['cases']}; mean ± population std over the runs (AWAC seed x administrator"
        " or switch seed).",
        "",
        "| rule | runs | success | nav time (s) | switching rate | S-S | S-F | F-S | F-F |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for rule, entry in document["circle_crossing"].items():
        ms = entry["mean_std"]
        oc = ms.get("outcome_changes", {})
        rate = _pm(ms["switching_rate"]) if ms["switching_rate"]["n"] else "-"
        lines.append(
            f"| {rule} | {len(entry['runs'])} | {_pm(ms['success'])} | {_pm(ms['nav_time_mean'], 2)} | {rate} | "
            + " | ".join(f"{oc.get(k, float('nan')):.1f}" for k in OUTCOME_CHANGES)
            + " |"
        )
    lines += [
        "",
        "| scenario | rule | runs | success | nav time (s) | switching rate |",
        "|---|---|---|---|---|---|",
    ]
    for scenario, per in document["other_scenarios"].items():
        for rule, entry in per.items():
            ms = entry["mean_std"]
            lines.append(
                f"| {scenario} | {rule} | {len(entry['runs'])} | {_pm(ms['success'])} | "
                f"{_pm(ms['nav_time_mean'], 2)} | {_pm(ms['switching_rate'])} |"
            )
    lines += [
        "",
        "Every run (circle crossing):",
        "",
        "| rule | AWAC seed | other seed | success | nav time (s) | switching rate |",
        "|---|---|---|---|---|---|",
    ]
    for rule, entry in document["circle_crossing"].items():
        for r in entry["runs"]:
            other = r.get("flow", r.get("switch_seed", "-"))
            lines.append(
                f"| {rule} | {r['awac']} | {other} | {r['success']:.3f} | {r['nav_time_mean']:.3f} | "
                f"{r['switching_rate']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def by_setting(rows: Sequence[dict]) -> dict[tuple, list[dict]]:
    """The trigger runs of ``rows`` by setting ``(horizon, margin, hold)``."""
    settings: dict[tuple, list[dict]] = {}
    for row in rows:
        if row["rule"] == "trigger":
            settings.setdefault((row["horizon"], row["margin"], row["hold"]), []).append(row)
    return settings


def mean_success(rows: Sequence[dict]) -> dict[tuple, float]:
    """Each trigger setting's mean success over its runs in ``rows``."""
    return {key: mean_std(runs)["success"]["mean"] for key, runs in by_setting(rows).items()}


def _scatter_settings(ax: Any, settings: dict[tuple, list[dict]], y_of: Any, x_of: Any) -> None:
    """One point per setting, coloured by horizon and labelled by margin (and hold when not 1)."""
    import matplotlib.pyplot as plt

    colours = plt.get_cmap("viridis")
    horizons = sorted({key[0] for key in settings})
    for key in sorted(settings):
        x, y = x_of(key), y_of(key)
        first = key == min(k for k in settings if k[0] == key[0])
        colour = colours(horizons.index(key[0]) / max(1, len(horizons) - 1))
        ax.scatter(x, y, color=colour, label=f"horizon {key[0]:g} s" if first else None)
        label = f"{key[1]:g}" + (f" d{key[2]}" if key[2] != 1 else "")
        ax.annotate(label, (x, y), fontsize=7, xytext=(3, -9), textcoords="offset points")


def frontier_figure(validation: dict, path: Path) -> Path:
    """Success against navigation time of every validated setting (mean over the models), learning-only too;
    with a guard scenario, a second panel: the guard's success against the same navigation time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = by_setting(validation["rows"])
    summaries = {key: mean_std(runs) for key, runs in settings.items()}
    guard = validation.get("guard")
    fig, axes = plt.subplots(1, 2 if guard else 1, figsize=(12.0 if guard else 6.4, 4.4), squeeze=False)
    ax = axes[0][0]
    time_of = lambda key: summaries[key]["nav_time_mean"]["mean"]  # noqa: E731
    _scatter_settings(ax, settings, lambda key: summaries[key]["success"]["mean"], time_of)
    learn = validation["learning"]
    ax.scatter(
        learn["nav_time_mean"]["mean"], learn["success"]["mean"], color="tab:red", label="learning only"
    )
    ax.axhline(validation["target_success"], color="gray", ls="--", lw=0.8)
    ax.set_xlabel("mean navigation time (s)")
    ax.set_ylabel("success rate")
    ax.set_title(f"circle crossing, validation cases {validation['cases']}")
    ax.legend(loc="center right", fontsize=8, title="labels: margin (m)", title_fontsize=8)
    if guard:
        guarded = mean_success(guard["rows"])
        shown = {key: runs for key, runs in settings.items() if key in guarded}
        ax = axes[0][1]
        _scatter_settings(ax, shown, guarded.__getitem__, time_of)
        ax.axhline(guard["administrator_success"], color="tab:red", lw=0.8, label="administrator")
        ax.axhline(
            guard["administrator_success"] - guard["tolerance"], color="gray", ls="--", lw=0.8, label="guard"
        )
        ax.set_xlabel("mean navigation time in circle crossing (s)")
        ax.set_ylabel(f"success rate in {guard['scenario']}")
        ax.set_title(f"guard: {guard['scenario']}, same cases")
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
