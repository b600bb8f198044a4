"""Rays cast as pymunk casts them: a world's static shapes read once per episode
(:func:`obstacle_geometry`), then every ray cast against them and the agents' discs in one kernel
(:func:`_cast`) with chipmunk's own query formulas, so that the ranges are those pymunk's
``segment_query_first`` reports.
"""

from __future__ import annotations

import math
import sys
from typing import NamedTuple

import numpy as np
import pymunk

from crowdsim.compiled import compiled

#: a query posing as a sensor sees agents (category 01) and obstacles (category 10) alike
_SENSOR_FILTER = pymunk.ShapeFilter(categories=0b11, mask=0b11)
#: angular (rad) and distance (m) slack of the culling in :func:`_cast`, far above any rounding
_CULL_MARGIN = 1e-6


@compiled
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


@compiled
def _closest_distance(px, py, ax, ay, bx, by) -> float:
    """Distance from p to the segment ab, as chipmunk's ``cpClosetPointOnSegment`` and ``cpvdist``."""
    dx, dy = ax - bx, ay - by
    t = (dx * (px - bx) + dy * (py - by)) / (dx * dx + dy * dy)
    t = t if t < 1.0 else 1.0  # cpfclamp01: cpfmax(0, cpfmin(t, 1))
    t = 0.0 if 0.0 > t else t
    ex, ey = px - (bx + dx * t), py - (by + dy * t)
    return math.sqrt(ex * ex + ey * ey)


@compiled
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


@compiled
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


@compiled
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


@compiled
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


@compiled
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
