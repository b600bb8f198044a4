"""A multi-object tracker: one constant-velocity Kalman filter per track, Hungarian assignment with gating.

Each step: predict every track by ``dt``; match detections to tracks by ``scipy.optimize.linear_sum_assignment``
on the Mahalanobis distance of the detection from the track's predicted position (pairs beyond the gate are
never matched); update matched tracks; count a miss for the others.  A track is born *tentative* from an
unmatched detection and is *confirmed* after ``birth_hits`` consecutive hits (a tentative track that misses
once is dropped); a confirmed track is carried by prediction while it misses and dies after more than
``death_misses`` consecutive misses.  Velocities are the filters' estimates: the tracker never sees a true
velocity.

The per-frame work runs in two numba kernels over one preallocated table of tracks: predict and gate (which
also recognises the common frame where no two detections compete for a track and no detection for two
tracks, whose assignment is every gated pair), then update, drop and birth.  Only frames with competition
call the Hungarian solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from crowdsim.compiled import compiled

#: chi-square 99 % quantile with 2 degrees of freedom: the default gate on the squared Mahalanobis distance
CHI2_2DOF_99 = 9.21
_INFEASIBLE = 1e12
#: columns of the track table: filter state [px, py, vx, vy, var_p, cov_pv, var_v] and bookkeeping
#: [id, hits, misses, confirmed, source]
_STATE, _BOOKS = 7, 5
_NOT_FINITE, _COMPETING = -2, -1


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
        c = self.config
        r, q, dt = c.measurement_std**2, c.accel_std**2, c.dt
        # R and Q are isotropic and every track starts isotropic, so x and y keep identical covariances: one
        # 2x2 (position, velocity) covariance per track, (var_p, cov_pv, var_v), is exact.  The constants
        # are evaluated here, in Python, as the filter's formulas write them (the kernels only combine them)
        self._constants = np.array(
            [
                dt,
                2 * dt,
                dt**2,
                q * dt**4 / 4,
                q * dt**3 / 2,
                q * dt**2,
                r,
                c.gate,
                1e-3 * c.gate,
                c.initial_speed_std**2,
                c.birth_hits,
                c.death_misses,
            ]
        )
        self.reset()

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self._n = 0
        self._next_id = 0
        self._costs = np.empty((16, 16))
        self._pairs = np.empty((16, 2), dtype=np.int64)
        self._grow(16)

    def __len__(self) -> int:
        """Tracks held, tentative ones included."""
        return self._n

    def _grow(self, capacity: int) -> None:
        # one row per track: filter state [px, py, vx, vy, var_p, cov_pv, var_v] and bookkeeping
        # [id, hits, misses, confirmed, source]; rows beyond _n are free space for births
        state, books = np.zeros((capacity, _STATE)), np.zeros((capacity, _BOOKS), dtype=np.int64)
        if self._n:
            state[: self._n], books[: self._n] = self._state[: self._n], self._books[: self._n]
        self._state, self._books = state, books
        self._refresh_table()

    def _refresh_table(self) -> None:
        # the arrays the fused kernels take, as one tuple kept beside them: a step passes it as it is
        self._table = (self._state, self._books, self._constants, self._costs, self._pairs)

    def step(self, detections: np.ndarray, sources: np.ndarray | None = None) -> Tracks:
        """Advance one frame with this frame's detections (K, 2); returns the confirmed tracks.

        :param sources: (K,) bookkeeping labels carried to the tracks (not used for association).
        """
        z = np.ascontiguousarray(detections, dtype=np.float64).reshape(-1, 2)
        labels = np.full(len(z), -1, dtype=np.int64) if sources is None else np.asarray(sources, np.int64)
        self._reserve(len(z))
        count = self._assign(self._gate(z), len(z))
        self._n, self._next_id, motion, books = _update_and_select(
            self._state, self._books, self._n, z, labels, self._pairs, count, self._constants, self._next_id
        )
        return tracks_from_table(motion, books)

    def tracks(self) -> Tracks:
        """The confirmed tracks now (copies)."""
        confirmed = np.flatnonzero(self._books[: self._n, 3])
        state, books = self._state[confirmed], self._books[confirmed]
        return Tracks(books[:, 0], state[:, :2], state[:, 2:4], books[:, 2], books[:, 4])

    # -- the frame's parts, for callers that fuse them with detection (PerceivedCrowd) ----------------------
    def _reserve(self, k: int) -> None:
        """Room for ``k`` more tracks and an (n, k) cost matrix."""
        n = self._n
        if n + k > len(self._state):
            self._grow(2 * (n + k))
        if n > self._costs.shape[0] or k > self._costs.shape[1]:
            self._costs = np.empty((max(n, self._costs.shape[0]) * 2, max(k, self._costs.shape[1]) * 2))
            self._pairs = np.empty((len(self._costs), 2), dtype=np.int64)
            self._refresh_table()

    def _gate(self, z: np.ndarray) -> int:
        """Predict and gate (see :func:`_predict_and_gate`); needs :meth:`_reserve` for ``len(z)``."""
        count = _predict_and_gate(
            self._state, self._books, self._n, z, self._constants, self._costs, self._pairs
        )
        if count == _NOT_FINITE:
            raise ValueError("detections must be finite")
        return count

    def _assign(self, count: int, k: int) -> int:
        """The pairs of this frame in ``_pairs``: the gate's when it found no competition, else the Hungarian
        assignment's on the gated costs (pairs beyond the gate are never matched)."""
        if count != _COMPETING:
            return count
        rows, cols = linear_sum_assignment(self._costs[: self._n, :k])
        return _gated_pairs(self._costs, rows, cols, self._pairs)


def tracks_from_table(motion: np.ndarray, books: np.ndarray) -> Tracks:
    """:class:`Tracks` from :func:`_update_and_select`'s (C, 4) motion and (3, C) ids, misses, sources."""
    return Tracks(books[0], motion[:, :2], motion[:, 2:], books[1], books[2])


@compiled
def _predict_and_gate(state, books, n, z, constants, costs, pairs) -> int:
    """Predict the ``n`` tracks by ``dt`` and write the gated costs (n, K) of detections ``z`` to ``costs``.

    Returns the number of pairs written to ``pairs`` when the assignment is trivial (every track gates at
    most one detection and every detection at most one track: the optimum takes every gated pair, as
    ``linear_sum_assignment`` on ``costs`` would), -1 when the Hungarian solver must decide, or
    ``_NOT_FINITE`` (and nothing changed) when a detection is not finite.
    """
    for j in range(z.shape[0]):
        if not (math.isfinite(z[j, 0]) and math.isfinite(z[j, 1])):
            return _NOT_FINITE
    dt, two_dt, dt2, q_pp, q_pv, q_vv = (
        constants[0],
        constants[1],
        constants[2],
        constants[3],
        constants[4],
        constants[5],
    )
    r, gate, tentative_bias = constants[6], constants[7], constants[8]
    for i in range(n):
        s = state[i]
        s[0] += s[2] * dt
        s[1] += s[3] * dt
        pp, pv, vv = s[4], s[5], s[6]
        s[4] = pp + two_dt * pv + dt2 * vv + q_pp
        s[5] = pv + dt * vv + q_pv
        s[6] = vv + q_vv
    k = z.shape[0]
    if n == 0 or k == 0:
        return 0
    trivial = True
    column_hits = np.zeros(k, dtype=np.int64)
    for i in range(n):
        # squared Mahalanobis distance: the innovation covariance is (var_p + r) I
        spread = state[i, 4] + r
        # a small bias towards confirmed tracks: a tentative one must not steal an established track's detection
        bias = 0.0 if books[i, 3] else tentative_bias
        row_hits = 0
        for j in range(k):
            dx, dy = z[j, 0] - state[i, 0], z[j, 1] - state[i, 1]
            cost = (dx * dx + dy * dy) / spread + bias
            if cost <= gate:
                costs[i, j] = cost
                row_hits += 1
                column_hits[j] += 1
            else:
                costs[i, j] = _INFEASIBLE
        trivial = trivial and row_hits <= 1
    if not trivial or column_hits.max() > 1:
        return -1
    count = 0
    for i in range(n):
        for j in range(k):
            if costs[i, j] < _INFEASIBLE:
                pairs[count, 0], pairs[count, 1] = i, j
                count += 1
    return count


@compiled
def _gated_pairs(costs, rows, cols, pairs) -> int:
    """Write the assigned pairs within the gate to ``pairs``; returns how many."""
    count = 0
    for p in range(rows.shape[0]):
        if costs[rows[p], cols[p]] < _INFEASIBLE:
            pairs[count, 0], pairs[count, 1] = rows[p], cols[p]
            count += 1
    return count


@compiled
def _update_and_select(state, books, n, z, labels, pairs, count, constants, next_id):
    """Update the matched tracks, count misses, drop dead tracks, append the births of unmatched detections.

    Returns the new number of tracks, the next track id, and the confirmed tracks in two fresh arrays:
    (C, 4) positions and velocities, (3, C) ids, misses and sources.
    """
    r, initial_var_v = constants[6], constants[9]
    birth_hits, death_misses = int(constants[10]), int(constants[11])
    k = z.shape[0]
    matched = np.zeros(n, dtype=np.bool_)
    taken = np.zeros(k, dtype=np.bool_)
    for p in range(count):
        i, j = pairs[p, 0], pairs[p, 1]
        s = state[i]
        pp, pv, vv = s[4], s[5], s[6]
        gain_p, gain_v = pp / (pp + r), pv / (pp + r)
        rx, ry = z[j, 0] - s[0], z[j, 1] - s[1]
        s[0] += gain_p * rx
        s[1] += gain_p * ry
        s[2] += gain_v * rx
        s[3] += gain_v * ry
        s[4], s[5], s[6] = (1 - gain_p) * pp, (1 - gain_p) * pv, vv - gain_v * pv
        books[i, 4] = labels[j]
        books[i, 1] += 1
        books[i, 2] = 0
        matched[i] = True
        taken[j] = True
    kept = 0
    for i in range(n):
        if not matched[i]:
            books[i, 2] += 1
        if books[i, 1] >= birth_hits:
            books[i, 3] = 1
        # tentative tracks die at their first miss; confirmed ones after more than death_misses
        alive = books[i, 2] <= death_misses if books[i, 3] else books[i, 2] == 0
        if alive:
            if kept != i:
                state[kept], books[kept] = state[i], books[i]
            kept += 1
    for j in range(k):
        if not taken[j]:
            state[kept, :2] = z[j]
            state[kept, 2:] = 0.0
            state[kept, 4], state[kept, 6] = r, initial_var_v
            books[kept, 0], books[kept, 1], books[kept, 2] = next_id, 1, 0
            books[kept, 3], books[kept, 4] = birth_hits <= 1, labels[j]
            next_id += 1
            kept += 1
    confirmed = 0
    for i in range(kept):
        confirmed += books[i, 3]
    motion, labels_out = np.empty((confirmed, 4)), np.empty((3, confirmed), dtype=np.int64)
    row = 0
    for i in range(kept):
        if books[i, 3]:
            motion[row] = state[i, :4]
            labels_out[0, row], labels_out[1, row], labels_out[2, row] = books[i, 0], books[i, 2], books[i, 4]
            row += 1
    return kept, next_id, motion, labels_out
