"""RVO2's obstacle vertex ring and kd-tree (``RVOSimulator::addObstacle``, ``KdTree::buildObstacleTree``),
compiled.

The tree splits every edge that straddles a chosen edge's supporting line with a new convex vertex, so the
arrays grow while it is built: they are allocated with room to spare, and a build that would need more tells
the caller, who retries with more room.
"""

from __future__ import annotations

import math

import numpy as np

from crowdsim.orca.geometry import RVO_EPSILON, kernel, left_of

#: a build's answer when its arrays were too small
NEED_ROOM = -2


@kernel
def vertex_ring(points: np.ndarray, sizes: np.ndarray, capacity: int):
    """RVO2's vertex ring of the polygons ``points`` (all vertices, polygon after polygon; ``sizes`` vertices
    each): vertices, next / previous vertex, unit edge directions and convexity, with room for ``capacity``
    vertices in all."""
    pts = np.empty((capacity, 2))
    nxt = np.empty(capacity, np.int64)
    prv = np.empty(capacity, np.int64)
    dirs = np.empty((capacity, 2))
    convex = np.empty(capacity, np.bool_)
    base = 0
    for k in sizes:
        for i in range(k):
            a, b, c = base + (i - 1) % k, base + i, base + (i + 1) % k
            pts[b, 0], pts[b, 1] = points[b, 0], points[b, 1]
            nxt[b], prv[b] = c, a
            dx, dy = points[c, 0] - points[b, 0], points[c, 1] - points[b, 1]
            norm = math.hypot(dx, dy)
            dirs[b, 0], dirs[b, 1] = dx / norm, dy / norm
            convex[b] = k == 2 or (
                left_of(points[a, 0], points[a, 1], points[b, 0], points[b, 1], points[c, 0], points[c, 1])
                >= 0.0
            )
        base += k
    return pts, nxt, prv, dirs, convex


@kernel
def _best_split(ids: np.ndarray, pts: np.ndarray, nxt: np.ndarray) -> int:
    """RVO2's choice of splitting edge among the edges ``ids``: the first minimising (max, min) of the numbers
    of edges left and right of its supporting line (an edge straddling it counts on both sides)."""
    best, best_max, best_min = 0, -1, -1
    for k in range(ids.shape[0]):
        i = ids[k]
        ax, ay, bx, by = pts[i, 0], pts[i, 1], pts[nxt[i], 0], pts[nxt[i], 1]
        n_left = n_right = 0
        for m in range(ids.shape[0]):
            if m == k:
                continue
            j = ids[m]
            j1 = left_of(ax, ay, bx, by, pts[j, 0], pts[j, 1])
            j2 = left_of(ax, ay, bx, by, pts[nxt[j], 0], pts[nxt[j], 1])
            if j1 >= -RVO_EPSILON and j2 >= -RVO_EPSILON:
                n_left += 1
            elif j1 <= RVO_EPSILON and j2 <= RVO_EPSILON:
                n_right += 1
            else:
                n_left += 1
                n_right += 1
        most, least = max(n_left, n_right), min(n_left, n_right)
        if best_max < 0 or most < best_max or (most == best_max and least < best_min):
            best, best_max, best_min = k, most, least
    return best


@kernel
def _split_edge(
    j: int, dix: float, diy: float, i1x: float, i1y: float, count: int, pts, nxt, prv, dirs, convex
):
    """Split edge j at the supporting line (point i1, direction di) with the new convex vertex ``count``."""
    j2 = nxt[j]
    j1x, j1y, j2x, j2y = pts[j, 0], pts[j, 1], pts[j2, 0], pts[j2, 1]
    t = (dix * (j1y - i1y) - diy * (j1x - i1x)) / (dix * (j1y - j2y) - diy * (j1x - j2x))
    pts[count, 0], pts[count, 1] = j1x + t * (j2x - j1x), j1y + t * (j2y - j1y)
    nxt[count], prv[count] = j2, j
    dirs[count, 0], dirs[count, 1] = dirs[j, 0], dirs[j, 1]
    convex[count] = True
    nxt[j] = count
    prv[j2] = count


@kernel
def build_tree(n: int, pts, nxt, prv, dirs, convex, left, right, pool_size: int) -> tuple[int, int]:
    """``KdTree::buildObstacleTreeRecursive`` over the first ``n`` vertices' edges, depth first with the left
    subtree before the right one (so split vertices get RVO2's ids); fills ``left`` / ``right`` and returns
    ``(root, vertex count)``, or ``(NEED_ROOM, 0)`` when the arrays or the ``pool_size`` work list ran out."""
    capacity = pts.shape[0]
    pool = np.empty(pool_size, np.int64)  # the id lists of the nodes still to build, appended
    stack = np.empty((pool_size, 4), np.int64)  # (list start, list length, parent, is right child)
    for k in range(n):
        pool[k] = k
    left[:n] = -1
    right[:n] = -1
    used, count, top, root = n, n, 1, -1
    stack[0, 0], stack[0, 1], stack[0, 2], stack[0, 3] = 0, n, -1, 0
    while top > 0:
        top -= 1
        start, length, parent, is_right = stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3]
        if length == 0:
            continue
        ids = pool[start : start + length]
        i1 = ids[_best_split(ids, pts, nxt)]
        if parent < 0:
            root = i1
        elif is_right:
            right[parent] = i1
        else:
            left[parent] = i1
        if used + 2 * length > pool_size or count + length > capacity or top + 2 > pool_size:
            return NEED_ROOM, 0
        i1x, i1y, i2x, i2y = pts[i1, 0], pts[i1, 1], pts[nxt[i1], 0], pts[nxt[i1], 1]
        lefts, rights = pool[used : used + length], pool[used + length : used + 2 * length]
        n_l = n_r = 0
        for j in ids:
            if j == i1:
                continue
            l1 = left_of(i1x, i1y, i2x, i2y, pts[j, 0], pts[j, 1])
            l2 = left_of(i1x, i1y, i2x, i2y, pts[nxt[j], 0], pts[nxt[j], 1])
            if l1 >= -RVO_EPSILON and l2 >= -RVO_EPSILON:
                lefts[n_l] = j
                n_l += 1
            elif l1 <= RVO_EPSILON and l2 <= RVO_EPSILON:
                rights[n_r] = j
                n_r += 1
            else:
                _split_edge(j, i2x - i1x, i2y - i1y, i1x, i1y, count, pts, nxt, prv, dirs, convex)
                left[count], right[count] = -1, -1
                if l1 > 0.0:
                    lefts[n_l], rights[n_r] = j, count
                else:
                    rights[n_r], lefts[n_l] = j, count
                n_l += 1
                n_r += 1
                count += 1
        # the right list is built after the left one: pushed first
        stack[top, 0], stack[top, 1], stack[top, 2], stack[top, 3] = used + length, n_r, i1, 1
        stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2], stack[top + 1, 3] = used, n_l, i1, 0
        top += 2
        used += 2 * length
    return root, count


@kernel
def ring_and_tree(points: np.ndarray, sizes: np.ndarray):
    """RVO2's obstacle arrays of the polygons ``points`` (``sizes`` vertices each, polygon after polygon):
    :func:`vertex_ring` and :func:`build_tree`, retried with more room until the split vertices fit.
    Returns ``(vertices, next, prev, unit_dirs, is_convex, tree_left, tree_right, root)`` trimmed to the
    vertex count, split vertices included (``root`` -1 for no vertices)."""
    n = points.shape[0]
    capacity, pool = 2 * n + 8, 4 * n + 8
    while True:  # rare maps need more than the first guess
        pts, nxt, prv, dirs, convex = vertex_ring(points, sizes, capacity)
        left, right = np.empty(capacity, np.int64), np.empty(capacity, np.int64)
        root, v = build_tree(n, pts, nxt, prv, dirs, convex, left, right, pool)
        if root != NEED_ROOM:
            return pts[:v], nxt[:v], prv[:v], dirs[:v], convex[:v], left[:v], right[:v], root
        capacity, pool = 2 * capacity, 2 * pool
