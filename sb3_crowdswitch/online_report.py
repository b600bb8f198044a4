"""The shielded-agents study's verdict, Markdown tables and figures.

:func:`shield_check` tests the study's requirement (behind the shield an agent's success is never lower by
more than :data:`TOLERANCE` in any scenario, and higher in :data:`CHECK_SCENARIO`); :func:`render_tables`
writes the training budgets, one table per scenario and the check; :func:`figure_success` and
:func:`figure_training` draw success raw vs shielded and the online runs' training curves.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_crowdswitch.online_training import MONITOR_WINDOW

#: the shield may lower an agent's success by at most this much (a share: 0.005 = 0.5 points) in any scenario
TOLERANCE = 0.005
CHECK_SCENARIO = "circle_crossing"  # where the shield must raise success
COLUMNS = ("success", "collision", "timeout", "nav_time_mean", "nav_time_std", "switching_rate")


def shield_check(results: dict, tolerance: float = TOLERANCE) -> dict:
    """Per agent and setting: the lowest success change over the scenarios, its scenario, the change in
    circle crossing, and whether both requirements hold (never lower by more than ``tolerance``, higher in
    circle crossing)."""
    check: dict[str, dict[str, dict]] = {}
    first = next(iter(results.values()))
    for agent, methods in first.items():
        check[agent] = {}
        for method in methods:
            if method == "raw":
                continue
            deltas = {
                scenario: rows[agent][method]["success"] - rows[agent]["raw"]["success"]
                for scenario, rows in results.items()
            }
            worst = min(deltas, key=deltas.get)
            circle = deltas.get(CHECK_SCENARIO, float("nan"))
            check[agent][method] = {
                "deltas": deltas,
                "worst_scenario": worst,
                "worst_delta": deltas[worst],
                "circle_delta": circle,
                "never_lower": deltas[worst] >= -tolerance - 1e-12,
                "raises_circle": bool(circle > 0),
            }
    return check


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.3f}"
    return str(value)


def training_row(name: str, report: dict) -> str:
    """One row of the training table; AWAC's report (offline: gradient steps, ``train_time_s``) included."""
    steps = report.get("n_timesteps", report.get("gradient_steps"))
    wall = report.get("wall_s", report.get("train_time_s"))
    kind = "gradient steps (offline)" if "gradient_steps" in report else "env steps"
    cells = (
        f"{steps} {kind}",
        _fmt(None if wall is None else float(wall)),
        _fmt(None if report.get("cpu_s") is None else float(report["cpu_s"])),
        _fmt(report.get("episodes")),
        _fmt(
            None if report.get("final_training_success") is None else float(report["final_training_success"])
        ),
    )
    return f"| {name} | " + " | ".join(cells) + " |"


def render_tables(results: dict, check: dict, reports: dict, meta: dict) -> str:
    """The study's Markdown: training budgets, one table per scenario, and the shield check."""
    lines = [
        f"{meta['n_cases']} test cases per scenario (seeds {meta['case_seeds']}); preset `{meta['preset']}`. "
        "Each agent raw and behind the shield (ORCA fallback) in each administrator setting; "
        "Δ success is against the same agent raw.",
        "",
        "### Training runs",
        "",
        f"| agent | budget | wall time (s) | CPU time (s) | training episodes | training success (last "
        f"{MONITOR_WINDOW} episodes) |",
        "|---|---|---|---|---|---|",
    ]
    lines += [training_row(name, report) for name, report in reports.items()]
    for scenario, agents in results.items():
        lines += ["", f"### {scenario}", "", "| agent | method | Δ success | " + " | ".join(COLUMNS) + " |"]
        lines.append("|---|---|---|" + "---|" * len(COLUMNS))
        for agent, methods in agents.items():
            raw = methods["raw"]["success"]
            for method, m in methods.items():
                delta = "" if method == "raw" else f"{m['success'] - raw:+.3f}"
                cells = " | ".join(_fmt(float(m[c])) for c in COLUMNS)
                lines.append(f"| {agent} | {method} | {delta} | {cells} |")
    lines += [
        "",
        "### Shield check",
        "",
        f"Requirement: success never lower by more than {100 * TOLERANCE:.1f} points in any scenario, and "
        f"higher in {CHECK_SCENARIO}.",
        "",
        "| agent | method | worst Δ success (scenario) | Δ success in circle crossing | never lower | raises circle |",
        "|---|---|---|---|---|---|",
    ]
    for agent, methods in check.items():
        for method, c in methods.items():
            lines.append(
                f"| {agent} | {method} | {c['worst_delta']:+.3f} ({c['worst_scenario']}) | "
                f"{c['circle_delta']:+.3f} | {'yes' if c['never_lower'] else 'no'} | "
                f"{'yes' if c['raises_circle'] else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_success(results: dict, path: Path) -> Path:
    """Success of every agent raw and shielded, one panel per scenario."""
    plt = _pyplot()
    scenarios = list(results)
    agents = list(results[scenarios[0]])
    methods = list(results[scenarios[0]][agents[0]])
    fig, axes = plt.subplots(
        1, len(scenarios), figsize=(3.2 * len(scenarios), 3.4), sharey=True, squeeze=False
    )
    width = 0.8 / len(methods)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        for j, method in enumerate(methods):
            values = [results[scenario][a][method]["success"] for a in agents]
            ax.bar(np.arange(len(agents)) + (j - (len(methods) - 1) / 2) * width, values, width, label=method)
        ax.set_xticks(np.arange(len(agents)), agents)
        ax.set_title(scenario.replace("_", " "), fontsize=9)
        ax.set_ylim(0, 1.02)
    axes[0][0].set_ylabel("success")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def moving_average(values: Sequence[float], window: int) -> np.ndarray:
    """Means over ``window`` consecutive values (the whole series when it is shorter)."""
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return values
    kernel = np.ones(min(window, len(values)))
    return np.convolve(values, kernel, "valid") / len(kernel)


def figure_training(reports: dict, path: Path) -> Path:
    """Training curves of the online runs: episode reward and success (moving averages) against env steps."""
    plt = _pyplot()
    fig, (reward_ax, success_ax) = plt.subplots(1, 2, figsize=(9, 3.4))
    for name, report in reports.items():
        trace = report.get("trace")
        if not trace or not trace["steps"]:
            continue
        window = min(MONITOR_WINDOW, len(trace["steps"]))
        steps = np.asarray(trace["steps"])[window - 1 :]
        reward_ax.plot(steps, moving_average(trace["reward"], window), label=name)
        success_ax.plot(steps, moving_average(trace["success"], window), label=name)
    reward_ax.set(xlabel="env steps", ylabel=f"episode reward (mean of {MONITOR_WINDOW})")
    success_ax.set(xlabel="env steps", ylabel=f"success (mean of {MONITOR_WINDOW})", ylim=(0, 1.02))
    success_ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def keep_traces(reports: dict, out: Path) -> dict[str, str]:
    """Copy each online run's monitor files and TensorBoard events to ``out/online_agents/<algo>/``."""
    kept = {}
    for name, report in reports.items():
        run_dir = report.get("run_dir")
        if not run_dir or not Path(run_dir).is_dir():
            continue
        target = out / "online_agents" / name
        target.mkdir(parents=True, exist_ok=True)
        for monitor in Path(run_dir).glob("*.monitor.csv"):
            shutil.copyfile(monitor, target / monitor.name)
        tensorboard = Path(run_dir).parents[2] / "tensorboard"
        if tensorboard.is_dir():
            shutil.copytree(tensorboard, target / "tensorboard", dirs_exist_ok=True)
        kept[name] = str(target)
    return kept
