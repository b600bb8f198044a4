"""Person detectors: what a robot's perception reports each step, from the world's true state.

Two models, both seeded and deterministic (all draws come from the generator passed in):

* :class:`ParametricDetector` -- each pedestrian inside the sensor's range and field of view is detected
  with probability ``1 - miss_prob`` at its true position plus Gaussian noise; false positives come as
  per-frame clutter (a Poisson number, uniform over the sensed sector) and as persistent clutter sites
  (fixed per episode, firing with a probability each frame), the kind a learned detector produces on
  furniture and which, unlike per-frame clutter, survives a tracker's birth rule.
* :class:`LidarDetector` -- a planar laser scanner: rays cast in the world's pymunk space
  (``segment_query_first``), so pedestrians hide each other and walls and pillars, range noise per ray;
  returns are split into clusters at range jumps and every cluster of person-like width is a detection
  (a DR-SPAAM-like classifier reduced to its geometry), so pillar corners and broken-up wall pieces give
  the false positives.

A detection's ``source`` is the index of the pedestrian it came from, or -1 for clutter; it is bookkeeping
for ``info["perception"]`` and never reaches the tracker or the observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pymunk
from numba import njit

#: a query posing as a sensor sees agents (category 01) and obstacles (category 10) alike
_SENSOR_FILTER = pymunk.ShapeFilter(categories=0b11, mask=0b11)
#: rays start this far outside the robot's disc so that they never report the robot itself (m)
_RAY_START_MARGIN = 1e-3
#: obstacle bounding boxes are grown by this much before deciding that a ray cannot touch them (m)
_BOX_MARGIN = 1e-6


class Detections(NamedTuple):
    """One frame of detections in the world frame."""

    positions: np.ndarray  # (K, 2)
    sources: np.ndarray  # (K,) index of the true pedestrian, -1 for clutter

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros((0, 2)), np.zeros(0, dtype=np.int64))


def _check_probability(name: str, value: float) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
    return value


def _check_non_negative(name: str, value: float) -> float:
    value = float(value)
    if not value >= 0.0:  # also refuses NaN
        raise ValueError(f"{name} must be >= 0, got {value}")
    return value


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not value > 0.0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value


def _check_fov(fov_deg: float) -> float:
    fov_deg = float(fov_deg)
    if not 0.0 < fov_deg <= 360.0:
        raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg}")
    return fov_deg


def in_view(offsets: np.ndarray, heading: float, max_range: float, fov_deg: float) -> np.ndarray:
    """(K,) whether world offsets (K, 2) from the sensor lie within its range and field of view.

    :param heading: direction the sensor faces (rad, world frame); the field of view is centred on it.
    """
    offsets = np.ascontiguousarray(offsets, dtype=np.float64).reshape(-1, 2)
    return _in_view(
        offsets, 0.0, 0.0, float(heading), float(max_range), math.radians(fov_deg) / 2, fov_deg < 360.0
    )


@njit(cache=True)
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


@njit(cache=True)
def _passing(points, x0, y0, heading, max_range, half_fov, limited, draws, probability, below) -> np.ndarray:
    """Indices of the points in view (see :func:`_in_view`) whose draw is below ``probability``
    (``below``) or not."""
    inside = _in_view(points, x0, y0, heading, max_range, half_fov, limited)
    keep = np.empty(points.shape[0], dtype=np.int64)
    count = 0
    for i in range(points.shape[0]):
        if inside[i] and (draws[i] < probability) == below:
            keep[count] = i
            count += 1
    return keep[:count]


@njit(cache=True)
def parametric_frame(rng, humans, x0, y0, heading, params, sites):
    """One frame of :class:`ParametricDetector` (its ``params``): detection positions (K, 2), sources (K,).

    The draws, in the generator's order: misses, position noise, the clutter count, the clutter radii and
    angles and the site firings (consecutive uniform draws), the sites' noise.  numba's ``Generator``
    methods are numpy's algorithms on the same bit generator, so the frame is the one numpy's calls draw.
    """
    std, miss_prob, clutter_rate, site_prob, max_range, half_fov = (
        params[0],
        params[1],
        params[2],
        params[3],
        params[4],
        params[5],
    )
    limited = params[6] > 0
    found = _passing(
        humans, x0, y0, heading, max_range, half_fov, limited, rng.random(humans.shape[0]), miss_prob, False
    )
    noise = rng.normal(0.0, 1.0, (found.shape[0], 2))
    n_clutter = rng.poisson(clutter_rate) if clutter_rate > 0 else 0
    uniform = rng.random(2 * n_clutter + sites.shape[0])
    fired = _passing(
        sites, x0, y0, heading, max_range, half_fov, limited, uniform[2 * n_clutter :], site_prob, True
    )
    site_noise = rng.normal(0.0, 1.0, (fired.shape[0], 2))
    n_found, n_fired = found.shape[0], fired.shape[0]
    positions = np.empty((n_found + n_clutter + n_fired, 2))
    sources = np.full(n_found + n_clutter + n_fired, -1, dtype=np.int64)
    for i in range(n_found):
        positions[i, 0] = humans[found[i], 0] + noise[i, 0] * std
        positions[i, 1] = humans[found[i], 1] + noise[i, 1] * std
        sources[i] = found[i]
    # per-frame clutter: area-uniform radius, angle as numpy's uniform(-half_fov, half_fov), turned to the
    # heading
    cos_h, sin_h = math.cos(heading), math.sin(heading)
    low = -half_fov
    span = half_fov - low
    for i in range(n_clutter):
        radius = max_range * math.sqrt(uniform[i])
        angle = low + span * uniform[n_clutter + i]
        x, y = radius * math.cos(angle), radius * math.sin(angle)
        positions[n_found + i, 0] = x0 + (x * cos_h - y * sin_h)
        positions[n_found + i, 1] = y0 + (x * sin_h + y * cos_h)
    for i in range(n_fired):
        positions[n_found + n_clutter + i, 0] = sites[fired[i], 0] + site_noise[i, 0] * std
        positions[n_found + n_clutter + i, 1] = sites[fired[i], 1] + site_noise[i, 1] * std
    return positions, sources


@njit(cache=True)
def _cast_at_discs(centers, radii, x0, y0, start_dist, max_range, cos, sin, ranges, hits) -> None:
    """Rays from (x0, y0) along (cos, sin) from ``start_dist`` to ``max_range`` against discs: the range
    and the disc of each ray's first hit, as pymunk's ``segment_query_first`` with radius 0 reports it
    (chipmunk's circle point and segment queries, the nearest disc by query fraction, a ray starting inside
    a disc hitting it at once)."""
    for k in range(cos.shape[0]):
        ax, ay = x0 + start_dist * cos[k], y0 + start_dist * sin[k]
        bx, by = x0 + max_range * cos[k], y0 + max_range * sin[k]
        best, best_disc = 1.0, -1
        for i in range(centers.shape[0]):
            dax, day = ax - centers[i, 0], ay - centers[i, 1]
            dbx, dby = bx - centers[i, 0], by - centers[i, 1]
            aa = dax * dax + day * day
            if math.sqrt(aa) - radii[i] <= 0.0:
                alpha = 0.0
            else:
                ab, bb = dax * dbx + day * dby, dbx * dbx + dby * dby
                qa = aa - 2.0 * ab + bb
                qb = ab - aa
                det = qb * qb - qa * (aa - radii[i] * radii[i])
                if det < 0.0:
                    continue
                alpha = (-qb - math.sqrt(det)) / qa
                if not 0.0 <= alpha <= 1.0:
                    continue
            if alpha < best:  # chipmunk keeps the first of equal fractions; a hit at the far end is none
                best, best_disc = alpha, i
        if best_disc >= 0:
            ranges[k] = start_dist + best * (max_range - start_dist)
            hits[k] = best_disc


@njit(cache=True)
def _people(
    ranges, hits, cos, sin, x0, y0, full_circle, gap, min_points, min_width, max_width, person_radius
):
    """Person detections of a scan: runs of consecutive returns closer than ``gap`` (a full circle's last
    run joined to its first when they touch), those of ``min_points`` and a width (first to last return)
    within [min_width, max_width]; each at its centroid pushed one ``person_radius`` away from the sensor
    (the returns lie on the body's near side), its source the agent behind most of its returns when they
    are more than half (else -1).  numpy's arithmetic: sequential sums, as numpy's mean over axis 0."""
    n_rays = ranges.shape[0]
    px, py = x0 + ranges * cos, y0 + ranges * sin
    index = np.flatnonzero(np.isfinite(ranges))
    m = index.shape[0]
    if m == 0:
        return np.empty((0, 2)), np.empty(0, dtype=np.int64)
    starts = [0]
    for j in range(1, m):
        i, h = index[j], index[j - 1]
        if math.hypot(px[i] - px[h], py[i] - py[h]) > gap or i - h > 1:
            starts.append(j)
    starts.append(m)
    runs = [index[starts[r] : starts[r + 1]] for r in range(len(starts) - 1)]
    if full_circle and len(runs) > 1 and index[0] == 0 and index[m - 1] == n_rays - 1:
        first, last = index[0], index[m - 1]
        if math.hypot(px[first] - px[last], py[first] - py[last]) <= gap:
            runs = [np.concatenate((runs[-1], runs[0]))] + runs[1:-1]
    positions = np.empty((len(runs), 2))
    sources = np.empty(len(runs), dtype=np.int64)
    count = 0
    for rays in runs:
        size = rays.shape[0]
        width = math.hypot(px[rays[-1]] - px[rays[0]], py[rays[-1]] - py[rays[0]])
        if size < min_points or not min_width <= width <= max_width:
            continue
        cx, cy = px[rays[0]], py[rays[0]]
        for r in range(1, size):
            cx += px[rays[r]]
            cy += py[rays[r]]
        cx, cy = cx / size, cy / size
        ax, ay = cx - x0, cy - y0
        norm = max(math.hypot(ax, ay), 1e-9)
        positions[count, 0] = cx + ax / norm * person_radius
        positions[count, 1] = cy + ay / norm * person_radius
        votes = np.zeros(hits.max() + 1, dtype=np.int64)
        people = 0
        for r in range(size):
            if hits[rays[r]] > 0:
                votes[hits[rays[r]]] += 1
                people += 1
        sources[count] = np.argmax(votes) - 1 if people * 2 > size else -1
        count += 1
    return positions[:count], sources[:count]


@njit(cache=True)
def lidar_frame(rng, centers, radii, x0, y0, start_dist, cos, sin, params):
    """One :class:`LidarDetector` scan of discs only (its ``params``; see :meth:`LidarDetector.disc_scene`):
    person detections (K, 2) and sources (K,), with the draws of :meth:`LidarDetector.scan` and
    :meth:`LidarDetector.detect` in their order (range noise on the hits, then the classifier's misses)."""
    max_range, range_std, miss_prob, full_circle, gap, min_points, min_width, max_width, person_radius = (
        params
    )
    ranges = np.full(cos.shape[0], np.inf)
    hits = np.full(cos.shape[0], -1, dtype=np.int64)
    _cast_at_discs(centers, radii, x0, y0, start_dist, max_range, cos, sin, ranges, hits)
    if range_std > 0:
        hit = np.flatnonzero(np.isfinite(ranges))
        noise = rng.normal(0.0, range_std, hit.shape[0])
        for j in range(hit.shape[0]):
            ranges[hit[j]] += noise[j]
    positions, sources = _people(
        ranges, hits, cos, sin, x0, y0, full_circle, gap, min_points, min_width, max_width, person_radius
    )
    if positions.shape[0] == 0:
        return positions, sources
    keep = np.flatnonzero(rng.random(positions.shape[0]) >= miss_prob)
    return positions[keep], sources[keep]


@njit(cache=True)
def _near_boxes(boxes, x0, y0, start_dist, max_range, cos, sin, margin) -> np.ndarray:
    """(R,) whether each ray's segment meets one of the boxes (B, 4) [left, bottom, right, top] grown by
    ``margin`` (slab test): a ray that meets none cannot hit the shapes inside them."""
    near = np.zeros(cos.shape[0], dtype=np.bool_)
    for k in range(cos.shape[0]):
        ax, ay = x0 + start_dist * cos[k], y0 + start_dist * sin[k]
        dx, dy = (max_range - start_dist) * cos[k], (max_range - start_dist) * sin[k]
        for b in range(boxes.shape[0]):
            low, high = 0.0, 1.0
            for origin, delta, lo, hi in (
                (ax, dx, boxes[b, 0], boxes[b, 2]),
                (ay, dy, boxes[b, 1], boxes[b, 3]),
            ):
                lo, hi = lo - margin, hi + margin
                if abs(delta) < 1e-300:
                    if origin < lo or origin > hi:
                        low, high = 1.0, 0.0
                    continue
                t0, t1 = (lo - origin) / delta, (hi - origin) / delta
                if t0 > t1:
                    t0, t1 = t1, t0
                low, high = max(low, t0), min(high, t1)
            if low <= high:
                near[k] = True
                break
    return near


def _sample_sector(rng: np.random.Generator, count: int, max_range: float, fov_deg: float) -> np.ndarray:
    """``count`` points uniform over the sensed sector (area-uniform), as offsets for heading 0."""
    half = math.radians(fov_deg) / 2
    radius = max_range * np.sqrt(rng.random(count))
    angle = rng.uniform(-half, half, count)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)


@dataclass(frozen=True)
class ParametricDetector:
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

    def detect(
        self,
        rng: np.random.Generator,
        robot_position: np.ndarray,
        heading: float,
        human_positions: np.ndarray,
        sites: np.ndarray,
        world=None,
    ) -> Detections:
        """One frame of detections.

        :param rng: the perception's generator (all randomness is drawn from it).
        :param robot_position: (2,) sensor position (world frame).
        :param heading: sensor heading (rad).
        :param human_positions: (n, 2) true pedestrian positions.
        :param sites: (S, 2) this episode's persistent clutter sites (from :meth:`start`).
        :param world: unused (the LiDAR needs it); accepted so both detectors share one call.
        """
        humans = np.ascontiguousarray(human_positions, dtype=np.float64).reshape(-1, 2)
        sites = np.ascontiguousarray(sites, dtype=np.float64).reshape(-1, 2)
        x0, y0 = float(robot_position[0]), float(robot_position[1])
        return Detections(*parametric_frame(rng, humans, x0, y0, float(heading), self._params, sites))


@dataclass(frozen=True)
class LidarDetector:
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
        object.__setattr__(self, "_ray_shift", shift)
        object.__setattr__(self, "_ray_offsets", offsets)

    def start(self, rng: np.random.Generator, robot_position: np.ndarray, heading: float) -> np.ndarray:
        """No per-episode state: clutter comes from the map."""
        return np.zeros((0, 2))

    def ray_angles(self, heading: float) -> np.ndarray:
        """World-frame directions of the scan's rays, in scan order."""
        return heading - self._ray_shift + self._ray_offsets

    def scan(
        self, world, rng: np.random.Generator, heading: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast the rays: (ranges (R,), inf where nothing was hit; hit agent index (R,), -1 for obstacles
        and misses; ray angles (R,)). The robot is agent 0 and its own disc is never reported."""
        robot = world.positions[0]
        start_dist = world.radii[0] + _RAY_START_MARGIN
        angles = self.ray_angles(heading)
        cos, sin = np.cos(angles), np.sin(angles)
        ranges = np.full(len(angles), np.inf)
        hits = np.full(len(angles), -1, dtype=np.int64)
        x0, y0 = float(robot[0]), float(robot[1])
        radii = np.asarray(world.radii, dtype=np.float64)
        # every ray against the discs in one kernel (chipmunk's circle queries, what pymunk reports) ...
        _cast_at_discs(world.positions, radii, x0, y0, start_dist, self.max_range, cos, sin, ranges, hits)
        if world.has_obstacles:
            # ... and pymunk's own query, against everything, for the rays that may touch an obstacle's
            # bounding box (grown by a margin far above rounding): the others see the discs only
            space = world.space  # read once: each read moves the bodies to the positions array
            boxes = np.array([[s.bb.left, s.bb.bottom, s.bb.right, s.bb.top] for s in world.obstacle_shapes])
            query = space.segment_query_first
            near = _near_boxes(boxes, x0, y0, start_dist, self.max_range, cos, sin, _BOX_MARGIN)
            for k in np.flatnonzero(near).tolist():
                c, s = float(cos[k]), float(sin[k])
                start = (x0 + start_dist * c, y0 + start_dist * s)
                info = query(start, (x0 + self.max_range * c, y0 + self.max_range * s), 0.0, _SENSOR_FILTER)
                ranges[k], hits[k] = np.inf, -1
                if info is not None:
                    ranges[k] = start_dist + info.alpha * (self.max_range - start_dist)
                    hits[k] = getattr(info.shape, "agent_index", -1)
        hit = np.isfinite(ranges)
        ranges[hit] += rng.normal(0.0, self.range_std, int(hit.sum())) if self.range_std > 0 else 0.0
        return ranges, hits, angles

    def detect(
        self,
        rng: np.random.Generator,
        robot_position: np.ndarray,
        heading: float,
        human_positions: np.ndarray,
        sites: np.ndarray,
        world=None,
    ) -> Detections:
        """One scan's person detections (see :meth:`ParametricDetector.detect` for the arguments); needs
        the pymunk ``world``, whose agent 0 is the robot."""
        if world is None:
            raise ValueError("the LiDAR detector casts rays in the world: pass world=env.unwrapped.world")
        x0, y0 = float(robot_position[0]), float(robot_position[1])
        if not world.has_obstacles:
            return Detections(*lidar_frame(rng, *self.disc_scene(world, heading), self.params))
        ranges, hits, angles = self.scan(world, rng, heading)
        settings = (self.cluster_gap, self.min_points, self.min_width, self.max_width, self.person_radius)
        positions, sources = _people(
            ranges, hits, np.cos(angles), np.sin(angles), x0, y0, self.fov_deg >= 360.0, *settings
        )
        if not len(positions):
            return Detections.empty()
        keep = rng.random(len(positions)) >= self.miss_prob
        return Detections(positions[keep], sources[keep])

    def disc_scene(self, world, heading: float) -> tuple:
        """What :func:`lidar_frame` casts at in a world without obstacles: agent centres (A, 2), radii (A,),
        the robot's position, the rays' start distance, their cosines and sines."""
        angles = self.ray_angles(heading)
        robot = world.positions[0]
        radii = np.asarray(world.radii, dtype=np.float64)
        start = float(radii[0]) + _RAY_START_MARGIN
        return world.positions, radii, float(robot[0]), float(robot[1]), start, np.cos(angles), np.sin(angles)

    @property
    def params(self) -> tuple:
        """The settings as :func:`lidar_frame` reads them."""
        return (
            self.max_range,
            self.range_std,
            self.miss_prob,
            self.fov_deg >= 360.0,
            self.cluster_gap,
            self.min_points,
            self.min_width,
            self.max_width,
            self.person_radius,
        )
