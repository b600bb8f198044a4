"""Whether a disc, or the path of one, comes within reach of a static obstacle: the compiled pre-check that
lets a :class:`~crowdsim.world.World` leave pymunk out of steps where nothing can touch.

pymunk (chipmunk) decides contacts and the robot's swept collision, and the environment keeps it as the
authority on both. It only has something to decide when a disc comes close to an obstacle. These kernels
compute plain Euclidean distances from discs (or a disc's straight path) to the obstacles' outlines -- a
segment wall as it is, a polygon as its convex hull (which contains it, and is the shape ``pymunk.Poly``
holds) -- and answer "maybe" within :data:`PROXIMITY_MARGIN` of touching, far above any rounding and above
pymunk's collision slop. Only then does the world ask pymunk, so its answers are pymunk's; a disc farther
than that from every obstacle can neither touch one nor start a contact.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from crowdsim.compiled import compiled
from crowdsim.orca.geometry import left_of

#: distance (m) beyond touching at which pymunk is still asked: twice pymunk's collision slop as the
#: world sets it (1e-3 m), so that no contact pymunk could report is skipped. Read at every step: ``math.inf``
#: hands every world to pymunk on every step (the reference the tests and ``bench_env.py`` compare with)
PROXIMITY_MARGIN = 2e-3


class ObstacleOutlines(NamedTuple):
    """Static obstacles as the kernels read them."""

    edges: np.ndarray  # (E, 2, 2) every outline edge (a wall segment, or a hull side)
    vertices: np.ndarray  # (V, 2) the hulls' vertices, counter-clockwise, one hull after another
    offsets: np.ndarray  # (P + 1,) hull p is vertices[offsets[p] : offsets[p + 1]]


def obstacle_outlines(polygons: list[np.ndarray]) -> ObstacleOutlines:
    """The outlines of ``polygons`` (K, 2); K == 2 is a wall segment, K >= 3 a polygon (its convex hull)."""
    key = tuple((np.asarray(p, dtype=np.float64).tobytes(), len(p)) for p in polygons)
    return _outlines(key)


@functools.lru_cache(maxsize=64)
def _outlines(key: tuple) -> ObstacleOutlines:
    # scenarios reuse one map for every episode: computed once per map
    from scipy.spatial import ConvexHull  # here: importing crowdsim need not load scipy.spatial

    edges, vertices, offsets = [], [], [0]
    for data, count in key:
        polygon = np.frombuffer(data, dtype=np.float64).reshape(count, 2)
        if count == 2:
            edges.append(polygon.copy())
            continue
        hull = polygon[ConvexHull(polygon).vertices]  # counter-clockwise in 2-D
        vertices.extend(hull)
        offsets.append(len(vertices))
        edges.extend(np.stack([hull[k], hull[(k + 1) % len(hull)]]) for k in range(len(hull)))
    return ObstacleOutlines(
        np.asarray(edges, dtype=np.float64).reshape(-1, 2, 2),
        np.asarray(vertices, dtype=np.float64).reshape(-1, 2),
        np.asarray(offsets, dtype=np.int64),
    )


@compiled(inline="always")
def _point_segment_sq(px, py, ax, ay, bx, by) -> float:
    """Squared distance from point p to segment a-b."""
    dx, dy = bx - ax, by - ay
    length_sq = dx * dx + dy * dy
    t = 0.0
    if length_sq > 0.0:
        t = min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / length_sq))
    ex, ey = px - (ax + t * dx), py - (ay + t * dy)
    return ex * ex + ey * ey


@compiled(inline="always")
def _segments_sq(ax, ay, bx, by, cx, cy, dx, dy) -> float:
    """Squared distance between segments a-b and c-d (0 where they cross)."""
    s1, s2 = left_of(ax, ay, bx, by, cx, cy), left_of(ax, ay, bx, by, dx, dy)
    s3, s4 = left_of(cx, cy, dx, dy, ax, ay), left_of(cx, cy, dx, dy, bx, by)
    if ((s1 > 0.0 and s2 < 0.0) or (s1 < 0.0 and s2 > 0.0)) and (
        (s3 > 0.0 and s4 < 0.0) or (s3 < 0.0 and s4 > 0.0)
    ):
        return 0.0
    return min(
        min(_point_segment_sq(ax, ay, cx, cy, dx, dy), _point_segment_sq(bx, by, cx, cy, dx, dy)),
        min(_point_segment_sq(cx, cy, ax, ay, bx, by), _point_segment_sq(dx, dy, ax, ay, bx, by)),
    )


@compiled(inline="always")
def _inside_a_hull(px, py, vertices, offsets) -> bool:
    for p in range(offsets.shape[0] - 1):
        lo, hi = offsets[p], offsets[p + 1]
        inside = True
        for k in range(lo, hi):
            n = k + 1 if k + 1 < hi else lo
            if left_of(vertices[k, 0], vertices[k, 1], vertices[n, 0], vertices[n, 1], px, py) < 0.0:
                inside = False
                break
        if inside:
            return True
    return False


@compiled
def discs_near(positions, radii, edges, vertices, offsets, margin) -> bool:
    """Whether any disc (positions (N, 2), radii (N,)) is within ``margin`` of touching an outline."""
    for i in range(positions.shape[0]):
        px, py = positions[i, 0], positions[i, 1]
        reach = radii[i] + margin
        for e in range(edges.shape[0]):
            gap_sq = _point_segment_sq(px, py, edges[e, 0, 0], edges[e, 0, 1], edges[e, 1, 0], edges[e, 1, 1])
            if gap_sq <= reach * reach:
                return True
        if _inside_a_hull(px, py, vertices, offsets):
            return True
    return False


@compiled
def path_near(sx, sy, ex, ey, radius, edges, vertices, offsets, margin) -> bool:
    """Whether a disc of ``radius`` moving straight from s to e comes within ``margin`` of an outline."""
    reach = radius + margin
    for k in range(edges.shape[0]):
        gap_sq = _segments_sq(sx, sy, ex, ey, edges[k, 0, 0], edges[k, 0, 1], edges[k, 1, 0], edges[k, 1, 1])
        if gap_sq <= reach * reach:
            return True
    return _inside_a_hull(sx, sy, vertices, offsets) or _inside_a_hull(ex, ey, vertices, offsets)


@compiled
def rows_near(positions, radii, rows, edges, vertices, offsets, margin):
    """:func:`discs_near` of each batch row b with ``rows[b]`` (positions (B, N, 2), radii (B, N)); (B,) bool."""
    near = np.zeros(positions.shape[0], dtype=np.bool_)
    for b in range(positions.shape[0]):
        if rows[b]:
            near[b] = discs_near(positions[b], radii[b], edges, vertices, offsets, margin)
    return near


@compiled
def paths_near(starts, displacements, radii, rows, edges, vertices, offsets, margin):
    """:func:`path_near` of each batch row b with ``rows[b]``: its disc (starts (B, 2), radii (B,)) moved by
    ``displacements[b]``; (B,) bool."""
    near = np.zeros(starts.shape[0], dtype=np.bool_)
    for b in range(starts.shape[0]):
        if rows[b]:
            sx, sy = starts[b, 0], starts[b, 1]
            ex, ey = sx + displacements[b, 0], sy + displacements[b, 1]
            near[b] = path_near(sx, sy, ex, ey, radii[b], edges, vertices, offsets, margin)
    return near
