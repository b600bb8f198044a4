"""Thresholds from familiar states: the held-out split, the per-pedestrian statistics of the training terms
and the mean or split-conformal quantile thresholds of a decision."""

from __future__ import annotations

import math

import numpy as np

from sb3_crowdswitch.flows.config import DecisionConfig
from sb3_crowdswitch.flows.scores import SCORE_MODES, NodeStats


def held_out_split(
    n: int, groups: np.ndarray | None, fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Kept / held-out indices of ``n`` states, about ``fraction`` held out (at least one, never all).

    Whole episodes are held out when ``groups`` (each state's episode) is known: states within an episode
    are strongly correlated, so a state-level split would make held-out scores optimistic.
    """
    rng = np.random.default_rng(seed)
    if groups is not None and len(np.unique(groups)) >= 2:
        ids = rng.permutation(np.unique(groups))
        n_held = min(len(ids) - 1, max(1, round(fraction * len(ids))))
        held = np.isin(groups, ids[:n_held])
        return np.flatnonzero(~held), np.flatnonzero(held)
    order = rng.permutation(n)
    n_held = min(n - 1, max(1, round(fraction * n)))
    return np.sort(order[n_held:]), np.sort(order[:n_held])


def node_stats(train_sums: dict[str, np.ndarray]) -> dict[str, NodeStats]:
    """Per score mode, the mean and spread of its term per pedestrian over the training crowds (what the
    ``zstat`` normalisation standardises with)."""
    stats = {}
    count = train_sums["count"]
    for mode in SCORE_MODES:
        total = train_sums[mode]
        m = float(total.sum() / count.sum())
        s = float(np.sqrt(np.sum((total - count * m) ** 2) / count.sum()))
        stats[mode] = (m, max(s, 1e-12))
    return stats


def calibration_split(decision: DecisionConfig) -> str:
    """The calibration split a decision's threshold comes from: the training scores for the paper's mean,
    the held-out ones for a quantile."""
    return "train" if decision.threshold_mode == "mean" else "val"


def decision_thresholds(decision: DecisionConfig, scores: np.ndarray) -> tuple[float, float]:
    """Enter and exit thresholds of ``decision`` from familiar ``scores`` (non-finite ones, e.g. empty
    crowds, are not part of the calibration): their mean (no hysteresis) or the split-conformal quantiles."""
    if decision.threshold_mode == "mean":
        threshold = float(np.mean(scores[np.isfinite(scores)]))
        return threshold, threshold
    return quantile_thresholds(scores, decision.false_alarm, decision.exit_false_alarm)


def quantile_thresholds(
    scores: np.ndarray, false_alarm: float, exit_false_alarm: float | None
) -> tuple[float, float]:
    """Enter and exit thresholds at the split-conformal quantiles of held-out familiar ``scores``
    (non-finite ones are dropped); no hysteresis for None."""
    scores = scores[np.isfinite(scores)]
    threshold = conformal_quantile(scores, false_alarm)
    if exit_false_alarm is None:
        return threshold, threshold
    return threshold, min(threshold, conformal_quantile(scores, exit_false_alarm))


def conformal_quantile(scores: np.ndarray, alpha: float) -> float:
    """Split-conformal threshold: a fresh familiar score exceeds it with probability <= alpha."""
    n = len(scores)
    if n == 0:
        raise ValueError("no finite held-out scores to calibrate a quantile threshold on")
    rank = math.ceil((n + 1) * (1.0 - alpha))
    return float(np.sort(scores)[min(rank, n) - 1])
