"""The LiDAR detector: a planar laser scanner whose rays are cast in the world's pymunk space
(:mod:`~crowdsim.perception.raycast`), so pedestrians hide each other and walls and pillars, with range
noise per ray; its returns are split into clusters at range jumps and every cluster of person-like width
is a detection (:mod:`~crowdsim.perception.clustering`).

All draws come from the numpy generator passed in, through its public methods, in a fixed number of
vectorised calls per scan (:func:`lidar_draws`); the kernels only read them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crowdsim.compiled import compiled
from crowdsim.perception.clustering import _people
from crowdsim.perception.detections import (
    _NO_DRAWS,
    Detector,
    _box_muller,
    _check_fov,
    _check_non_negative,
    _check_positive,
    _check_probability,
)
from crowdsim.perception.raycast import NO_OBSTACLES, ObstacleGeometry, _cast, _directions, obstacle_geometry

#: rays start this far outside the robot's disc so that they never report the robot itself (m)
_RAY_START_MARGIN = 1e-3


def lidar_draws(
    rng: np.random.Generator, n_rays: int, range_std: float, miss_prob: float, min_points: int, out=None
):
    """One scan's random numbers for :func:`lidar_frame`, drawn with numpy's public methods: a uniform per
    ray (an even number), the rays' range noise by pairs (Box-Muller in :func:`_add_noise`: only the rays
    that hit pay for the transform; none when ``range_std`` is 0) and a uniform per possible cluster (the
    classifier's misses, at most ``n_rays // min_points`` clusters; none when ``miss_prob`` is 0)."""
    if range_std > 0:  # into ``out`` when the caller keeps a buffer of n_rays + n_rays % 2 for it
        noise = rng.random(n_rays + n_rays % 2) if out is None else rng.random(out=out)
    else:
        noise = _NO_DRAWS
    uniform = rng.random(n_rays // min_points) if miss_prob > 0 else _NO_DRAWS
    return noise, uniform


@compiled
def _scan(scene, max_range):
    """The noiseless scan of :meth:`LidarDetector.scene` (a tuple): ranges, hits, the rays' cos, sin."""
    centers, radii, segments, vertices, normals, polygons, x0, y0, start_dist, heading, unit, first, step = (
        scene
    )
    cos, sin = _directions(unit, heading)
    layout = (heading + first, step)
    obstacles = (segments, vertices, normals, polygons)
    ranges, hits = _cast(centers, radii, obstacles, x0, y0, start_dist, max_range, cos, sin, 0, layout)
    return ranges, hits, cos, sin


@compiled
def _add_noise(ranges, noise, range_std) -> None:
    """Range noise on the rays that hit: Box-Muller on the pair of uniforms (2j, 2j + 1) that rays 2j and
    2j + 1 share, the cosine's normal for the even ray, the sine's for the odd one (a miss has no range to
    disturb)."""
    n_rays = ranges.shape[0]
    for j in range(0, n_rays, 2):
        odd = j + 1 < n_rays and math.isfinite(ranges[j + 1])
        if math.isfinite(ranges[j]) or odd:
            first, second = _box_muller(noise[j], noise[j + 1])
            if math.isfinite(ranges[j]):
                ranges[j] += first * range_std
            if odd:
                ranges[j + 1] += second * range_std


@compiled
def lidar_frame(
    centers,
    radii,
    segments,
    vertices,
    normals,
    polygons,
    x0,
    y0,
    start,
    heading,
    unit,
    first,
    step,
    params,
    noise,
    uniform,
):
    """One :class:`LidarDetector` scan (its ``params``; the scene of :meth:`LidarDetector.scene`) from the
    draws of :func:`lidar_draws`: person detections (K, 2) and sources (K,)."""
    max_range, range_std, miss_prob, full_circle, gap = (
        params[0],
        params[1],
        params[2],
        params[3] > 0,
        params[4],
    )
    min_points, min_width, max_width, person_radius = int(params[5]), params[6], params[7], params[8]
    scene = (centers, radii, segments, vertices, normals, polygons, x0, y0, start, heading, unit, first, step)
    ranges, hits, cos, sin = _scan(scene, max_range)
    if range_std > 0:
        _add_noise(ranges, noise, range_std)
    positions, sources = _people(
        ranges, hits, cos, sin, x0, y0, full_circle, gap, min_points, min_width, max_width, person_radius
    )
    if miss_prob > 0:
        keep = np.flatnonzero(uniform[: positions.shape[0]] >= miss_prob)
        return positions[keep], sources[keep]
    return positions, sources


@dataclass(frozen=True)
class LidarDetector(Detector):
    """A planar LiDAR whose returns are clustered into person detections.

    :param n_rays: rays per scan, evenly spread over the field of view.
    :param max_range: range of a ray (m); rays that hit nothing return nothing.
    :param fov_deg: field of view (degrees), centred on the robot's heading.
    :param range_std: Gaussian noise on each ray's measured range (m).
    :param cluster_gap: consecutive returns further apart than this start a new cluster (m).
    :param min_points: clusters with fewer returns are dropped (too few points to classify).
    :param min_width: narrowest cluster taken for a person (m): clusters are at least one return wide.
    :param max_width: widest cluster taken for a person (m); walls give wider clusters.
    :param person_radius: radius assumed when pushing a cluster's centroid back to a person's centre (m).
    :param miss_prob: probability that the classifier rejects a person-like cluster.
    """

    n_rays: int = 360
    max_range: float = 10.0
    fov_deg: float = 360.0
    range_std: float = 0.02
    cluster_gap: float = 0.25
    min_points: int = 2
    min_width: float = 0.0
    max_width: float = 0.9
    person_radius: float = 0.3
    miss_prob: float = 0.0

    def __post_init__(self) -> None:
        if int(self.n_rays) != self.n_rays or self.n_rays < 1:
            raise ValueError(f"n_rays must be a positive integer, got {self.n_rays}")
        if int(self.min_points) != self.min_points or self.min_points < 1:
            raise ValueError(f"min_points must be a positive integer, got {self.min_points}")
        _check_positive("max_range", self.max_range)
        if not math.isfinite(self.max_range):
            raise ValueError("a LiDAR needs a finite max_range")
        _check_fov(self.fov_deg)
        _check_non_negative("range_std", self.range_std)
        _check_positive("cluster_gap", self.cluster_gap)
        _check_non_negative("min_width", self.min_width)
        _check_positive("max_width", self.max_width)
        if self.min_width > self.max_width:
            raise ValueError(f"min_width ({self.min_width}) must not exceed max_width ({self.max_width})")
        _check_non_negative("person_radius", self.person_radius)
        _check_probability("miss_prob", self.miss_prob)
        # the rays' directions relative to the heading (not fields: equality and replace() see the fields)
        fov = math.radians(self.fov_deg)
        if self.fov_deg >= 360.0:
            shift, offsets = math.pi, fov * np.arange(self.n_rays) / self.n_rays
        else:
            shift, offsets = fov / 2, fov * (np.arange(self.n_rays) + 0.5) / self.n_rays
        offsets.flags.writeable = False
        relative = offsets - shift
        unit = np.stack([np.cos(relative), np.sin(relative)])
        unit.flags.writeable = False
        object.__setattr__(self, "_ray_shift", shift)
        object.__setattr__(self, "_ray_offsets", offsets)
        # what the kernels turn to the heading: unit vectors, the first ray's angle and the spacing
        object.__setattr__(self, "_rays", (unit, float(relative[0]), fov / self.n_rays))
        settings = (self.max_range, self.range_std, self.miss_prob, 1.0 if self.fov_deg >= 360.0 else 0.0)
        shape = (self.cluster_gap, self.min_points, self.min_width, self.max_width, self.person_radius)
        params = np.array([*settings, *shape], dtype=np.float64)
        params.flags.writeable = False
        object.__setattr__(self, "_params", params)

    def ray_angles(self, heading: float) -> np.ndarray:
        """World-frame directions of the scan's rays, in scan order."""
        return heading - self._ray_shift + self._ray_offsets

    def draws(self, rng: np.random.Generator, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One scan's random numbers (see :func:`lidar_draws`; ``out``: a buffer for the rays' uniforms)."""
        return lidar_draws(rng, int(self.n_rays), self.range_std, self.miss_prob, int(self.min_points), out)

    def ray_directions(self, heading: float) -> tuple[np.ndarray, np.ndarray]:
        """(cos, sin) of the rays' world directions, as the scan casts them (the scan's unit vectors
        turned to the heading: :meth:`ray_angles` to within rounding)."""
        return _directions(self._rays[0], float(heading))

    def scene(self, world, heading: float, geometry: ObstacleGeometry | None = None, radii=None) -> tuple:
        """What :func:`lidar_frame` casts at, flat: agent centres (A, 2), radii (A,), the obstacles (the four
        arrays of :class:`ObstacleGeometry`), the robot's position, the rays' start distance, the heading
        and the rays' layout (unit vectors relative to the heading (2, R), the first ray's angle from the
        heading, the spacing).

        :param geometry: the world's :func:`obstacle_geometry`, when the caller keeps it for the episode;
            None reads it from ``world.obstacle_shapes`` now.
        :param radii: the agents' radii as an array, when the caller keeps it for the episode.
        """
        if geometry is None:
            geometry = obstacle_geometry(world.obstacle_shapes) if world.has_obstacles else NO_OBSTACLES
        if radii is None:
            radii = np.asarray(world.radii, dtype=np.float64)
        robot = world.positions[0]
        start = float(radii[0]) + _RAY_START_MARGIN
        x0, y0 = float(robot[0]), float(robot[1])
        return (world.positions, radii, *geometry, x0, y0, start, float(heading), *self._rays)

    def scan(
        self, world, rng: np.random.Generator, heading: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast the rays: (ranges (R,), inf where nothing was hit; hit agent index (R,), -1 for obstacles
        and misses; ray angles (R,)). The robot is agent 0 and its own disc is never reported.  Ranges are
        pymunk's (``segment_query_first`` in the world's space along :meth:`ray_directions`, ray by ray)
        plus the noise of :meth:`draws`."""
        ranges, hits, _, _ = _scan(self.scene(world, heading), self.max_range)
        noise, _ = self.draws(rng)
        if self.range_std > 0:
            _add_noise(ranges, noise, self.range_std)
        return ranges, hits, self.ray_angles(heading)

    def _frame(self, rng, robot_position, heading, human_positions, sites, world) -> tuple:
        """One scan's person detections; needs the pymunk ``world``, whose agent 0 is the robot (clutter
        comes from its map: no per-episode sites)."""
        if world is None:
            raise ValueError("the LiDAR detector casts rays in the world: pass world=env.unwrapped.world")
        return lidar_frame(*self.scene(world, heading), self.params, *self.draws(rng))

    @property
    def params(self) -> np.ndarray:
        """The settings as :func:`lidar_frame` reads them (read-only)."""
        return self._params
