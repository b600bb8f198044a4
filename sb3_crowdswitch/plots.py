"""The reproduction's figures (paper Figs. 5-8 and score histograms), drawn with matplotlib (Agg)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from crowdsim.render import plot_trajectory  # noqa: E402
from crowdsim.rollout import Episode  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def scenario_examples(first_episodes: Mapping[str, Episode], path: Path) -> Path:
    """Fig. 5: the initial layout of one test case per scenario (starts as circles, goals as stars)."""
    fig, axes = plt.subplots(1, len(first_episodes), figsize=(3.4 * len(first_episodes), 3.6), squeeze=False)
    for ax, (scenario, episode) in zip(axes[0], first_episodes.items(), strict=True):
        trajectory = episode.trajectory()
        trajectory["robot"], trajectory["humans"] = episode.robot[:1], episode.humans[:1]
        plot_trajectory(ax, trajectory, title=f"{scenario}\ncase {episode.case_seed - 1000}")
    fig.suptitle("Scenarios (robot yellow, goals as stars)")
    return _save(fig, path)


def trajectories(episodes: Mapping[str, Sequence[Episode]], path: Path, n_examples: int, title: str) -> Path:
    """Fig. 6: the first ``n_examples`` cases of each method, one row per method."""
    methods = list(episodes)
    fig, axes = plt.subplots(
        len(methods), n_examples, figsize=(3.2 * n_examples, 3.2 * len(methods)), squeeze=False
    )
    for row, method in enumerate(methods):
        for col in range(n_examples):
            ax = axes[row, col]
            if col >= len(episodes[method]):
                ax.axis("off")
                continue
            episode = episodes[method][col]
            markers = episode.extras.get("active")
            plot_trajectory(
                ax, episode.trajectory(), title=f"{method}: case {episode.case_seed - 1000}", markers=markers
            )
            ax.text(0.02, 0.02, f"{episode.outcome} {episode.time:.2f} s", transform=ax.transAxes, fontsize=8)
    fig.suptitle(title + " (black dots: fallback in control)")
    return _save(fig, path)


def switching_points(episode: Episode, path: Path, title: str) -> Path:
    """Fig. 7: one trajectory with the steps where the fallback (ORCA) drove marked."""
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    active = episode.extras.get("active", np.zeros(len(episode.rewards), dtype=bool))
    plot_trajectory(ax, episode.trajectory(), title=title, markers=active)
    ax.text(
        0.02,
        0.02,
        f"{episode.outcome} {episode.time:.2f} s, fallback on {np.mean(active):.0%} of steps",
        transform=ax.transAxes,
        fontsize=9,
    )
    return _save(fig, path)


def switching_heatmap(
    episodes: Sequence[Episode], path: Path, title: str, extent=(-6, 6, -6, 6), bins=24
) -> Path:
    """Fig. 8: where the robot hands over to the fallback, as fallback steps / visits per cell."""
    positions = np.concatenate([e.robot[:-1] for e in episodes])
    active = np.concatenate([e.extras["active"] for e in episodes]).astype(bool)
    ranges = [[extent[0], extent[1]], [extent[2], extent[3]]]
    visits, xedges, yedges = np.histogram2d(positions[:, 0], positions[:, 1], bins=bins, range=ranges)
    switched, _, _ = np.histogram2d(positions[active, 0], positions[active, 1], bins=[xedges, yedges])
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(visits > 0, switched / visits, np.nan)
    fig, ax = plt.subplots(figsize=(5.8, 5))
    image = ax.imshow(rate.T, origin="lower", extent=extent, cmap="magma", vmin=0, vmax=1, aspect="equal")
    fig.colorbar(image, ax=ax, label="share of visits on the fallback")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=10)  # long method names must fit beside the colour bar
    return _save(fig, path)


def score_histograms(
    scores: Mapping[str, np.ndarray], thresholds: Mapping[str, float], path: Path, title: str
) -> Path:
    """Administrator scores of visited states per scenario, with the threshold(s) as vertical lines.

    Infinite scores (empty crowds, obstacles in range) have no place on the axis: each label gives the share
    of its scenario's states they are, and a scenario with no finite score is left out of the plot."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    finite = {name: s[np.isfinite(s)] for name, s in scores.items() if np.isfinite(s).any()}
    if not finite:
        raise ValueError("no finite administrator score to plot")
    low, high = np.percentile(np.concatenate(list(finite.values())), [0.5, 99.5])
    bins = np.linspace(low, high, 60)
    for name, values in finite.items():
        off_axis = 1.0 - len(values) / len(scores[name])
        label = name + (
            f" ({off_axis:.0%} at +-inf: nobody or an obstacle in range)" if off_axis >= 0.005 else ""
        )
        ax.hist(np.clip(values, low, high), bins=bins, alpha=0.5, density=True, label=label)
    for name, value in thresholds.items():
        ax.axvline(value, color="k", linestyle="--" if "exit" in name else "-", lw=1, label=name)
    ax.set_xlabel("score (higher = less familiar)")
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)
