"""Neighbour queries (RVO2's ``KdTree::computeAgentNeighbors`` / ``computeObstacleNeighbors``).

Both keep RVO2's order: nearest first, ties in insertion order (agents by index; obstacle edges in the
in-order traversal of the obstacle tree from the agent's side: near subtree, node, far subtree).
"""

from __future__ import annotations

import numpy as np

from crowdsim.orca.geometry import kernel, left_of

__all__ = ["agent_neighbors", "obstacle_neighbors"]


@kernel(inline="always")
def _insert(ids: np.ndarray, keys: np.ndarray, count: int, capacity: int, item: int, key: float) -> int:
    """Insert ``item`` into the sorted ``keys``/``ids`` (stable: after equal keys), keeping at most
    ``capacity`` entries; returns the new count."""
    if count == capacity:
        if not key < keys[count - 1]:
            return count
        k = count - 1
    else:
        k = count
        count += 1
    while k > 0 and key < keys[k - 1]:
        keys[k] = keys[k - 1]
        ids[k] = ids[k - 1]
        k -= 1
    keys[k] = key
    ids[k] = item
    return count


@kernel
def agent_neighbors(
    pos: np.ndarray, seen: np.ndarray, me: int, range_sq: float, ids: np.ndarray, dist: np.ndarray
) -> int:
    """The agents of one environment (``pos`` (N, 2), ``seen`` (N,)) strictly closer to agent ``me`` than
    ``sqrt(range_sq)``, nearest first, at most ``len(ids)``; returns their number."""
    capacity = ids.shape[0]
    if capacity == 0:
        return 0
    px, py = pos[me, 0], pos[me, 1]
    count = 0
    for j in range(pos.shape[0]):
        if j == me or not seen[j]:
            continue
        dx, dy = pos[j, 0] - px, pos[j, 1] - py
        d_sq = dx * dx + dy * dy
        if d_sq < range_sq:
            count = _insert(ids, dist, count, capacity, j, d_sq)
    return count


@kernel
def obstacle_neighbors(
    verts: np.ndarray,
    nxt: np.ndarray,
    tree_left: np.ndarray,
    tree_right: np.ndarray,
    root: int,
    px: float,
    py: float,
    range_sq: float,
    ids: np.ndarray,
    dist: np.ndarray,
    stack: np.ndarray,
) -> int:
    """The obstacle edges (start vertex ids) that the agent at (px, py) is strictly right of, with
    point-to-segment distance squared below ``range_sq``, nearest first; returns their number.

    ``ids``, ``dist`` and ``stack`` are scratch buffers of one entry per obstacle vertex."""
    capacity = ids.shape[0]
    count = 0
    top = 0
    node = root
    while top > 0 or node >= 0:
        while node >= 0:  # walk down the near sides, remembering the path
            stack[top] = node
            top += 1
            node = tree_left[node] if _side(verts, nxt, node, px, py) >= 0.0 else tree_right[node]
        top -= 1
        node = stack[top]
        side = _side(verts, nxt, node, px, py)
        if side < 0.0:
            a, b = node, nxt[node]
            ax, ay, bx, by = verts[a, 0], verts[a, 1], verts[b, 0], verts[b, 1]
            ex, ey = bx - ax, by - ay
            rr = ((px - ax) * ex + (py - ay) * ey) / (ex * ex + ey * ey)
            if rr < 0.0:
                qx, qy = ax, ay
            elif rr > 1.0:
                qx, qy = bx, by
            else:
                qx, qy = ax + rr * ex, ay + rr * ey
            d_sq = (px - qx) * (px - qx) + (py - qy) * (py - qy)
            if d_sq < range_sq:
                count = _insert(ids, dist, count, capacity, node, d_sq)
        node = tree_right[node] if side >= 0.0 else tree_left[node]  # then the far side
    return count


@kernel(inline="always")
def _side(verts: np.ndarray, nxt: np.ndarray, v: int, px: float, py: float) -> float:
    """``leftOf`` of the agent with respect to edge v's supporting line."""
    w = nxt[v]
    return left_of(verts[v, 0], verts[v, 1], verts[w, 0], verts[w, 1], px, py)
