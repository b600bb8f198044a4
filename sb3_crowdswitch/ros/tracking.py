"""Pedestrian velocities from successive position frames: a constant-velocity tracker.

A ``geometry_msgs/PoseArray`` carries positions only, in no particular order, and a detector may miss
people or find new ones. Each frame is matched to the known tracks (Hungarian assignment on the distance
between a track's constant-velocity prediction and each detection, within a gate); a matched track's
velocity is its displacement over the time between its two frames, a new track starts at rest (as the
envs' pedestrians do at reset), and a track not seen for ``max_age`` seconds is forgotten.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


class ConstantVelocityTracker:
    """Tracks of pedestrians seen in successive frames, each with a finite-difference velocity.

    :param gate: largest distance (m) between a track's predicted position and a detection to match them.
    :param max_age: seconds a track survives without being detected.
    """

    def __init__(self, gate: float = 1.0, max_age: float = 1.0) -> None:
        if not (np.isfinite(gate) and gate > 0):
            raise ValueError(f"gate must be a positive number of metres, got {gate}")
        if not (np.isfinite(max_age) and max_age > 0):
            raise ValueError(f"max_age must be a positive number of seconds, got {max_age}")
        self.gate = float(gate)
        self.max_age = float(max_age)
        self.reset()

    def reset(self) -> None:
        """Forget every track."""
        self.positions = np.zeros((0, 2))
        self.velocities = np.zeros((0, 2))
        self.seen = np.zeros(0)  # stamp of each track's last detection
        self.stamp: float | None = None

    def update(self, positions: np.ndarray, stamp: float) -> np.ndarray:
        """Take one frame; returns the velocity (n, 2) of each detection, in the frame's order.

        :param positions: (n, 2) finite world positions of the detected pedestrians.
        :param stamp: the frame's measurement time, s. A frame older than the last one (a bag replay that
            loops, a simulator reset) restarts the tracks; a frame with the same stamp is a repeat and
            changes nothing.
        :raises ValueError: for a wrong shape or non-finite positions.
        """
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(positions).all() or not np.isfinite(stamp):
            raise ValueError("pedestrian positions and their stamp must be finite")
        stamp = float(stamp)
        if self.stamp is not None and stamp == self.stamp:
            return self._velocities_of(positions)
        if self.stamp is not None and stamp < self.stamp:
            self.reset()
        alive = stamp - self.seen <= self.max_age
        self.positions, self.velocities, self.seen = (
            self.positions[alive],
            self.velocities[alive],
            self.seen[alive],
        )
        tracks, detections = self._match(positions, stamp)
        velocities = np.zeros_like(positions)
        dt = stamp - self.seen[tracks]
        velocities[detections] = (positions[detections] - self.positions[tracks]) / dt[:, None]
        unmatched = np.setdiff1d(np.arange(len(self.positions)), tracks)
        self.positions = np.concatenate([positions, self.positions[unmatched]])
        self.velocities = np.concatenate([velocities, self.velocities[unmatched]])
        self.seen = np.concatenate([np.full(len(positions), stamp), self.seen[unmatched]])
        self.stamp = stamp
        return velocities

    def _match(self, positions: np.ndarray, stamp: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices of matched (tracks, detections) within the gate."""
        if not len(self.positions) or not len(positions):
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        predicted = self.positions + self.velocities * (stamp - self.seen)[:, None]
        cost = np.linalg.norm(predicted[:, None] - positions[None], axis=2)
        tracks, detections = linear_sum_assignment(cost)
        near = cost[tracks, detections] <= self.gate
        return tracks[near], detections[near]

    def _velocities_of(self, positions: np.ndarray) -> np.ndarray:
        """Velocities of the tracks at exactly these positions (a repeated frame), zero for unknown ones."""
        velocities = np.zeros_like(positions)
        if len(self.positions) and len(positions):
            cost = np.linalg.norm(self.positions[:, None] - positions[None], axis=2)
            tracks, detections = linear_sum_assignment(cost)
            same = cost[tracks, detections] == 0.0
            velocities[detections[same]] = self.velocities[tracks[same]]
        return velocities
