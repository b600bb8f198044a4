"""The perception study's report: its figures and its Markdown tables (see
:mod:`sb3_crowdswitch.perception_study`)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from crowdsim.render import plot_trajectory  # noqa: E402
from crowdsim.rollout import Episode  # noqa: E402
from sb3_crowdswitch.reproduce import _fmt  # noqa: E402

SCENARIO = "circle_crossing"
#: the paper's real-robot fallback share (Section VI), beside its simulated 60.4 % (Table II)
REAL_ROBOT_SWITCHING_RATE = 0.878
PERCEPTION_COLUMNS = ("n_detections", "false_tracks", "missed")
TABLE_COLUMNS = ("success", "collision", "timeout", "nav_time_mean", "switching_rate", *PERCEPTION_COLUMNS)


# ------------------------------------------------------------------------------------------------ figures
def figure_rates(results: dict, path: Path) -> Path:
    """Success and switching rate of each method against the perception level."""
    levels = list(results)
    methods = list(results[levels[0]])
    # one colour per method in both panels (tab20 has room for every method); random switching dashed and
    # the administrators fitted on perceived states dotted, so that the pairs read side by side
    colours = plt.get_cmap("tab20").colors
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    for i, method in enumerate(methods):
        style = dict(
            marker="o",
            ms=4,
            color=colours[(2 * i) % 20 if i < 10 else (2 * i + 1) % 20],
            linestyle="--" if method.startswith("random") else ":" if "perceived fit" in method else "-",
            label=method,
        )
        success = [results[level][method]["success"] for level in levels]
        axes[0].plot(levels, success, **style)
        rate = [results[level][method]["switching_rate"] for level in levels]
        if not np.isnan(rate).all():
            axes[1].plot(levels, rate, **style)
    axes[1].axhline(
        REAL_ROBOT_SWITCHING_RATE, color="k", linestyle="-.", lw=1, label="paper, real robot (87.8 %)"
    )
    axes[0].set_ylabel("success rate")
    axes[1].set_ylabel("switching rate (share of steps on ORCA)")
    for ax in axes:
        ax.set_xlabel("perception level")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    # one legend below both panels (the same colours in each), so that no line hides behind it
    handles, labels = axes[0].get_legend_handles_labels()
    extra = axes[1].get_legend_handles_labels()
    handles, labels = handles + extra[0][-1:], labels + extra[1][-1:]
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"{SCENARIO} under perception")
    fig.tight_layout(rect=(0, 0.02 + 0.03 * ((len(labels) + 3) // 4), 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_tracks(episode: Episode, path: Path, title: str) -> Path:
    """One trajectory: true pedestrians (lines), the tracked pedestrians the policy saw (crosses)."""
    fig, ax = plt.subplots(figsize=(6, 6))
    plot_trajectory(ax, episode.trajectory(), title=title, markers=episode.extras.get("active"))
    tracks = episode.extras["tracks"].reshape(-1, 2)
    tracks = tracks[np.isfinite(tracks).all(axis=1)]
    ax.scatter(tracks[:, 0], tracks[:, 1], marker="x", s=10, c="0.35", lw=0.7, label="tracked pedestrians")
    ax.legend(loc="upper right", fontsize=8)
    ax.text(
        0.02,
        0.02,
        f"{episode.outcome} {episode.time:.2f} s; per step {np.mean(episode.extras['false_tracks']):.1f} false "
        f"tracks, {np.mean(episode.extras['missed']):.1f} missed",
        transform=ax.transAxes,
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------- tables
def render_tables(results: dict, settings: dict, meta: dict) -> str:
    n = settings["n_cases"]
    lines = [
        "# Table II under perception",
        "",
        f"{SCENARIO}, {n} test cases (seeds 1000 .. {999 + n}); preset `{meta['preset']}`. "
        "Perception columns are per-step means: detections, confirmed tracks fed by clutter, true pedestrians "
        "without a track.",
        "",
    ]
    for level, per_method in results.items():
        lines += [f"## level `{level}`", "", "| method | " + " | ".join(TABLE_COLUMNS) + " |"]
        lines.append("|" + "---|" * (len(TABLE_COLUMNS) + 1))
        for method, m in per_method.items():
            lines.append(f"| {method} | " + " | ".join(_fmt(m.get(c)) for c in TABLE_COLUMNS) + " |")
        lines.append("")
    fitted = meta.get("perceived_settings", [])
    lines += (
        []
        if not fitted
        else [
            "## Administrator fitted on clean vs perceived states",
            "",
            "| level | setting | success (clean fit) | success (perceived fit) | switching (clean fit) "
            "| switching (perceived fit) |",
            "|---|---|---|---|---|---|",
        ]
    )
    for level, per_method in results.items() if fitted else ():
        for setting in fitted:
            clean, perceived = (
                per_method[f"proposed ({setting})"],
                per_method[f"proposed ({setting}, perceived fit)"],
            )
            lines.append(
                f"| {level} | {setting} | {_fmt(clean['success'])} | {_fmt(perceived['success'])} | "
                f"{_fmt(clean['switching_rate'])} | {_fmt(perceived['switching_rate'])} |"
            )
    paper_rate = settings["paper_results"][SCENARIO]["proposed"]["switching_rate"]
    lines += [
        "",
        "## Switching rate against the paper",
        "",
        "| source | switching rate |",
        "|---|---|",
        f"| paper, simulation (Table II) | {paper_rate:.3f} |",
        f"| paper, real robot (Section VI) | {REAL_ROBOT_SWITCHING_RATE:.3f} |",
    ]
    for level in ("none", "paper"):
        if level in results:
            for setting in settings["random_switch_match"]:
                rate = results[level][f"proposed ({setting})"]["switching_rate"]
                lines.append(f"| ours, proposed ({setting}), level `{level}` | {_fmt(rate)} |")
    lines += ["", "## Stage timings (s)", ""] + [f"- {k}: {v:.1f}" for k, v in meta["timings_s"].items()]
    return "\n".join(lines) + "\n"
