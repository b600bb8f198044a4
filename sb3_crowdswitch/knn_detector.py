"""A k-nearest-neighbour familiarity detector: the cheap baseline a flow administrator must beat.

Each pedestrian within ``sensing_radius`` is described by the flow's own node features
(:func:`sb3_crowdswitch.flows.data.node_features`, standardised by the training states' statistics); a state's
score is the largest, over its pedestrians, of the mean distance to the ``k`` nearest training pedestrians --
the least familiar pedestrian decides, as in the flow's ``local`` setting.  The threshold is the
split-conformal ``1 - false_alarm`` quantile of held-out training states (whole episodes held out), or set by
:meth:`KNNDetector.match_rate` so that a given share of some states is flagged (a switching rate to match).
It has the administrator's interface: ``score(observation)`` (higher = less familiar) and ``threshold``.
Static obstacles within range score ``+inf`` (the fallback drives), as for the flow.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from sb3_crowdswitch.flows.calibration import held_out_split, quantile_thresholds
from sb3_crowdswitch.flows.data import (
    crowd_arrays,
    dataset_states,
    graph_nodes,
    node_features,
    obstacle_distances,
)

__all__ = ["KNNDetector"]


class KNNDetector:
    """
    :param k: neighbours averaged per pedestrian (>= 1).
    :param sensing_radius: only pedestrians within this centre distance (m) are judged (None: all).
    :param features: ``"logpolar"`` or ``"cartesian"`` (:data:`~sb3_crowdswitch.flows.data.FEATURE_MAPS`).
    :param false_alarm: share of held-out familiar states above the threshold.
    :param val_fraction: share of the training episodes held out for the threshold.
    :param min_dwell: steps a shield stays on the fallback once it takes over.
    :param empty_score: score of a state without a pedestrian in range.
    :param seed: seed of the held-out split.
    """

    def __init__(
        self,
        k: int = 5,
        sensing_radius: float | None = 4.0,
        features: str = "logpolar",
        false_alarm: float = 0.1,
        val_fraction: float = 0.25,
        min_dwell: int = 1,
        empty_score: float = -math.inf,
        seed: int = 0,
    ) -> None:
        if not isinstance(k, int) or isinstance(k, bool) or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        if sensing_radius is not None and not (math.isfinite(sensing_radius) and sensing_radius > 0):
            raise ValueError(f"sensing_radius must be a positive distance or None, got {sensing_radius!r}")
        if not 0.0 < false_alarm < 1.0 or not 0.0 < val_fraction < 1.0:
            raise ValueError("false_alarm and val_fraction must lie in (0, 1)")
        node_features(np.zeros((1, 7)), features)  # unknown feature maps fail here, with their names
        self.k, self.sensing_radius, self.features = k, sensing_radius, features
        self.false_alarm, self.val_fraction, self.seed = float(false_alarm), float(val_fraction), int(seed)
        self.min_dwell, self.empty_score = int(min_dwell), float(empty_score)
        self.threshold = self.exit_threshold = float("nan")
        self._tree: cKDTree | None = None

    @property
    def fitted(self) -> bool:
        return self._tree is not None

    def _nodes(self, humans: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw node features (B, n, d) and which rows are judged (B, n)."""
        return node_features(humans, self.features), graph_nodes(humans, mask, self.sensing_radius)

    def fit(self, data: Any) -> KNNDetector:
        """Index the pedestrians of the training states and set the threshold on held-out episodes.

        :param data: a Minari dataset, stacked observations or a list of observations of familiar states.
        """
        humans, mask, groups = dataset_states(data)
        keep, held = held_out_split(len(humans), groups, self.val_fraction, self.seed)
        feats, valid = self._nodes(humans, mask)
        train = feats[keep][valid[keep]]
        train = train[np.isfinite(train).all(axis=1)]
        if len(train) <= self.k:
            raise ValueError(f"{len(train)} training pedestrians: need more than k = {self.k}")
        self.mean_, self.std_ = train.mean(axis=0), np.maximum(train.std(axis=0), 1e-6)
        self._tree = cKDTree((train - self.mean_) / self.std_)
        held_scores = self._scores(humans[held], mask[held])
        self.threshold, self.exit_threshold = quantile_thresholds(held_scores, self.false_alarm, None)
        return self

    def match_rate(self, observation: Any, rate: float) -> KNNDetector:
        """Set the threshold so that a share ``rate`` of the given states scores above it."""
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate must be in [0, 1], got {rate}")
        scores = np.asarray(self.score(observation), dtype=np.float64).reshape(-1)
        scores = scores[~np.isnan(scores)]
        if len(scores) == 0:
            raise ValueError("no scorable states to match a rate on")
        self.threshold = self.exit_threshold = float(np.quantile(scores, 1.0 - rate, method="higher"))
        return self

    def _scores(self, humans: np.ndarray, mask: np.ndarray) -> np.ndarray:
        if self._tree is None:
            raise RuntimeError("fit the detector before scoring")
        feats, valid = self._nodes(humans, mask)
        finite = np.isfinite(feats).all(axis=2) | ~valid
        rows = valid & finite
        per_node = np.full(valid.shape, -np.inf)
        if rows.any():
            distances, _ = self._tree.query((feats[rows] - self.mean_) / self.std_, k=self.k)
            per_node[rows] = np.asarray(distances).reshape(int(rows.sum()), self.k).mean(axis=1)
        scores = per_node.max(axis=1, initial=-np.inf)
        scores = np.where(valid.any(axis=1), scores, self.empty_score)
        return np.where(finite.all(axis=1), scores, np.nan)

    def score(self, observation: Any):
        """Unfamiliarity of crowd states: a float64 for one observation, a (B,) array for a batch; NaN for a
        non-finite state, ``+inf`` with a static obstacle edge in range."""
        humans, mask, single = crowd_arrays(observation)
        scores = self._scores(humans, mask)
        gap = obstacle_distances(observation, len(scores))
        reach = math.inf if self.sensing_radius is None else self.sensing_radius
        scores = np.where(np.isfinite(gap) & (gap <= reach), np.inf, scores)
        scores = np.where(np.isnan(gap), np.nan, scores)
        return np.float64(scores[0]) if single else scores

    def __repr__(self) -> str:
        return (
            f"KNNDetector(k={self.k}, sensing_radius={self.sensing_radius}, threshold={self.threshold:.3f})"
        )
