"""Crowd states for the flow: from a Minari dataset, a stacked observation dict or a list of observations."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from crowdsim.observation import stack_observations

#: the per-human observation row (crowdsim.observation)
HUMAN_FEATURES = ("px", "py", "vx", "vy", "radius", "dist", "radius_sum")


#: node feature maps (each a bijection of a pedestrian's position and velocity in the robot frame)
FEATURE_MAPS = {
    "logpolar": ("log_dist", "bearing", "v_radial", "v_tangential"),
    "cartesian": ("px", "py", "vx", "vy"),
}
#: closest centre distance the log-polar map resolves (m); overlapping a pedestrian is far out of the data anyway
MIN_DIST = 1e-2


class CrowdInput(NamedTuple):
    """Crowd observations read for scoring: the flow's input, nodes and obstacle distances of each state."""

    #: (B, n, d) float32 node features as the flow takes them (:func:`network_input`)
    features: np.ndarray
    #: (B, n) bool nodes (:func:`graph_nodes`)
    nodes: np.ndarray
    #: (B,) states whose node features are finite (:func:`finite_states`; the others score NaN)
    finite: np.ndarray
    #: one observation (a scalar score) rather than a batch
    single: bool
    #: (B,) :func:`obstacle_distances`, or None where obstacles do not change the score
    obstacle_gap: np.ndarray | None


def node_features(humans: np.ndarray, kind: str) -> np.ndarray:
    """Per-pedestrian flow features (..., 4) from human rows (..., 7).

    ``"cartesian"``: position and velocity in the goal frame. ``"logpolar"``: log centre distance, bearing
    (atan2, in (-pi, pi]), and the velocity rotated into the bearing frame (radial = closing direction, and
    tangential). The velocity rotation has unit Jacobian; log-polar positions weigh space by distance ratios, so
    "all pedestrians within a few metres" is a small volume -- unlikely unless the training crowds did that.
    """
    rows = humans[..., :4].astype(np.float64)  # one cast for all four (a new array)
    if kind == "cartesian":
        return rows
    if kind != "logpolar":
        raise ValueError(f"unknown features {kind!r}; known: {sorted(FEATURE_MAPS)}")
    px, py = rows[..., 0], rows[..., 1]
    out = np.empty(rows.shape)
    # a few whole-array operations (one crowd is a handful of numbers: the calls are the cost)
    with np.errstate(invalid="ignore"):  # non-finite inputs give non-finite features, flagged by the caller
        dist = np.maximum(np.hypot(px, py), MIN_DIST)
        unit = rows[..., :2] / dist[..., None]  # cos, sin
        turned = rows[..., 2:, None] * unit[..., None, :]  # [[vx cos, vx sin], [vy cos, vy sin]]
        out[..., 0], out[..., 1] = np.log(dist), np.arctan2(py, px)
        np.add(turned[..., 0, 0], turned[..., 1, 1], out=out[..., 2])  # vx cos + vy sin
        np.subtract(turned[..., 1, 0], turned[..., 0, 1], out=out[..., 3])  # vy cos - vx sin
    return out


def finite_states(features: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """(B,) states whose node features are finite on every node (padded rows are not looked at)."""
    return (np.isfinite(features).all(axis=2) | ~nodes).all(axis=1)


def network_input(features: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The flow's float32 input and the (B,) :func:`finite_states`: features zeroed on padded nodes and in
    states with a non-finite feature, so nothing non-finite reaches the network (those states score NaN)."""
    if np.isfinite(features).all():  # the usual case: no state to zero
        finite, keep = np.ones(len(features), dtype=bool), nodes
    else:
        finite = finite_states(features, nodes)
        keep = nodes & finite[:, None]
    kept = features if keep.all() else np.where(keep[..., None], features, 0.0)
    return kept.astype(np.float32), finite


def graph_nodes(humans: np.ndarray, mask: np.ndarray, sensing_radius: float | None) -> np.ndarray:
    """(B, n) bool nodes of the crowd graphs: real pedestrians (``mask`` 1), within ``sensing_radius`` of the
    robot when one is set."""
    valid = mask > 0.5
    if sensing_radius is not None:
        with np.errstate(invalid="ignore"):  # a NaN position stays a node, so its state scores NaN
            far = np.hypot(humans[..., 0], humans[..., 1]) > sensing_radius
        valid &= ~far
    return valid


def crowd_arrays(observation) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(humans (B, n, 7), mask (B, n), single)`` from one observation, a batch, or a list of observations."""
    if isinstance(observation, (list, tuple)):
        if not observation:
            raise ValueError("empty list of observations")
        observation = stack_observations([{k: o[k] for k in ("humans", "mask")} for o in observation])
    if not isinstance(observation, dict) or "humans" not in observation or "mask" not in observation:
        raise TypeError("expected a crowd observation dict with 'humans' and 'mask' (before any flattening)")
    humans = np.asarray(observation["humans"], dtype=np.float32)
    mask = np.asarray(observation["mask"], dtype=np.float32)
    single = humans.ndim == 2
    if single:
        humans, mask = humans[None], mask[None]
    if humans.ndim != 3 or humans.shape[2] != len(HUMAN_FEATURES) or mask.shape != humans.shape[:2]:
        raise ValueError(
            f"observation['humans'] must be (n, 7) or (B, n, 7) with a matching mask, got {humans.shape} and {mask.shape}"
        )
    return humans, mask, single


def obstacle_distances(observation, batch: int) -> np.ndarray:
    """(B,) distance from the robot (the frame's origin) to the nearest real obstacle edge of each state.

    ``inf`` where there is none (or the observation has no obstacle keys), NaN where a real edge is not finite.
    """
    if isinstance(observation, (list, tuple)):
        if not all("obstacles" in o for o in observation):
            return np.full(batch, np.inf)
        observation = stack_observations(
            [{k: o[k] for k in ("obstacles", "obstacle_mask")} for o in observation]
        )
    if "obstacles" not in observation:
        return np.full(batch, np.inf)
    edges = np.asarray(observation["obstacles"], dtype=np.float64).reshape(batch, -1, 4)
    real = np.asarray(observation["obstacle_mask"], dtype=np.float64).reshape(batch, -1) > 0.5
    start, direction = edges[..., :2], edges[..., 2:] - edges[..., :2]
    length2 = (direction**2).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        along = np.clip(-(start * direction).sum(axis=-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
        gap = np.hypot(*np.moveaxis(start + along[..., None] * direction, -1, 0))
    gap = np.where(real, np.where(np.isfinite(edges).all(axis=-1), gap, np.nan), np.inf)
    nearest = gap.min(axis=1, initial=np.inf)
    return np.where(np.isnan(gap).any(axis=1), np.nan, nearest)


def dataset_states(data) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``(humans, mask, groups)`` for fitting; ``groups`` holds each state's episode for Minari data (else None).

    Minari stores T + 1 observations per episode; all of them are states the robot saw, so all are kept.
    """
    if hasattr(data, "iterate_episodes"):
        from sb3_crowdswitch.dataset_files import (
            episode_observations,
        )  # Minari's one reader, only when needed

        states, groups = episode_observations(data, ("humans", "mask"))
        return states["humans"].astype(np.float32), states["mask"].astype(np.float32), groups
    humans, mask, _ = crowd_arrays(data)
    return humans, mask, None
