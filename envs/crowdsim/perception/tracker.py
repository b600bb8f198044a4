"""A multi-object tracker: one constant-velocity Kalman filter per track, Hungarian assignment with gating.

Each step: predict every track by ``dt``; match detections to tracks by ``scipy.optimize.linear_sum_assignment``
on the Mahalanobis distance of the detection from the track's predicted position (pairs beyond the gate are
never matched); update matched tracks; count a miss for the others.  A track is born *tentative* from an
unmatched detection and is *confirmed* after ``birth_hits`` consecutive hits (a tentative track that misses
once is dropped); a confirmed track is carried by prediction while it misses and dies after more than
``death_misses`` consecutive misses.  Velocities are the filters' estimates: the tracker never sees a true
velocity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

#: chi-square 99 % quantile with 2 degrees of freedom: the default gate on the squared Mahalanobis distance
CHI2_2DOF_99 = 9.21
_INFEASIBLE = 1e12


class Tracks(NamedTuple):
    """Confirmed tracks after a step (world frame)."""

    ids: np.ndarray  # (N,) stable track ids
    positions: np.ndarray  # (N, 2)
    velocities: np.ndarray  # (N, 2)
    misses: np.ndarray  # (N,) consecutive missed frames (0: updated this step)
    sources: np.ndarray  # (N,) source of the last detection the track took (bookkeeping, -1 = clutter)


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of :class:`MultiObjectTracker`.

    :param dt: time between frames (s).
    :param measurement_std: standard deviation of a detection's position per axis (m), the filter's R.
    :param accel_std: white-noise acceleration of the constant-velocity model (m/s^2), the filter's Q.
    :param initial_speed_std: prior standard deviation of a new track's velocity per axis (m/s).
    :param gate: largest squared Mahalanobis distance at which a detection may join a track.
    :param birth_hits: consecutive hits that confirm a tentative track (k).
    :param death_misses: consecutive misses a confirmed track survives (m); one more and it is dropped.
    """

    dt: float = 0.25
    measurement_std: float = 0.1
    accel_std: float = 1.0
    initial_speed_std: float = 1.0
    gate: float = CHI2_2DOF_99
    birth_hits: int = 3
    death_misses: int = 4

    def __post_init__(self) -> None:
        for name in ("dt", "measurement_std", "accel_std", "initial_speed_std", "gate"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0 and np.isfinite(value)):
                raise ValueError(f"tracker {name} must be a positive finite number, got {value!r}")
        for name in ("birth_hits", "death_misses"):
            value = getattr(self, name)
            if int(value) != value or value < (1 if name == "birth_hits" else 0):
                low = 1 if name == "birth_hits" else 0
                raise ValueError(f"tracker {name} must be an integer >= {low}, got {value!r}")


class MultiObjectTracker:
    """Tracks of a crowd from per-frame position detections.

    :param config: the tracker's settings (or pass them as keywords).
    """

    def __init__(self, config: TrackerConfig | None = None, **kwargs) -> None:
        self.config = config if config is not None else TrackerConfig(**kwargs)
        if config is not None and kwargs:
            raise TypeError("pass either a TrackerConfig or keywords, not both")
        dt = self.config.dt
        self._F = np.eye(4)
        self._F[0, 2] = self._F[1, 3] = dt
        q = self.config.accel_std**2
        block = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * q
        self._Q = np.zeros((4, 4))
        self._Q[np.ix_([0, 2], [0, 2])] = block
        self._Q[np.ix_([1, 3], [1, 3])] = block
        self._R = np.eye(2) * self.config.measurement_std**2
        self.reset()

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self.x = np.zeros((0, 4))
        self.P = np.zeros((0, 4, 4))
        self.ids = np.zeros(0, dtype=np.int64)
        self.hits = np.zeros(0, dtype=np.int64)
        self.misses = np.zeros(0, dtype=np.int64)
        self.confirmed = np.zeros(0, dtype=bool)
        self.sources = np.zeros(0, dtype=np.int64)
        self._next_id = 0

    def step(self, detections: np.ndarray, sources: np.ndarray | None = None) -> Tracks:
        """Advance one frame with this frame's detections (K, 2); returns the confirmed tracks.

        :param sources: (K,) bookkeeping labels carried to the tracks (not used for association).
        """
        z = np.asarray(detections, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(z).all():
            raise ValueError("detections must be finite")
        labels = np.full(len(z), -1, dtype=np.int64) if sources is None else np.asarray(sources, np.int64)
        self._predict()
        rows, cols = self._associate(z)
        matched = np.zeros(len(self.x), dtype=bool)
        matched[rows] = True
        self._update(rows, z[cols])
        self.sources[rows] = labels[cols]
        self.hits[rows] += 1
        self.misses[rows] = 0
        self.misses[~matched] += 1
        self.confirmed |= self.hits >= self.config.birth_hits
        # tentative tracks die at their first miss; confirmed ones after more than death_misses
        keep = np.where(self.confirmed, self.misses <= self.config.death_misses, self.misses == 0)
        self._select(keep)
        fresh = np.ones(len(z), dtype=bool)
        fresh[cols] = False
        self._birth(z[fresh], labels[fresh])
        return self.tracks()

    def tracks(self) -> Tracks:
        c = self.confirmed
        return Tracks(
            self.ids[c].copy(),
            self.x[c, :2].copy(),
            self.x[c, 2:].copy(),
            self.misses[c].copy(),
            self.sources[c].copy(),
        )

    # -- filter -------------------------------------------------------------------------------------------
    def _predict(self) -> None:
        if len(self.x):
            self.x = self.x @ self._F.T
            self.P = self._F @ self.P @ self._F.T + self._Q

    def _innovation_cov(self) -> np.ndarray:
        return self.P[:, :2, :2] + self._R

    def _associate(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(self.x) == 0 or len(z) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        residual = z[None] - self.x[:, None, :2]  # (N, K, 2)
        inverse = np.linalg.inv(self._innovation_cov())  # (N, 2, 2)
        cost = np.einsum("nki,nij,nkj->nk", residual, inverse, residual)
        # confirmed tracks first: a tentative track must not steal a detection from an established one
        cost = cost + np.where(self.confirmed, 0.0, self.config.gate)[:, None] * 1e-3
        gated = np.where(cost <= self.config.gate, cost, _INFEASIBLE)
        rows, cols = linear_sum_assignment(gated)
        ok = gated[rows, cols] < _INFEASIBLE
        return rows[ok], cols[ok]

    def _update(self, rows: np.ndarray, z: np.ndarray) -> None:
        if len(rows) == 0:
            return
        P = self.P[rows]
        S = P[:, :2, :2] + self._R
        K = P[:, :, :2] @ np.linalg.inv(S)  # (M, 4, 2)
        self.x[rows] = self.x[rows] + np.einsum("mij,mj->mi", K, z - self.x[rows, :2])
        KH = np.zeros((len(rows), 4, 4))
        KH[:, :, :2] = K
        self.P[rows] = (np.eye(4) - KH) @ P

    def _birth(self, z: np.ndarray, labels: np.ndarray) -> None:
        count = len(z)
        if count == 0:
            return
        x = np.zeros((count, 4))
        x[:, :2] = z
        P = np.zeros((count, 4, 4))
        P[:, 0, 0] = P[:, 1, 1] = self.config.measurement_std**2
        P[:, 2, 2] = P[:, 3, 3] = self.config.initial_speed_std**2
        self.x = np.concatenate([self.x, x])
        self.P = np.concatenate([self.P, P])
        self.ids = np.concatenate([self.ids, self._next_id + np.arange(count)])
        self._next_id += count
        self.hits = np.concatenate([self.hits, np.ones(count, dtype=np.int64)])
        self.misses = np.concatenate([self.misses, np.zeros(count, dtype=np.int64)])
        self.confirmed = np.concatenate([self.confirmed, np.full(count, self.config.birth_hits <= 1)])
        self.sources = np.concatenate([self.sources, labels])

    def _select(self, keep: np.ndarray) -> None:
        for name in ("x", "P", "ids", "hits", "misses", "confirmed", "sources"):
            setattr(self, name, getattr(self, name)[keep])
