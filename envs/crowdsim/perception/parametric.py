"""The parametric detector: each pedestrian inside the sensor's range and field of view is detected with
probability ``1 - miss_prob`` at its true position plus Gaussian noise; false positives come as per-frame
clutter (a Poisson number, uniform over the sensed sector) and as persistent clutter sites (fixed per
episode, firing with a probability each frame), the kind a learned detector produces on furniture and
which, unlike per-frame clutter, survives a tracker's birth rule.

All draws come from the numpy generator passed in, through its public methods, in a fixed number of
vectorised calls per frame (:func:`parametric_draws`); the kernel :func:`parametric_frame` only reads them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crowdsim.compiled import compiled
from crowdsim.perception.detections import (
    _NO_DRAWS,
    Detector,
    _box_muller,
    _check_fov,
    _check_non_negative,
    _check_positive,
    _check_probability,
)


def in_view(offsets: np.ndarray, heading: float, max_range: float, fov_deg: float) -> np.ndarray:
    """(K,) whether world offsets (K, 2) from the sensor lie within its range and field of view.

    :param heading: direction the sensor faces (rad, world frame); the field of view is centred on it.
    """
    offsets = np.ascontiguousarray(offsets, dtype=np.float64).reshape(-1, 2)
    return _in_view(
        offsets, 0.0, 0.0, float(heading), float(max_range), math.radians(fov_deg) / 2, fov_deg < 360.0
    )


@compiled
def _in_view(points, x0, y0, heading, max_range, half_fov, limited) -> np.ndarray:
    """(K,) whether points (K, 2) lie within ``max_range`` of (x0, y0) and, when ``limited``, within
    ``half_fov`` of ``heading`` (the arithmetic of numpy's hypot and remainder, libm's atan2)."""
    inside = np.empty(points.shape[0], dtype=np.bool_)
    for i in range(points.shape[0]):
        dx, dy = points[i, 0] - x0, points[i, 1] - y0
        inside[i] = math.hypot(dx, dy) <= max_range
        if limited and inside[i]:
            bearing = (math.atan2(dy, dx) - heading + np.pi) % (2 * np.pi) - np.pi
            inside[i] = abs(bearing) <= half_fov
    return inside


def parametric_draws(rng: np.random.Generator, n_humans: int, n_sites: int, params: np.ndarray) -> np.ndarray:
    """One frame's random numbers for :func:`parametric_frame`, drawn with numpy's public methods: the
    clutter count (``poisson``), then one block of uniforms (``random``): the misses of the ``n_humans``
    pedestrians (when ``miss_prob > 0``), the firings of the ``n_sites`` sites, the radii then the angles
    of the clutter points, and a pair per pedestrian and per site for its position noise (Box-Muller, when
    ``position_std > 0``)."""
    std, miss_prob, clutter_rate = params[0], params[1], params[2]
    n_clutter = int(rng.poisson(clutter_rate)) if clutter_rate > 0 else 0
    n_noise = 2 * (n_humans + n_sites) if std > 0 else 0
    n_uniform = (n_humans if miss_prob > 0 else 0) + n_sites + 2 * n_clutter + n_noise
    return rng.random(n_uniform) if n_uniform else _NO_DRAWS


@compiled
def parametric_frame(humans, x0, y0, heading, params, sites, uniform):
    """One frame of :class:`ParametricDetector` (its ``params``) from the draws of
    :func:`parametric_draws`: detection positions (K, 2), sources (K,).

    Each pedestrian and each site has its own pair of noise draws, used when it is detected, so a miss
    elsewhere does not shift anybody's noise.
    """
    std, miss_prob, site_prob, max_range, half_fov = params[0], params[1], params[3], params[4], params[5]
    limited = params[6] > 0
    n, n_sites = humans.shape[0], sites.shape[0]
    misses = n if miss_prob > 0 else 0
    n_noise = 2 * (n + n_sites) if std > 0 else 0
    noise = uniform.shape[0] - n_noise  # where the noise pairs start
    n_clutter = (noise - misses - n_sites) // 2
    inside = _in_view(humans, x0, y0, heading, max_range, half_fov, limited)
    site_inside = _in_view(sites, x0, y0, heading, max_range, half_fov, limited)
    positions = np.empty((n + n_clutter + n_sites, 2))
    sources = np.full(n + n_clutter + n_sites, -1, dtype=np.int64)
    count = 0
    for i in range(n):
        if inside[i] and (misses == 0 or uniform[i] >= miss_prob):
            positions[count, 0], positions[count, 1] = humans[i, 0], humans[i, 1]
            if std > 0:
                nx, ny = _box_muller(uniform[noise + 2 * i], uniform[noise + 2 * i + 1])
                positions[count, 0] += nx * std
                positions[count, 1] += ny * std
            sources[count] = i
            count += 1
    # per-frame clutter: area-uniform radius, uniform angle in the field of view, turned to the heading
    cos_h, sin_h = math.cos(heading), math.sin(heading)
    first = misses + n_sites
    for i in range(n_clutter):
        radius = max_range * math.sqrt(uniform[first + i])
        angle = -half_fov + 2 * half_fov * uniform[first + n_clutter + i]
        x, y = radius * math.cos(angle), radius * math.sin(angle)
        positions[count, 0] = x0 + (x * cos_h - y * sin_h)
        positions[count, 1] = y0 + (x * sin_h + y * cos_h)
        count += 1
    for s in range(n_sites):
        if site_inside[s] and uniform[misses + s] < site_prob:
            positions[count, 0], positions[count, 1] = sites[s, 0], sites[s, 1]
            if std > 0:
                j = noise + 2 * (n + s)
                nx, ny = _box_muller(uniform[j], uniform[j + 1])
                positions[count, 0] += nx * std
                positions[count, 1] += ny * std
            count += 1
    return positions[:count], sources[:count]


def _sample_sector(rng: np.random.Generator, count: int, max_range: float, fov_deg: float) -> np.ndarray:
    """``count`` points uniform over the sensed sector (area-uniform), as offsets for heading 0."""
    half = math.radians(fov_deg) / 2
    radius = max_range * np.sqrt(rng.random(count))
    angle = rng.uniform(-half, half, count)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)


@dataclass(frozen=True)
class ParametricDetector(Detector):
    """Detections drawn from a noise model around the true positions.

    :param position_std: standard deviation of the Gaussian position noise per axis (m).
    :param miss_prob: probability that a visible pedestrian is not detected in a frame.
    :param clutter_rate: mean number of per-frame false positives (Poisson) over the sensed sector.
    :param static_clutter: number of persistent clutter sites per episode, placed uniformly in the
        sector around the robot's start and fixed in the world.
    :param static_clutter_prob: probability that a site inside the field of view fires in a frame.
    :param max_range: sensing range (m).
    :param fov_deg: field of view (degrees), centred on the robot's heading (the goal direction).
    """

    position_std: float = 0.0
    miss_prob: float = 0.0
    clutter_rate: float = 0.0
    static_clutter: int = 0
    static_clutter_prob: float = 0.0
    max_range: float = math.inf
    fov_deg: float = 360.0

    def __post_init__(self) -> None:
        _check_non_negative("position_std", self.position_std)
        _check_probability("miss_prob", self.miss_prob)
        _check_non_negative("clutter_rate", self.clutter_rate)
        if int(self.static_clutter) != self.static_clutter or self.static_clutter < 0:
            raise ValueError(f"static_clutter must be a non-negative integer, got {self.static_clutter}")
        _check_probability("static_clutter_prob", self.static_clutter_prob)
        _check_positive("max_range", self.max_range)
        _check_fov(self.fov_deg)
        if (self.clutter_rate > 0 or self.static_clutter > 0) and not math.isfinite(self.max_range):
            raise ValueError("clutter needs a finite max_range: false positives are spread over the sector")
        # the settings as parametric_frame reads them (not a field: equality and replace() see the fields)
        half_fov, limited = math.radians(self.fov_deg) / 2, 1.0 if self.fov_deg < 360.0 else 0.0
        values = (self.position_std, self.miss_prob, self.clutter_rate, self.static_clutter_prob)
        params = np.array([*values, self.max_range, half_fov, limited])
        params.flags.writeable = False
        object.__setattr__(self, "_params", params)

    def start(self, rng: np.random.Generator, robot_position: np.ndarray, heading: float) -> np.ndarray:
        """Draw this episode's persistent clutter sites (world frame, (S, 2))."""
        if self.static_clutter == 0:
            return np.zeros((0, 2))
        offsets = _sample_sector(rng, int(self.static_clutter), self.max_range, 360.0)
        return np.asarray(robot_position, dtype=np.float64) + offsets

    def _frame(self, rng, robot_position, heading, human_positions, sites, world) -> tuple:
        """One frame of detections (``world`` unused: the LiDAR needs it)."""
        humans = np.ascontiguousarray(human_positions, dtype=np.float64).reshape(-1, 2)
        sites = np.ascontiguousarray(sites, dtype=np.float64).reshape(-1, 2)
        x0, y0 = float(robot_position[0]), float(robot_position[1])
        draws = parametric_draws(rng, len(humans), len(sites), self._params)
        return parametric_frame(humans, x0, y0, heading, self._params, sites, draws)
