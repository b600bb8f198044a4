"""Static obstacles in RVO2's representation: the vertex ring and the obstacle kd-tree."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from crowdsim.orca.obstacle_tree import ring_and_tree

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
        self._build([_checked_polygon(k, poly) for k, poly in enumerate(polygons)])

    def _build(self, polys: list[FloatArray]) -> None:
        """The ring and the tree of checked, read-only polygons (compiled: ``obstacle_tree``)."""
        self._polygons: tuple[FloatArray, ...] = tuple(polys)
        sizes = np.array([len(p) for p in polys], dtype=np.int64)
        points = np.concatenate(polys) if polys else np.zeros((0, 2))
        pts, nxt, prv, dirs, convex, left, right, root = ring_and_tree(points, sizes)
        self.vertices: FloatArray = pts
        self.next_vertex = nxt
        self.prev_vertex = prv
        self.unit_dirs: FloatArray = dirs
        self.is_convex = convex
        self.tree_root = int(root)
        self.tree_left = left
        self.tree_right = right
        for arr in (self.vertices, self.next_vertex, self.prev_vertex, self.unit_dirs, self.is_convex):
            arr.setflags(write=False)
        for arr in (self.tree_left, self.tree_right):
            arr.setflags(write=False)
        edges = [
            arr[None] if arr.shape[0] == 2 else np.stack([arr, np.roll(arr, -1, axis=0)], 1) for arr in polys
        ]
        self._edges = np.concatenate(edges, axis=0) if edges else np.zeros((0, 2, 2))
        self._edges.setflags(write=False)

    # -- constructors -------------------------------------------------------------------------------------
    @classmethod
    def from_segments(cls, segments: ArrayLike) -> Obstacles:
        """Obstacles made of line segments (walls), ``segments`` shaped ``(S, 2, 2)``."""
        seg = np.array(segments, dtype=np.float64)
        if seg.size == 0:
            return cls([])
        if seg.ndim != 3 or seg.shape[1:] != (2, 2):
            raise ValueError(f"segments must have shape (S, 2, 2), got {seg.shape}")
        # _checked_polygon's checks for all segments at once; where one fails, it names the segment
        if not (np.isfinite(seg).all() and (seg[:, 0] != seg[:, 1]).any(axis=1).all()):
            for k, segment in enumerate(seg):
                _checked_polygon(k, segment)
        seg.setflags(write=False)
        obstacles = cls.__new__(cls)
        obstacles._build(list(seg))
        return obstacles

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
