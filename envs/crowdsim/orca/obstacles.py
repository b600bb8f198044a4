"""Static obstacles in RVO2's representation: the vertex ring and the obstacle kd-tree."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from crowdsim.orca.geometry import RVO_EPSILON, left_of

__all__ = ["Obstacles"]

FloatArray = NDArray[np.float64]


class Obstacles:
    """Static polygonal obstacles in RVO2's representation, shared by all environments of a batch.

    :param polygons: iterable of ``(K, 2)`` vertex arrays. Vertices in **counter-clockwise** order give a
        solid polygon (agents outside it avoid it); clockwise order gives a bounding "negative" polygon
        (agents inside stay inside). ``K == 2`` is a segment, an obstacle on both of its sides (RVO2 stores it
        as two opposite edges).

    The constructor builds RVO2's vertex ring (next / previous vertex, unit edge directions, convexity) and
    then RVO2's obstacle kd-tree (``KdTree::buildObstacleTreeRecursive``), which splits edges that straddle a
    chosen edge's supporting line by inserting a convex split vertex. The split vertices matter for the
    result: a split piece is a separate obstacle neighbour with its own legs and cut-off, so they are
    replicated (same recursion, same choices, same order of vertex ids as ``RVOSimulator::processObstacles``).

    ``edges`` and ``len()`` describe the input geometry (one edge per segment, K edges per polygon, no split
    pieces): use them for rendering and observations. RVO2's arrays, split vertices included, are
    ``vertices``, ``next_vertex``, ``prev_vertex``, ``unit_dirs`` and ``is_convex`` (vertex i starts the edge
    i -> next_vertex[i]); the tree is ``tree_root``, ``tree_left`` and ``tree_right`` (vertex ids, -1 for
    none). Building costs O(V^2) per tree level (V vertices): fine for walls and pillars, slow for polygons
    with thousands of vertices.
    """

    def __init__(self, polygons: Iterable[ArrayLike]) -> None:
        polys = [_checked_polygon(k, poly) for k, poly in enumerate(polygons)]
        self._polygons: tuple[FloatArray, ...] = tuple(polys)

        # RVO2 vertex ring (RVOSimulator::addObstacle); Python lists because the tree build appends.
        self._pts: list[tuple[float, float]] = []
        self._next: list[int] = []
        self._prev: list[int] = []
        self._dirs: list[tuple[float, float]] = []
        self._convex: list[bool] = []
        for arr in polys:
            base, k = len(self._pts), arr.shape[0]
            for i in range(k):
                a, b, c = arr[i - 1], arr[i], arr[(i + 1) % k]
                self._pts.append((float(b[0]), float(b[1])))
                self._next.append(base + (i + 1) % k)
                self._prev.append(base + (i - 1) % k)
                d = c - b
                n = float(np.hypot(d[0], d[1]))
                self._dirs.append((float(d[0]) / n, float(d[1]) / n))
                self._convex.append(k == 2 or left_of(a[0], a[1], b[0], b[1], c[0], c[1]) >= 0.0)
        self._left: list[int] = [-1] * len(self._pts)
        self._right: list[int] = [-1] * len(self._pts)
        root = self._build_tree(list(range(len(self._pts))))

        v = len(self._pts)
        self.vertices: FloatArray = np.array(self._pts, dtype=np.float64).reshape(v, 2)
        self.next_vertex = np.array(self._next, dtype=np.int64)
        self.prev_vertex = np.array(self._prev, dtype=np.int64)
        self.unit_dirs: FloatArray = np.array(self._dirs, dtype=np.float64).reshape(v, 2)
        self.is_convex = np.array(self._convex, dtype=np.bool_)
        self.tree_root = root
        self.tree_left = np.array(self._left, dtype=np.int64)
        self.tree_right = np.array(self._right, dtype=np.int64)
        for a in (self.vertices, self.next_vertex, self.prev_vertex, self.unit_dirs, self.is_convex):
            a.setflags(write=False)
        for a in (self.tree_left, self.tree_right):
            a.setflags(write=False)
        del self._pts, self._next, self._prev, self._dirs, self._convex, self._left, self._right

        edges = [
            arr[None] if arr.shape[0] == 2 else np.stack([arr, np.roll(arr, -1, axis=0)], 1) for arr in polys
        ]
        self._edges = np.concatenate(edges, axis=0) if edges else np.zeros((0, 2, 2))
        self._edges.setflags(write=False)

    # -- constructors -------------------------------------------------------------------------------------
    @classmethod
    def from_segments(cls, segments: ArrayLike) -> Obstacles:
        """Obstacles made of line segments (walls), ``segments`` shaped ``(S, 2, 2)``."""
        seg = np.asarray(segments, dtype=np.float64)
        if seg.size == 0:
            return cls([])
        if seg.ndim != 3 or seg.shape[1:] != (2, 2):
            raise ValueError(f"segments must have shape (S, 2, 2), got {seg.shape}")
        return cls(list(seg))

    @classmethod
    def empty(cls) -> Obstacles:
        """No obstacles."""
        return cls([])

    # -- description --------------------------------------------------------------------------------------
    @property
    def polygons(self) -> tuple[FloatArray, ...]:
        """The input polygons (read-only arrays)."""
        return self._polygons

    @property
    def edges(self) -> FloatArray:
        """``(E, 2, 2)`` input edges (start, end): K per polygon, one per segment; no split pieces."""
        return self._edges

    @property
    def num_vertices(self) -> int:
        """Number of RVO2 obstacle vertices, split vertices included (= pyrvo's vertex count)."""
        return int(self.vertices.shape[0])

    def __len__(self) -> int:
        return int(self._edges.shape[0])

    def __repr__(self) -> str:
        n_poly, n_vert = len(self._polygons), self.num_vertices
        return f"Obstacles(polygons={n_poly}, edges={len(self)}, rvo_vertices={n_vert})"

    # -- RVO2 obstacle kd-tree ------------------------------------------------------------------------------
    def _build_tree(self, ids: list[int]) -> int:
        """KdTree::buildObstacleTreeRecursive, iteratively; returns the root vertex id (-1 if empty).

        A depth-first stack that builds a node's left subtree before its right one, so that split vertices
        get the same ids (creation order) as in RVO2's recursion."""
        root = -1
        stack: list[tuple[list[int], int, bool]] = [(ids, -1, False)]  # (edges, parent, is right child)
        while stack:
            ids, parent, is_right = stack.pop()
            if not ids:
                continue
            node, left_ids, right_ids = self._split_node(ids)
            if parent < 0:
                root = node
            elif is_right:
                self._right[parent] = node
            else:
                self._left[parent] = node
            stack.append((right_ids, node, True))
            stack.append((left_ids, node, False))
        return root

    def _split_node(self, ids: list[int]) -> tuple[int, list[int], list[int]]:
        """One tree node: choose the splitting edge like RVO2 and partition (and split) the others."""
        pts, nxt = self._pts, self._next
        best = _best_split(np.array([pts[i] for i in ids]), np.array([pts[nxt[i]] for i in ids]))
        i1 = ids[best]
        i1x, i1y = pts[i1]
        i2x, i2y = pts[nxt[i1]]
        left_ids: list[int] = []
        right_ids: list[int] = []
        for j in ids:
            if j == i1:
                continue
            j2i = nxt[j]
            (j1x, j1y), (j2x, j2y) = pts[j], pts[j2i]
            l1 = left_of(i1x, i1y, i2x, i2y, j1x, j1y)
            l2 = left_of(i1x, i1y, i2x, i2y, j2x, j2y)
            if l1 >= -RVO_EPSILON and l2 >= -RVO_EPSILON:
                left_ids.append(j)
            elif l1 <= RVO_EPSILON and l2 <= RVO_EPSILON:
                right_ids.append(j)
            else:
                new = self._split_edge(j, (i2x - i1x, i2y - i1y), (i1x, i1y))
                if l1 > 0.0:
                    left_ids.append(j)
                    right_ids.append(new)
                else:
                    right_ids.append(j)
                    left_ids.append(new)
        return i1, left_ids, right_ids

    def _split_edge(self, j: int, di: tuple[float, float], i1: tuple[float, float]) -> int:
        """Split edge j at the supporting line (point i1, direction di) with a new convex vertex."""
        pts, nxt = self._pts, self._next
        j2i = nxt[j]
        (j1x, j1y), (j2x, j2y) = pts[j], pts[j2i]
        dix, diy = di
        i1x, i1y = i1
        t = (dix * (j1y - i1y) - diy * (j1x - i1x)) / (dix * (j1y - j2y) - diy * (j1x - j2x))
        new = len(pts)
        pts.append((j1x + t * (j2x - j1x), j1y + t * (j2y - j1y)))
        nxt.append(j2i)
        self._prev.append(j)
        self._dirs.append(self._dirs[j])
        self._convex.append(True)
        self._left.append(-1)
        self._right.append(-1)
        nxt[j] = new
        self._prev[j2i] = new
        return new


def _checked_polygon(k: int, poly: ArrayLike) -> FloatArray:
    try:
        arr = np.array(poly, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"obstacle polygon {k} is not a numeric (K, 2) array: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"obstacle polygon {k} must have shape (K, 2), got {arr.shape}")
    if arr.shape[0] < 2:
        raise ValueError(f"obstacle polygon {k} needs at least 2 vertices, got {arr.shape[0]}")
    if not np.isfinite(arr).all():
        raise ValueError(f"obstacle polygon {k} has non-finite vertices")
    if (np.hypot(*(np.roll(arr, -1, axis=0) - arr).T) == 0.0).any():
        raise ValueError(f"obstacle polygon {k} has repeated consecutive vertices (zero-length edge)")
    arr.setflags(write=False)
    return arr


def _best_split(a: FloatArray, b: FloatArray) -> int:
    """RVO2's choice of splitting edge among edges a[i] -> b[i]: the first minimising (max, min) of the
    numbers of edges left and right of its supporting line (an edge straddling it counts on both sides)."""
    n = a.shape[0]
    # leftOf(I1, I2, J) for all (i, j): rows = splitting edge i, columns = endpoint of edge j
    ex, ey = (b - a).T
    j1 = (a[:, None, 0] - a[None, :, 0]) * ey[:, None] - (a[:, None, 1] - a[None, :, 1]) * ex[:, None]
    j2 = (a[:, None, 0] - b[None, :, 0]) * ey[:, None] - (a[:, None, 1] - b[None, :, 1]) * ex[:, None]
    left = (j1 >= -RVO_EPSILON) & (j2 >= -RVO_EPSILON)
    right = ~left & (j1 <= RVO_EPSILON) & (j2 <= RVO_EPSILON)
    both = ~left & ~right & ~np.eye(n, dtype=bool)
    np.fill_diagonal(left, False)
    np.fill_diagonal(right, False)
    n_left = (left | both).sum(1)
    n_right = (right | both).sum(1)
    return int(np.lexsort((np.minimum(n_left, n_right), np.maximum(n_left, n_right)))[0])
