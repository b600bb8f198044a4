"""Person detectors: what a robot's perception reports each step, from the world's true state.

Two models, both seeded and deterministic: all draws come from the numpy generator passed in, through its
public methods, in a fixed number of vectorised calls per frame (see :func:`parametric_draws` and
:func:`lidar_draws`); the kernels only read the arrays drawn.

* :class:`ParametricDetector` -- each pedestrian inside the sensor's range and field of view is detected
  with probability ``1 - miss_prob`` at its true position plus Gaussian noise; false positives come as
  per-frame clutter (a Poisson number, uniform over the sensed sector) and as persistent clutter sites
  (fixed per episode, firing with a probability each frame), the kind a learned detector produces on
  furniture and which, unlike per-frame clutter, survives a tracker's birth rule.
* :class:`LidarDetector` -- a planar laser scanner: rays cast in the world's pymunk space, so pedestrians
  hide each other and walls and pillars, range noise per ray.  The space's static shapes are read once
  per episode (:func:`obstacle_geometry`) and every ray is cast against them and the agents' discs in one
  kernel with chipmunk's own query formulas, so the ranges are those pymunk's ``segment_query_first``
  reports;
  returns are split into clusters at range jumps and every cluster of person-like width is a detection
  (a DR-SPAAM-like classifier reduced to its geometry), so pillar corners and broken-up wall pieces give
  the false positives.

A detection's ``source`` is the index of the pedestrian it came from, or -1 for clutter; it is bookkeeping
for ``info["perception"]`` and never reaches the tracker or the observation.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pymunk
from numba import njit

#: a query posing as a sensor sees agents (category 01) and obstacles (category 10) alike
_SENSOR_FILTER = pymunk.ShapeFilter(categories=0b11, mask=0b11)
#: rays start this far outside the robot's disc so that they never report the robot itself (m)
_RAY_START_MARGIN = 1e-3
#: angular (rad) and distance (m) slack of the culling in :func:`_cast`, far above any rounding
_CULL_MARGIN = 1e-6
_NO_DRAWS = np.zeros(0)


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


@njit(cache=True)
def _box_muller(u1, u2) -> tuple[float, float]:
    """Two independent standard normals from two uniforms in [0, 1) (1 - u1 lies in (0, 1]: no log(0))."""
    radius = math.sqrt(-2.0 * math.log1p(-u1))
    angle = 2.0 * np.pi * u2
    return radius * math.cos(angle), radius * math.sin(angle)


@njit(cache=True)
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


@njit(cache=True)
def _circle_alpha(cx, cy, r, ax, ay, bx, by) -> float:
    """chipmunk's ``CircleSegmentQuery`` of a disc (cx, cy, r) along a -> b: the fraction of the first
    contact, 1.0 for none (a contact at the far end counts as none: the queries keep only fractions
    below the best so far, which starts at 1)."""
    dax, day = ax - cx, ay - cy
    dbx, dby = bx - cx, by - cy
    aa, ab, bb = dax * dax + day * day, dax * dbx + day * dby, dbx * dbx + dby * dby
    qa = aa - 2.0 * ab + bb
    qb = ab - aa
    det = qb * qb - qa * (aa - r * r)
    if det >= 0.0:
        t = (-qb - math.sqrt(det)) / qa
        if 0.0 <= t <= 1.0:
            return t
    return 1.0


@njit(cache=True)
def _closest_distance(px, py, ax, ay, bx, by) -> float:
    """Distance from p to the segment ab, as chipmunk's ``cpClosetPointOnSegment`` and ``cpvdist``."""
    dx, dy = ax - bx, ay - by
    t = (dx * (px - bx) + dy * (py - by)) / (dx * dx + dy * dy)
    t = t if t < 1.0 else 1.0  # cpfclamp01: cpfmax(0, cpfmin(t, 1))
    t = 0.0 if 0.0 > t else t
    ex, ey = px - (bx + dx * t), py - (by + dy * t)
    return math.sqrt(ex * ex + ey * ey)


@njit(cache=True)
def _segment_alpha(seg, ax, ay, bx, by, near) -> float:
    """chipmunk's ``cpShapeSegmentQuery`` of a segment shape ``seg`` = [ax, ay, bx, by, nx, ny, radius]
    (world frame) along the ray a -> b with radius 0: its point query at a (only when ``near``: a start
    known to lie clear of the shape cannot pass it), then its segment query."""
    sax, say, sbx, sby, nx, ny, r = seg[0], seg[1], seg[2], seg[3], seg[4], seg[5], seg[6]
    if near and _closest_distance(ax, ay, sax, say, sbx, sby) - r <= 0.0:
        return 0.0
    d = (sax - ax) * nx + (say - ay) * ny
    fx, fy = (-nx, -ny) if d > 0.0 else (nx, ny)
    ox, oy = fx * r - ax, fy * r - ay
    dx, dy = bx - ax, by - ay
    cross_a = dx * (say + oy) - dy * (sax + ox)
    cross_b = dx * (sby + oy) - dy * (sbx + ox)
    if cross_a * cross_b <= 0.0:
        d_offset = d + (-r if d > 0.0 else r)
        ad = -d_offset
        bd = dx * nx + dy * ny - d_offset
        if ad * bd < 0.0:
            return ad / (ad - bd)
        return 1.0
    if r != 0.0:  # the rounded ends
        return min(_circle_alpha(sax, say, r, ax, ay, bx, by), _circle_alpha(sbx, sby, r, ax, ay, bx, by))
    return 1.0


@njit(cache=True)
def _polygon_alpha(vertices, normals, r, ax, ay, bx, by, near) -> float:
    """chipmunk's ``cpShapeSegmentQuery`` of a convex polygon (vertices and edge normals (V, 2), world
    frame, chipmunk's order: normal i is of the edge ending at vertex i; corner radius ``r``) along a -> b
    with radius 0: its point query at a (only when ``near``, as :func:`_segment_alpha`), then its face and
    bevel queries."""
    count = vertices.shape[0]
    if near:
        outside, min_dist = False, np.inf
        v0x, v0y = vertices[count - 1, 0], vertices[count - 1, 1]
        for i in range(count):
            v1x, v1y = vertices[i, 0], vertices[i, 1]
            outside = outside or normals[i, 0] * (ax - v1x) + normals[i, 1] * (ay - v1y) > 0.0
            dist = _closest_distance(ax, ay, v0x, v0y, v1x, v1y)
            if dist < min_dist:
                min_dist = dist
            v0x, v0y = v1x, v1y
        if (min_dist if outside else -min_dist) - r <= 0.0:
            return 0.0
    alpha = 1.0
    for i in range(count):
        nx, ny = normals[i, 0], normals[i, 1]
        an = ax * nx + ay * ny
        d = an - (vertices[i, 0] * nx + vertices[i, 1] * ny) - r
        if d < 0.0:
            continue
        bn = bx * nx + by * ny
        if -10e-6 < an - bn < 10e-6:  # chipmunk skips faces the ray runs along
            continue
        t = d / (an - bn)
        if t < 0.0 or 1.0 < t:
            continue
        px, py = ax * (1.0 - t) + bx * t, ay * (1.0 - t) + by * t
        dt = nx * py - ny * px
        previous = (i - 1 + count) % count
        dt_min = nx * vertices[previous, 1] - ny * vertices[previous, 0]
        dt_max = nx * vertices[i, 1] - ny * vertices[i, 0]
        if dt_min <= dt <= dt_max:
            alpha = t  # chipmunk keeps the last face that passes
    if r > 0.0:
        for i in range(count):
            alpha = min(alpha, _circle_alpha(vertices[i, 0], vertices[i, 1], r, ax, ay, bx, by))
    return alpha


@njit(cache=True)
def _shadow(dx, dy, reach, n_rays, theta0, step, max_range):
    """Index windows ((low, high) inclusive, three of them) of the rays that may meet a shape within
    ``reach`` of the offset (dx, dy) from the sensor: rays at ``theta0 + k * step`` (k < n_rays) within its
    angular shadow widened by ``_CULL_MARGIN`` (a ray that misses the shape's bounding circle by that much
    cannot be reported hitting it, rounding included), the shadow wrapping past either end of the scan;
    every ray when ``step`` is 0 (no layout known) or the sensor is at the circle."""
    none = (1, 0)
    distance = math.hypot(dx, dy)
    if distance - reach > max_range + _CULL_MARGIN:
        return (none, none, none)
    if step <= 0.0 or distance <= reach + _CULL_MARGIN:
        return ((0, n_rays - 1), none, none)
    half = math.asin(min(1.0, reach / distance)) + _CULL_MARGIN
    phi = (math.atan2(dy, dx) - theta0) % (2 * np.pi)
    windows = []
    for shift in (-2 * np.pi, 0.0, 2 * np.pi):
        low = max(0, math.ceil((phi + shift - half) / step))
        high = min(n_rays - 1, math.floor((phi + shift + half) / step))
        windows.append((low, high))
    return (windows[0], windows[1], windows[2])


@njit(cache=True)
def _cast(centers, radii, obstacles, x0, y0, start_dist, max_range, cos, sin, own, layout):
    """Rays from (x0, y0) along (cos, sin), from ``start_dist`` to ``max_range``: each ray's range (inf
    where nothing was hit) and agent hit (-1 for obstacles and misses), as pymunk's ``segment_query_first``
    with radius 0 reports them: the static shapes first (segments (M, 7) as :func:`_segment_alpha` reads
    them; polygons as rows [first vertex, end, radius, bounding centre x, y, bounding radius] of
    ``polygons`` into ``vertices`` and ``normals``; ``obstacles`` holds the four arrays of
    :class:`ObstacleGeometry`), then the discs, each kept only when strictly nearer
    than the best so far (a ray starting inside a shape hits it at once).  Agent ``own`` (the sensor's
    body, which rays start outside of and leave) is skipped.

    :param layout: (theta0, step): ray k points at ``theta0 + k * step`` (to within rounding), so that
        only the rays in a shape's angular shadow are cast at it; step 0 casts every ray at every shape.
    """
    n_rays = cos.shape[0]
    theta0, step = layout
    segments, vertices, normals, polygons = obstacles
    best = np.ones(n_rays)
    hits = np.full(n_rays, -2, dtype=np.int64)
    for m in range(segments.shape[0]):
        seg = segments[m]
        # a start point can touch the segment only if the sensor is within start_dist of its thickness
        near = _closest_distance(x0, y0, seg[0], seg[1], seg[2], seg[3]) - seg[6] <= start_dist + _CULL_MARGIN
        for k in range(n_rays):
            ax, ay = x0 + start_dist * cos[k], y0 + start_dist * sin[k]
            alpha = _segment_alpha(seg, ax, ay, x0 + max_range * cos[k], y0 + max_range * sin[k], near)
            if alpha < best[k]:
                best[k], hits[k] = alpha, -1
    for m in range(polygons.shape[0]):
        first, end, r = int(polygons[m, 0]), int(polygons[m, 1]), polygons[m, 2]
        dx, dy, reach = polygons[m, 3] - x0, polygons[m, 4] - y0, polygons[m, 5]
        near = math.hypot(dx, dy) <= reach + start_dist + _CULL_MARGIN
        corners, edges = vertices[first:end], normals[first:end]
        for low, high in _shadow(dx, dy, reach, n_rays, theta0, step, max_range):
            for k in range(low, high + 1):
                ax, ay = x0 + start_dist * cos[k], y0 + start_dist * sin[k]
                bx, by = x0 + max_range * cos[k], y0 + max_range * sin[k]
                alpha = _polygon_alpha(corners, edges, r, ax, ay, bx, by, near)
                if alpha < best[k]:
                    best[k], hits[k] = alpha, -1
    for i in range(centers.shape[0]):
        if i == own:
            continue
        cx, cy, r = centers[i, 0], centers[i, 1], radii[i]
        for low, high in _shadow(cx - x0, cy - y0, r, n_rays, theta0, step, max_range):
            for k in range(low, high + 1):
                ax, ay = x0 + start_dist * cos[k], y0 + start_dist * sin[k]
                dax, day = ax - cx, ay - cy
                if math.sqrt(dax * dax + day * day) - r <= 0.0:
                    alpha = 0.0
                else:
                    alpha = _circle_alpha(cx, cy, r, ax, ay, x0 + max_range * cos[k], y0 + max_range * sin[k])
                if alpha < best[k]:
                    best[k], hits[k] = alpha, i
    ranges = np.full(n_rays, np.inf)
    for k in range(n_rays):
        if hits[k] > -2:
            ranges[k] = start_dist + best[k] * (max_range - start_dist)
        else:
            hits[k] = -1
    return ranges, hits


@njit(cache=True)
def _directions(unit, heading):
    """(cos, sin) of the rays: the scan's unit vectors relative to the heading (2, R), turned to it."""
    ch, sh = math.cos(heading), math.sin(heading)
    cos, sin = np.empty(unit.shape[1]), np.empty(unit.shape[1])
    for k in range(unit.shape[1]):
        cos[k] = ch * unit[0, k] - sh * unit[1, k]
        sin[k] = sh * unit[0, k] + ch * unit[1, k]
    return cos, sin


class ObstacleGeometry(NamedTuple):
    """A world's static shapes in world coordinates, as chipmunk caches them, for :func:`_cast`."""

    segments: np.ndarray  # (M, 7) [ax, ay, bx, by, nx, ny, radius]
    vertices: np.ndarray  # (V, 2) every polygon's vertices in chipmunk's (convex hull) order
    normals: np.ndarray  # (V, 2) normal of the edge ending at each vertex
    polygons: np.ndarray  # (P, 6) [first vertex, end, radius, bounding circle's centre x, y, radius]


NO_OBSTACLES = ObstacleGeometry(np.zeros((0, 7)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 6)))


def obstacle_geometry(shapes) -> ObstacleGeometry:
    """The static ``shapes`` (pymunk ``Segment`` and ``Poly``) as chipmunk holds them for its queries: the
    shapes' own vertices and normals put through their body's transform with chipmunk's arithmetic
    (``cpTransformPoint`` / ``cpTransformVect``); a polygon's normals are computed from its vertices as
    chipmunk's ``SetVerts`` does.  Read once per episode: static shapes do not move.

    :raises TypeError: for a shape that is neither (a circle obstacle would need the disc path).
    """
    segments, vertices, normals, polygons = [], [], [], []
    for shape in shapes:
        body = shape.body
        if body.body_type != pymunk.Body.STATIC:
            raise TypeError("obstacle shapes must be attached to a static body")
        rx, ry = body.rotation_vector
        tx, ty = body.position

        def point(v, rx=rx, ry=ry, tx=tx, ty=ty):
            return rx * v[0] + -ry * v[1] + tx, ry * v[0] + rx * v[1] + ty

        def vect(v, rx=rx, ry=ry):
            return rx * v[0] + -ry * v[1], ry * v[0] + rx * v[1]

        if isinstance(shape, pymunk.Segment):
            segments.append([*point(shape.a), *point(shape.b), *vect(shape.normal), shape.radius])
        elif isinstance(shape, pymunk.Poly):
            local = [tuple(v) for v in shape.get_vertices()]
            first = len(vertices)
            for i, (bx, by) in enumerate(local):
                ax, ay = local[i - 1]
                ex, ey = by - ay, -(bx - ax)  # cpvrperp(b - a)
                scale = 1.0 / (math.sqrt(ex * ex + ey * ey) + sys.float_info.min)  # cpvnormalize
                vertices.append(point((bx, by)))
                normals.append(vect((ex * scale, ey * scale)))
            corners = np.array(vertices[first:])
            centre = corners.mean(axis=0)
            # the corners' farthest, the rounding and a margin: every point of the shape is inside
            reach = float(np.hypot(*(corners - centre).T).max()) + shape.radius + _CULL_MARGIN
            polygons.append([first, len(vertices), shape.radius, *centre, reach])
        else:
            raise TypeError(f"cannot cast rays at a static {type(shape).__name__}: Segment or Poly only")
    return ObstacleGeometry(
        np.array(segments, dtype=np.float64).reshape(-1, 7),
        np.array(vertices, dtype=np.float64).reshape(-1, 2),
        np.array(normals, dtype=np.float64).reshape(-1, 2),
        np.array(polygons, dtype=np.float64).reshape(-1, 6),
    )


@njit(cache=True)
def _people(
    ranges, hits, cos, sin, x0, y0, full_circle, gap, min_points, min_width, max_width, person_radius
):
    """Person detections of a scan: runs of consecutive returns closer than ``gap`` (a full circle's last
    run joined to its first when they touch), those of ``min_points`` and a width (first to last return)
    within [min_width, max_width]; each at its centroid pushed one ``person_radius`` away from the sensor
    (the returns lie on the body's near side), its source the agent behind most of its returns when they
    are more than half (else -1; the lowest agent index among equals).  Centroids are sequential sums in
    scan order."""
    n_rays = ranges.shape[0]
    index = np.empty(n_rays, dtype=np.int64)
    px, py = np.empty(n_rays), np.empty(n_rays)
    m = 0
    for k in range(n_rays):
        if math.isfinite(ranges[k]):
            index[m], px[m], py[m] = k, x0 + ranges[k] * cos[k], y0 + ranges[k] * sin[k]
            m += 1
    # runs as [start, end) of the returns
    bounds = np.empty(m + 1, dtype=np.int64)
    n_runs = 0
    for j in range(m):
        if j == 0 or index[j] - index[j - 1] > 1 or math.hypot(px[j] - px[j - 1], py[j] - py[j - 1]) > gap:
            bounds[n_runs] = j
            n_runs += 1
    bounds[n_runs] = m
    # clusters as up to two pieces of returns: (lo1, hi1, lo2, hi2); a joined run is the last then the first
    clusters = np.empty((max(n_runs, 1), 4), dtype=np.int64)
    count = 0
    first_run = 0
    last_run = n_runs
    if (
        full_circle
        and n_runs > 1
        and index[0] == 0
        and index[m - 1] == n_rays - 1
        and math.hypot(px[0] - px[m - 1], py[0] - py[m - 1]) <= gap
    ):
        clusters[0] = (bounds[n_runs - 1], m, 0, bounds[1])
        count, first_run, last_run = 1, 1, n_runs - 1
    for run in range(first_run, last_run):
        clusters[count] = (bounds[run], bounds[run + 1], 0, 0)
        count += 1
    n_agents = 1
    for k in range(n_rays):
        n_agents = max(n_agents, hits[k] + 1)
    votes = np.zeros(n_agents, dtype=np.int64)
    positions = np.empty((count, 2))
    sources = np.empty(count, dtype=np.int64)
    found = 0
    for c in range(count):
        lo1, hi1, lo2, hi2 = clusters[c, 0], clusters[c, 1], clusters[c, 2], clusters[c, 3]
        size = hi1 - lo1 + hi2 - lo2
        last = hi2 - 1 if hi2 > lo2 else hi1 - 1
        width = math.hypot(px[last] - px[lo1], py[last] - py[lo1])
        if size < min_points or not min_width <= width <= max_width:
            continue
        cx, cy = px[lo1], py[lo1]
        for j in range(lo1 + 1, hi1):
            cx += px[j]
            cy += py[j]
        for j in range(lo2, hi2):
            cx += px[j]
            cy += py[j]
        cx, cy = cx / size, cy / size
        ax, ay = cx - x0, cy - y0
        norm = max(math.hypot(ax, ay), 1e-9)
        positions[found, 0] = cx + ax / norm * person_radius
        positions[found, 1] = cy + ay / norm * person_radius
        people, best, best_agent = 0, 0, -1
        for piece in range(2):
            lo, hi = (lo1, hi1) if piece == 0 else (lo2, hi2)
            for j in range(lo, hi):
                agent = hits[index[j]]
                if agent > 0:
                    votes[agent] += 1
                    people += 1
                    if votes[agent] > best or (votes[agent] == best and agent < best_agent):
                        best, best_agent = votes[agent], agent
        for piece in range(2):
            lo, hi = (lo1, hi1) if piece == 0 else (lo2, hi2)
            for j in range(lo, hi):
                votes[hits[index[j]] if hits[index[j]] > 0 else 0] = 0
        sources[found] = best_agent - 1 if people * 2 > size else -1
        found += 1
    return positions[:found], sources[:found]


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


@njit(cache=True)
def _scan(
    centers,
    radii,
    segments,
    vertices,
    normals,
    polygons,
    x0,
    y0,
    start_dist,
    heading,
    unit,
    first,
    step,
    max_range,
):
    """The noiseless scan of :meth:`LidarDetector.scene`'s arguments: ranges, hits, the rays' cos, sin."""
    cos, sin = _directions(unit, heading)
    layout = (heading + first, step)
    obstacles = (segments, vertices, normals, polygons)
    ranges, hits = _cast(centers, radii, obstacles, x0, y0, start_dist, max_range, cos, sin, 0, layout)
    return ranges, hits, cos, sin


@njit(cache=True)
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


@njit(cache=True)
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
    ranges, hits, cos, sin = _scan(*scene, max_range)
    if range_std > 0:
        _add_noise(ranges, noise, range_std)
    positions, sources = _people(
        ranges, hits, cos, sin, x0, y0, full_circle, gap, min_points, min_width, max_width, person_radius
    )
    if miss_prob > 0:
        keep = np.flatnonzero(uniform[: positions.shape[0]] >= miss_prob)
        return positions[keep], sources[keep]
    return positions, sources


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
        draws = parametric_draws(rng, len(humans), len(sites), self._params)
        return Detections(*parametric_frame(humans, x0, y0, float(heading), self._params, sites, draws))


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

    def start(self, rng: np.random.Generator, robot_position: np.ndarray, heading: float) -> np.ndarray:
        """No per-episode state: clutter comes from the map."""
        return np.zeros((0, 2))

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
        ranges, hits, _, _ = _scan(*self.scene(world, heading), self.max_range)
        noise, _ = self.draws(rng)
        if self.range_std > 0:
            _add_noise(ranges, noise, self.range_std)
        return ranges, hits, self.ray_angles(heading)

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
        return Detections(*lidar_frame(*self.scene(world, heading), self.params, *self.draws(rng)))

    @property
    def params(self) -> np.ndarray:
        """The settings as :func:`lidar_frame` reads them (read-only)."""
        return self._params
