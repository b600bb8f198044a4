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
        # R and Q are isotropic and every track starts isotropic, so x and y keep identical covariances: one
        # 2x2 (position, velocity) covariance per track, stored as (var_p, cov_pv, var_v), is exact
        self._r = self.config.measurement_std**2
        self._q = self.config.accel_std**2
        self.reset()

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self.x = np.zeros((0, 4))
        self.P = np.zeros((0, 3))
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
        if len(self.x) == 0:
            return
        dt, q = self.config.dt, self._q
        self.x[:, :2] += self.x[:, 2:] * dt
        pp, pv, vv = self.P.T
        self.P = np.stack(
            [pp + 2 * dt * pv + dt**2 * vv + q * dt**4 / 4, pv + dt * vv + q * dt**3 / 2, vv + q * dt**2],
            axis=1,
        )

    def _associate(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(self.x) == 0 or len(z) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        residual = z[None] - self.x[:, None, :2]  # (N, K, 2)
        # squared Mahalanobis distance: the innovation covariance is (var_p + r) I
        cost = (residual**2).sum(axis=2) / (self.P[:, :1] + self._r)
        # a small bias towards confirmed tracks: a tentative one must not steal an established track's detection
        cost = cost + np.where(self.confirmed, 0.0, 1e-3 * self.config.gate)[:, None]
        gated = np.where(cost <= self.config.gate, cost, _INFEASIBLE)
        rows, cols = linear_sum_assignment(gated)
        ok = gated[rows, cols] < _INFEASIBLE
        return rows[ok], cols[ok]

    def _update(self, rows: np.ndarray, z: np.ndarray) -> None:
        if len(rows) == 0:
            return
        pp, pv, vv = self.P[rows].T
        gain_p, gain_v = pp / (pp + self._r), pv / (pp + self._r)
        residual = z - self.x[rows, :2]
        self.x[rows, :2] += gain_p[:, None] * residual
        self.x[rows, 2:] += gain_v[:, None] * residual
        self.P[rows] = np.stack([(1 - gain_p) * pp, (1 - gain_p) * pv, vv - gain_v * pv], axis=1)

    def _birth(self, z: np.ndarray, labels: np.ndarray) -> None:
        count = len(z)
        if count == 0:
            return
        x = np.zeros((count, 4))
        x[:, :2] = z
        P = np.zeros((count, 3))
        P[:, 0] = self._r
        P[:, 2] = self.config.initial_speed_std**2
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
