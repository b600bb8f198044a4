"""Batched ORCA (optimal reciprocal collision avoidance), equivalent to one RVO2 ``doStep``.

:func:`solve` computes, for every agent of every environment of a batch at once, the new velocity that
RVO2's ``RVOSimulator::doStep`` would give it (``computeNeighbors`` + ``computeNewVelocity``, all agents
reading the same snapshot), in float64 and with vectorised numpy: the work is a flat set of agent rows and
Python only loops over line indices and LP iterations, never over agents or environments.

Algorithm (van den Berg et al., "Reciprocal n-body collision avoidance", 2011; snape/RVO2 ``Agent.cc``)
------------------------------------------------------------------------------------------------------
For each agent A (position p, velocity v, radius r, preferred velocity v_pref, max speed s):

1. *Neighbours.* Static obstacle edges with A strictly on their right (outer) side and within distance
   ``time_horizon_obst * s + r``, sorted by distance; then other agents B closer than ``neighbor_dist``
   (squared distance strictly smaller), sorted by distance (ties in agent order), at most
   ``max_neighbors``.
2. *ORCA lines.* A line is ``(point, direction)`` with a unit direction; the **permitted half-plane is on
   the left of the direction**, i.e. velocity u satisfies the line iff ``det(direction, point - u) <= 0``
   (that determinant is the signed penetration). Obstacle lines come first, built edge by edge (an edge
   whose velocity obstacle is already covered by earlier obstacle lines is skipped; collisions with a
   vertex/segment give a line through velocity 0; otherwise the velocity is projected on the cut-off
   circles/segment or the legs, with oblique views, non-convex vertices and "foreign" legs handled as in
   RVO2) and taken with **full** responsibility. Agent lines follow in neighbour order: the relative
   velocity is projected on the truncated cone (cut-off circle at time ``time_horizon``, or the left/right
   leg; an exactly head-on pair, det == 0, takes the right leg, so both swerve to their own right) or, when
   already overlapping, on the cut-off circle of time ``dt`` (separate within one step); each agent takes
   **half** of the correction (``point = v + u / 2``).
3. *LP.* ``_linear_program2`` finds the velocity closest to ``v_pref`` inside the speed disk that satisfies
   all lines, adding lines incrementally in order (no randomisation). When it fails at line k,
   ``_linear_program3`` minimises the maximum penetration of the agent lines from k on, keeping obstacle
   lines hard, exactly like RVO2 (``RVO_EPSILON = 1e-5``).

Vectorisation. The updated agents form a flat set of M rows; their lines are padded to ``(L, M)``
component arrays (line index first) with a validity mask, obstacle slots first, then agent slots. Within
one LP2, every LP1 sub-problem "line i against the lines before it" depends only on the lines and on the
optimisation target, not on the current result, so all of them are solved at once
(``_linear_program1``) and LP2 becomes a short sequential scan over the line index that takes LP1's
candidate where line i is violated, or records the first failing line (rows whose start point violates no
line skip all this). ``_linear_program3`` works on the compressed subset of failed rows; for the same
reason it solves the direction-mode LP2 of every candidate (line, row) at once, then replays RVO2's loop
over the lines. Reductions over line slots are min/max/any only, so results do not depend on the padding:
a batch gives bit-identical results to per-environment calls.

Obstacles. :class:`Obstacles` replicates RVO2's obstacle structure, including the edge splits made by
``KdTree::buildObstacleTreeRecursive`` (same choice of split edges, same split vertices, same order), and
the tie order of equally distant edges (an in-order traversal of that tree from the agent's side). The
edges an agent considers are then exactly RVO2's: those it is strictly right of (``leftOf < 0``) with point
to segment distance squared below the range squared (up to RVO2's own 1e-5 classification tolerance).

Equivalence with RVO2 and CrowdNav. Agent i's new velocity only depends on its own preferred velocity and
max speed and on everyone's positions, velocities and radii, so CrowdNav's per-agent one-step simulators
(self + observed others with preferred velocity 0) equal one centralised step, which is what :func:`solve`
computes. ``visible`` lets agents ignore an invisible robot (which still avoids them), and ``update``
restricts the work to the agents whose velocity is wanted. CrowdNav's +0.01 m radius padding of its ORCA
policy is the caller's business: radii are used as given.

Precision. RVO2 computes in float32, this module in float64: given float32-representable inputs the lines
agree to ~1e-6 and velocities to ~1e-5, except for rare (~0.1 % in random dense crowds) LP3 solves whose
result is not determined by float32 arithmetic (RVO2's own LP, run in float64, moves by > 1e-4 as well).
Equally distant agent neighbours are ordered by agent index (RVO2: by its agent kd-tree), which only
matters for exact ties.

Deliberate additions (RVO2 would produce NaN): a zero-length relative vector in the collision branch
(exactly coincident agents with equal velocities, or ``v_rel == p_rel / dt``) falls back to pushing the
agents apart (along ``-p_rel``, or along +-x by agent index when ``p_rel == 0``); degenerate square roots
are clamped at 0 and divisions are guarded.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["RVO_EPSILON", "Obstacles", "solve"]

RVO_EPSILON = 1e-5

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


# --------------------------------------------------------------------------------------------------------
# Obstacles
# --------------------------------------------------------------------------------------------------------


def _left_of(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> float:
    """RVO2 ``leftOf(a, b, c) = det(a - c, b - a)``: > 0 when c is left of the line a -> b."""
    return (ax - cx) * (by - ay) - (ay - cy) * (bx - ax)


class Obstacles:
    """Static polygonal obstacles in RVO2's representation, shared by all environments of a batch.

    Parameters
    ----------
    polygons:
        Iterable of ``(K, 2)`` vertex arrays. Vertices in **counter-clockwise** order give a solid polygon
        (agents outside it avoid it); clockwise order gives a bounding "negative" polygon (agents inside
        stay inside). ``K == 2`` is a segment, an obstacle on both of its sides (RVO2 stores it as two
        opposite edges).

    The constructor builds RVO2's vertex ring (next / previous vertex, unit edge directions, convexity) and
    then RVO2's obstacle kd-tree, which splits edges that straddle a chosen edge's supporting line by
    inserting a convex split vertex. The split vertices matter for the result: a split piece is a separate
    obstacle neighbour with its own legs and cut-off, so they are replicated (same recursion, same choices,
    same order of vertex ids as ``RVOSimulator::processObstacles``).

    ``edges`` and ``len()`` describe the input geometry (one edge per segment, K edges per polygon, no
    split pieces): use them for rendering and observations. RVO2's arrays, split vertices included, are
    ``vertices``, ``next_vertex``, ``prev_vertex``, ``unit_dirs`` and ``is_convex`` (vertex i starts the
    edge i -> next_vertex[i]). Building costs O(V^2) per tree level (V vertices): fine for walls and
    pillars, slow for polygons with thousands of vertices.
    """

    def __init__(self, polygons: Iterable[ArrayLike]) -> None:
        polys: list[FloatArray] = []
        for k, poly in enumerate(polygons):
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
            nxt = np.roll(arr, -1, axis=0)
            if (np.hypot(*(nxt - arr).T) == 0.0).any():
                raise ValueError(f"obstacle polygon {k} has repeated consecutive vertices (zero-length edge)")
            arr.setflags(write=False)
            polys.append(arr)
        self._polygons: tuple[FloatArray, ...] = tuple(polys)

        # RVO2 vertex ring (RVOSimulator::addObstacle); Python lists because the tree build appends.
        pts: list[tuple[float, float]] = []
        nxt_l: list[int] = []
        prv_l: list[int] = []
        dirs: list[tuple[float, float]] = []
        convex: list[bool] = []
        for arr in polys:
            base, k = len(pts), arr.shape[0]
            for i in range(k):
                a, b, c = arr[i - 1], arr[i], arr[(i + 1) % k]
                pts.append((float(b[0]), float(b[1])))
                nxt_l.append(base + (i + 1) % k)
                prv_l.append(base + (i - 1) % k)
                d = c - b
                n = float(np.hypot(d[0], d[1]))
                dirs.append((float(d[0]) / n, float(d[1]) / n))
                convex.append(k == 2 or _left_of(a[0], a[1], b[0], b[1], c[0], c[1]) >= 0.0)
        self._pts, self._next, self._prev, self._dirs, self._convex = pts, nxt_l, prv_l, dirs, convex
        self._left: list[int] = [-1] * len(pts)
        self._right: list[int] = [-1] * len(pts)
        self._pending: list[tuple[list[int], list[int]]] = []
        self._root = self._build_tree(list(range(len(pts))))
        del self._pending

        v = len(pts)
        self.vertices: FloatArray = np.array(pts, dtype=np.float64).reshape(v, 2)
        self.next_vertex = np.array(nxt_l, dtype=np.intp)
        self.prev_vertex = np.array(prv_l, dtype=np.intp)
        self.unit_dirs: FloatArray = np.array(dirs, dtype=np.float64).reshape(v, 2)
        self.is_convex = np.array(convex, dtype=bool)
        self._finish_tree()
        for a in (self.vertices, self.next_vertex, self.prev_vertex, self.unit_dirs, self.is_convex):
            a.setflags(write=False)

        edges = []
        for arr in polys:
            if arr.shape[0] == 2:
                edges.append(arr[None])
            else:
                edges.append(np.stack([arr, np.roll(arr, -1, axis=0)], axis=1))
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
        return len(self._pts)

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
        pts, nxt = self._pts, self._next
        root = -1
        stack: list[tuple[list[int], int, bool]] = [(ids, -1, False)]  # (edges, parent, is right child)
        while stack:
            ids, parent, is_right = stack.pop()
            if not ids:
                continue
            node = self._split_node(ids, pts, nxt)
            if parent < 0:
                root = node
            elif is_right:
                self._right[parent] = node
            else:
                self._left[parent] = node
            left_ids, right_ids = self._pending.pop()
            stack.append((right_ids, node, True))
            stack.append((left_ids, node, False))
        return root

    def _split_node(self, ids: list[int], pts: list[tuple[float, float]], nxt: list[int]) -> int:
        """One tree node: choose the splitting edge like RVO2 and partition (and split) the others."""
        n = len(ids)
        a = np.array([pts[i] for i in ids], dtype=np.float64)
        b = np.array([pts[nxt[i]] for i in ids], dtype=np.float64)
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
        # RVO2 keeps the first i minimising (max(left, right), min(left, right)); lexsort is stable.
        best = int(np.lexsort((np.minimum(n_left, n_right), np.maximum(n_left, n_right)))[0])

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
            l1 = _left_of(i1x, i1y, i2x, i2y, j1x, j1y)
            l2 = _left_of(i1x, i1y, i2x, i2y, j2x, j2y)
            if l1 >= -RVO_EPSILON and l2 >= -RVO_EPSILON:
                left_ids.append(j)
            elif l1 <= RVO_EPSILON and l2 <= RVO_EPSILON:
                right_ids.append(j)
            else:
                # Split edge j at the supporting line of edge i (a new convex vertex in the ring).
                dix, diy = i2x - i1x, i2y - i1y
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
                if l1 > 0.0:
                    left_ids.append(j)
                    right_ids.append(new)
                else:
                    right_ids.append(j)
                    left_ids.append(new)
        self._pending.append((left_ids, right_ids))
        return i1

    def _finish_tree(self) -> None:
        """Subtree sizes and ancestor matrices, so that the agent-dependent in-order rank of every edge
        (RVO2's insertion order, which decides ties between equally distant edges) is two matmuls."""
        v = len(self._pts)
        size_l = np.zeros(v)
        size_r = np.zeros(v)
        in_left = np.zeros((v, v))
        in_right = np.zeros((v, v))
        # post-order without recursion: members[node] = the vertices of node's subtree
        members: dict[int, list[int]] = {-1: []}
        order: list[int] = []
        stack = [self._root] if self._root >= 0 else []
        while stack:
            node = stack.pop()
            order.append(node)
            stack.extend(c for c in (self._left[node], self._right[node]) if c >= 0)
        for node in reversed(order):  # children before parents
            sub_l, sub_r = members[self._left[node]], members[self._right[node]]
            size_l[node], size_r[node] = len(sub_l), len(sub_r)
            in_left[node, sub_l] = 1.0
            in_right[node, sub_r] = 1.0
            members[node] = [node, *sub_l, *sub_r]
        self._size_l, self._size_r, self._in_left, self._in_right = size_l, size_r, in_left, in_right

    def _edge_rank(self, side_left: BoolArray) -> FloatArray:
        """In-order rank of each edge in RVO2's query traversal (near child, node, far child), for agents
        whose side of each edge's supporting line is ``side_left`` (``leftOf >= 0``), shape (R, V)."""
        near = np.where(side_left, self._size_l, self._size_r)
        far_offset_l = np.where(side_left, self._size_l + 1.0, 0.0)  # node goes left: right subtree after
        far_offset_r = np.where(side_left, 0.0, self._size_r + 1.0)
        return far_offset_l @ self._in_right + far_offset_r @ self._in_left + near


# --------------------------------------------------------------------------------------------------------
# Small vector helpers (component arrays: no (..., 2) temporaries in the hot path)
# --------------------------------------------------------------------------------------------------------

# Additive masks: t + _OFF_R[m] is t where m and +inf elsewhere (exact, and branch-free unlike np.where).
_OFF_R = np.array([np.inf, 0.0])
_OFF_L = np.array([-np.inf, 0.0])


def _safe_div(num: FloatArray, den: FloatArray) -> FloatArray:
    """num / den with 0 where den == 0 (only used where RVO2 guarantees den != 0 in the selected branch)."""
    ok = den != 0.0
    return np.where(ok, num, 0.0) / np.where(ok, den, 1.0)


def _unit(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Normalised (x, y); (1, 0) for the zero vector (only reached where RVO2 would divide by zero)."""
    n = np.sqrt(x * x + y * y)
    ok = n > 0.0
    n = np.where(ok, n, 1.0)
    return np.where(ok, x / n, 1.0), y / n


# --------------------------------------------------------------------------------------------------------
# Linear programs (RVO2 linearProgram1/2/3). Lines are (L, R) component arrays: line index first, rows last.
# --------------------------------------------------------------------------------------------------------


def _linear_program1(
    dx: FloatArray,
    dy: FloatArray,
    px: FloatArray,
    py: FloatArray,
    valid: BoolArray | None,
    line: int,
    radius: FloatArray,
    optx: FloatArray,
    opty: FloatArray,
    direction_opt: bool,
) -> tuple[BoolArray, FloatArray, FloatArray]:
    """RVO2 ``linearProgram1``: optimise on line ``line`` inside the speed disk, subject to the valid lines
    before it. Lines are ``(>= line + 1, S)`` arrays of the S rows concerned (``valid`` None: all valid);
    ``radius``/``opt`` ``(S,)``.

    Returns ``(feasible, x, y)``: False where the disk misses the line or the earlier lines leave nothing
    of it (``tLeft > tRight``, or a parallel line excluding it); otherwise the point closest to ``opt``
    or, in direction mode, the extreme of the segment along ``opt``.
    """
    dix, diy, pix, piy = dx[line], dy[line], px[line], py[line]
    dot = pix * dix + piy * diy
    disc = dot * dot + radius * radius - (pix * pix + piy * piy)
    sq = np.sqrt(np.maximum(disc, 0.0))
    t_left = -dot - sq
    t_right = -dot + sq
    feasible = disc >= 0.0
    if line:
        djx, djy = dx[:line], dy[:line]
        denom = dix * djy - diy * djx  # det(d_i, d_j)
        numer = djx * (piy - py[:line]) - djy * (pix - px[:line])  # det(d_j, p_i - p_j)
        parallel = np.abs(denom) <= RVO_EPSILON
        t = numer / np.where(parallel, 1.0, denom)
        # Line j bounds line i on the right when det > 0, on the left when det < 0 (parallel: no bound);
        # min/max are exact, so reducing over all j at once equals RVO2's early-exit loop.
        bound_r, bound_l, excl = denom > RVO_EPSILON, denom < -RVO_EPSILON, parallel & (numer < 0.0)
        if valid is not None:
            vj = valid[:line]
            bound_r &= vj
            bound_l &= vj
            excl &= vj
        np.minimum(t_right, (t + _OFF_R.take(bound_r.view(np.uint8))).min(0), out=t_right)
        np.maximum(t_left, (t + _OFF_L.take(bound_l.view(np.uint8))).max(0), out=t_left)
        feasible &= ~excl.any(0)  # parallel, and line i outside line j
    feasible &= t_left <= t_right
    if direction_opt:
        t = np.where(optx * dix + opty * diy > 0.0, t_right, t_left)
    else:
        # Clamp of the projection (RVO2's if/else chain; identical whenever the line is feasible).
        t = np.minimum(np.maximum(dix * (optx - pix) + diy * (opty - piy), t_left), t_right)
    return feasible, pix + t * dix, piy + t * diy


def _linear_program2(
    dx: FloatArray,
    dy: FloatArray,
    px: FloatArray,
    py: FloatArray,
    valid: BoolArray,
    radius: FloatArray,
    optx: FloatArray,
    opty: FloatArray,
    direction_opt: bool,
) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    """RVO2 ``linearProgram2``: incremental 2-D LP over the lines ``(L, R)`` in order.

    Each line in turn: the rows whose current result violates it run LP1 on it (compressed to those
    rows); a row whose LP1 fails stops there. Returns ``(x, y, fail)``: the result and, per row, the index
    of the first failing line (the result is then the last feasible one), or ``L`` on success.
    """
    n, n_rows = dx.shape
    if direction_opt:
        rx, ry = optx * radius, opty * radius
    else:
        sq = optx * optx + opty * opty
        out = sq > radius * radius
        norm = np.sqrt(np.where(out, sq, 1.0))
        rx = np.where(out, optx / norm * radius, optx)
        ry = np.where(out, opty / norm * radius, opty)
    fail = np.full(n_rows, n, dtype=np.intp)
    alive = None  # rows not failed yet (None: all)
    all_valid = bool(valid.all())
    for i in range(n):
        viol = dx[i] * (py[i] - ry) - dy[i] * (px[i] - rx) > 0.0
        if not all_valid:
            viol &= valid[i]
        if alive is not None:
            viol &= alive
        rows = np.flatnonzero(viol)
        if rows.size == 0:
            continue
        sub = slice(0, i + 1)
        ok, cx, cy = _linear_program1(
            dx[sub, rows], dy[sub, rows], px[sub, rows], py[sub, rows], None if all_valid else valid[sub, rows],
            i, radius[rows], optx[rows], opty[rows], direction_opt,
        )  # fmt: skip
        if ok.all():
            rx[rows], ry[rows] = cx, cy
        else:
            rx[rows[ok]], ry[rows[ok]] = cx[ok], cy[ok]
            bad = rows[~ok]
            fail[bad] = i
            if alive is None:
                alive = np.ones(n_rows, dtype=bool)
            alive[bad] = False
    return rx, ry, fail


_LP3_BLOCK = 1 << 21  # LP3 sub-problems per block x lines^2 (bounds the temporaries)


def _linear_program3(
    dx: FloatArray,
    dy: FloatArray,
    px: FloatArray,
    py: FloatArray,
    valid: BoolArray,
    n_obst: int,
    begin: NDArray[np.intp],
    radius: FloatArray,
    rx: FloatArray,
    ry: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """RVO2 ``linearProgram3`` on the rows that failed LP2 at line ``begin``: minimise the largest
    penetration of the agent lines from ``begin`` on, keeping the obstacle lines (slots ``< n_obst``)
    hard. Line i is handled when it is violated by more than the current distance: LP2 in direction mode
    on [obstacle lines, bisectors of lines n_obst..i-1 with line i], optimising along line i's inward
    normal; a failure of that LP2 (floating-point only) keeps the previous result."""
    # The LP2 of line i does not depend on the current result (it starts from the normal of line i), so the
    # sub-problems of every candidate (line i, row) are solved at once; then a short scan over i applies
    # them where line i is violated by more than the current distance, exactly as RVO2's loop does.
    n, n_rows = dx.shape
    i0 = int(begin.min())
    cand = valid[i0:] & (np.arange(i0, n)[:, None] >= begin)
    li, fr = np.nonzero(cand)
    li += i0
    n_bis = max(n - 1 - n_obst, 0)  # bisector slots for lines j = n_obst .. n - 2
    n_proj = n_obst + n_bis
    qx = np.empty(li.size)
    qy = np.empty(li.size)
    qok = np.empty(li.size, dtype=bool)
    block = max(1, _LP3_BLOCK // max(1, n_proj * n_proj))
    for s0 in range(0, li.size, block):
        i, f = li[s0 : s0 + block], fr[s0 : s0 + block]
        dix, diy, pix, piy = dx[i, f], dy[i, f], px[i, f], py[i, f]
        ldx, ldy, lpx, lpy, lv = (
            dx[:n_obst, f],
            dy[:n_obst, f],
            px[:n_obst, f],
            py[:n_obst, f],
            valid[:n_obst, f],
        )
        if n_bis:
            j = slice(n_obst, n - 1)
            djx, djy, pjx, pjy = dx[j, f], dy[j, f], px[j, f], py[j, f]
            det = dix * djy - diy * djx
            parallel = np.abs(det) <= RVO_EPSILON
            same = parallel & (dix * djx + diy * djy > 0.0)  # same direction: no bisector
            t = (djx * (piy - pjy) - djy * (pix - pjx)) / np.where(parallel, 1.0, det)
            bpx = np.where(parallel, 0.5 * (pix + pjx), pix + t * dix)
            bpy = np.where(parallel, 0.5 * (piy + pjy), piy + t * diy)
            bdx, bdy = _unit(djx - dix, djy - diy)
            bv = valid[j, f] & ~same & (np.arange(n_obst, n - 1)[:, None] < i)  # only lines j < i
            ldx, ldy = np.concatenate([ldx, bdx]), np.concatenate([ldy, bdy])
            lpx, lpy, lv = np.concatenate([lpx, bpx]), np.concatenate([lpy, bpy]), np.concatenate([lv, bv])
        bx, by, bfail = _linear_program2(ldx, ldy, lpx, lpy, lv, radius[f], -diy, dix, True)
        qx[s0 : s0 + block], qy[s0 : s0 + block], qok[s0 : s0 + block] = bx, by, bfail == n_proj
    cx = np.zeros((n, n_rows))
    cy = np.zeros((n, n_rows))
    ok = np.zeros((n, n_rows), dtype=bool)
    cx[li, fr], cy[li, fr], ok[li, fr] = qx, qy, qok
    dist = np.zeros(n_rows)
    for i in range(i0, n):
        act = (dx[i] * (py[i] - ry) - dy[i] * (px[i] - rx) > dist) & cand[i - i0]
        if not act.any():
            continue
        take = act & ok[i]  # a failed LP2 (floating-point only) keeps the previous result
        rx = np.where(take, cx[i], rx)
        ry = np.where(take, cy[i], ry)
        dist = np.where(act, dx[i] * (py[i] - ry) - dy[i] * (px[i] - rx), dist)
    return rx, ry


# --------------------------------------------------------------------------------------------------------
# ORCA lines
# --------------------------------------------------------------------------------------------------------


def _agent_lines(
    px: FloatArray,
    py: FloatArray,
    vx: FloatArray,
    vy: FloatArray,
    r: FloatArray,
    opx: FloatArray,
    opy: FloatArray,
    ovx: FloatArray,
    ovy: FloatArray,
    orad: FloatArray,
    other_after: BoolArray,
    inv_tau: float,
    inv_dt: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Agent-agent ORCA lines of "self" against "other": (direction x, y, u x, y) where u is the smallest
    change of relative velocity leaving the velocity obstacle; the line point is ``v_self + u / 2`` (half
    responsibility). Arrays broadcast (self (R,) against others (K, R), or pairs (B, P)).

    Swapping self and other negates every output exactly (IEEE negation is exact and every formula is odd
    or even in (p_rel, v_rel)), which lets a batch compute each pair of agents once."""
    # (in-place arithmetic where it is free: fewer large temporaries, same operations as RVO2)
    rpx, rpy = opx - px, opy - py  # p_B - p_A
    rvx, rvy = vx - ovx, vy - ovy  # v_A - v_B
    dist_sq = rpx * rpx
    dist_sq += rpy * rpy
    comb = r + orad
    comb_sq = comb * comb
    free = dist_sq > comb_sq
    # w: from the cut-off centre (p / tau, or p / dt when already overlapping) to the relative velocity.
    inv_t = np.where(free, inv_tau, inv_dt)
    wx = np.subtract(rvx, inv_t * rpx)
    wy = np.subtract(rvy, inv_t * rpy)
    w_sq = wx * wx
    w_sq += wy * wy
    tmp = wx * rpx
    tmp += wy * rpy  # dot(w, p)
    circ = tmp < 0.0
    tmp *= tmp
    circ &= tmp > comb_sq * w_sq
    circ |= ~free  # the overlapping case always projects on the (dt) cut-off circle
    # Legs: left when det(p, w) > 0, else right (so an exactly head-on pair, det == 0, goes right).
    np.multiply(rpx, wy, out=tmp)
    tmp -= rpy * wx
    left = tmp > 0.0
    w_len = np.sqrt(w_sq, out=w_sq)
    u_len = comb * inv_t
    u_len -= w_len
    zero = w_len == 0.0
    if zero.any():
        # RVO2 divides by |w| = 0 here (coincident agents with equal velocities, or v_rel == p_rel / dt):
        # push the pair apart along -p_rel, or along -+x by agent order when p_rel == 0 too.
        fx, fy = _unit(-rpx, -rpy)
        fx = np.where(dist_sq > 0.0, fx, np.where(other_after, -1.0, 1.0))
        wx, wy = np.where(zero, fx, wx), np.where(zero, fy, wy)
        w_len = np.where(zero, 1.0, w_len)
    wx /= w_len  # unit w
    wy /= w_len

    leg = np.subtract(dist_sq, comb_sq, out=comb_sq)
    np.maximum(leg, 0.0, out=leg)
    np.sqrt(leg, out=leg)
    leg *= left * 2.0 - 1.0  # signed leg length: + left, - right
    ds = np.where(free, dist_sq, 1.0)
    lx = rpx * leg
    lx -= rpy * comb
    lx /= ds
    ly = rpx * comb
    ly += rpy * leg
    ly /= ds
    dot2 = rvx * lx
    dot2 += rvy * ly

    # Branch selection by exact 0/1 blends (all values are finite): much faster than np.where on
    # unpredictable masks.
    on = circ.astype(np.float64)
    off = 1.0 - on
    dirx = wy * on
    dirx += lx * off
    diry = wx * on
    np.negative(diry, out=diry)
    diry += ly * off
    # u: circle u_len * unit(w); leg (v_rel . d) d - v_rel. (Line point = v + u / 2, by the caller.)
    ux = np.multiply(dot2, lx, out=lx)
    ux -= rvx
    ux *= off
    ux += (u_len * wx) * on
    uy = np.multiply(dot2, ly, out=ly)
    uy -= rvy
    uy *= off
    uy += (u_len * wy) * on
    return dirx, diry, ux, uy


def _obstacle_lines(
    obs: Obstacles,
    px: FloatArray,
    py: FloatArray,
    vx: FloatArray,
    vy: FloatArray,
    r: FloatArray,
    vmax: FloatArray,
    tau_obst: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
    """Obstacle ORCA lines (full responsibility) for rows (R,), as (O, R) arrays plus a validity mask."""
    n_rows = px.shape[0]
    verts, nxt = obs.vertices, obs.next_vertex
    ax, ay = verts[:, 0], verts[:, 1]
    bx, by = verts[nxt, 0], verts[nxt, 1]
    ex, ey = bx - ax, by - ay
    # Neighbour edges: agent strictly right of the edge and within range (KdTree::computeObstacleNeighbors).
    left_of = (ax - px[:, None]) * ey - (ay - py[:, None]) * ex
    cax, cay = px[:, None] - ax, py[:, None] - ay
    rr = (cax * ex + cay * ey) / (ex * ex + ey * ey)
    qx = np.where(rr < 0.0, ax, np.where(rr > 1.0, bx, ax + rr * ex))
    qy = np.where(rr < 0.0, ay, np.where(rr > 1.0, by, ay + rr * ey))
    seg_sq = (px[:, None] - qx) ** 2 + (py[:, None] - qy) ** 2
    range_sq = (tau_obst * vmax + r) ** 2
    cand = (left_of < 0.0) & (seg_sq < range_sq[:, None])
    counts = cand.sum(1)
    n_slots = int(counts.max()) if n_rows else 0
    if n_slots == 0:
        z = np.zeros((0, n_rows))
        return z, z, z, z, np.zeros((0, n_rows), dtype=bool)
    # Sort by distance; ties in RVO2's tree traversal order.
    rank = obs._edge_rank(left_of >= 0.0)
    order = np.lexsort((rank, np.where(cand, seg_sq, np.inf)), axis=-1)[:, :n_slots]
    slot_ok = np.take_along_axis(cand, order, 1)

    inv_t = 1.0 / tau_obst
    ud, cv_, pv = obs.unit_dirs, obs.is_convex, obs.prev_vertex
    v1 = order
    v2 = nxt[v1]
    pxc, pyc, vxc, vyc = px[:, None], py[:, None], vx[:, None], vy[:, None]
    rc = r[:, None]
    rsq = rc * rc
    r1x, r1y = verts[v1, 0] - pxc, verts[v1, 1] - pyc
    r2x, r2y = verts[v2, 0] - pxc, verts[v2, 1] - pyc
    cvx1, cvx2 = cv_[v1], cv_[v2]
    d1x, d1y = ud[v1, 0], ud[v1, 1]

    d_sq1 = r1x * r1x + r1y * r1y
    d_sq2 = r2x * r2x + r2y * r2y
    ovx, ovy = verts[v2, 0] - verts[v1, 0], verts[v2, 1] - verts[v1, 1]  # edge vector
    s = -(r1x * ovx + r1y * ovy) / (ovx * ovx + ovy * ovy)
    lnx, lny = -r1x - s * ovx, -r1y - s * ovy
    d_sq_line = lnx * lnx + lny * lny

    # Collisions: line through velocity 0.
    c_left = (s < 0.0) & (d_sq1 <= rsq)
    c_right = ~c_left & (s > 1.0) & (d_sq2 <= rsq)
    c_seg = ~c_left & ~c_right & (s >= 0.0) & (s <= 1.0) & (d_sq_line <= rsq)
    collide = c_left | c_right | c_seg
    made = np.where(
        collide,
        (c_left & cvx1) | (c_right & cvx2 & (r2x * ud[v2, 1] - r2y * ud[v2, 0] >= 0.0)) | c_seg,
        True,
    )
    cx_, cy_ = _unit(np.where(c_left, -r1y, -r2y), np.where(c_left, r1x, r2x))
    col_dx = np.where(c_seg, -d1x, cx_)
    col_dy = np.where(c_seg, -d1y, cy_)

    # No collision: legs, possibly both from one vertex (oblique view).
    ob_left = ~collide & (s < 0.0) & (d_sq_line <= rsq)
    ob_right = ~collide & (s > 1.0) & (d_sq_line <= rsq)
    made &= ~(ob_left & ~cvx1) & ~(ob_right & ~cvx2)
    same = ob_left | ob_right
    o1 = np.where(ob_right, v2, v1)
    o2 = np.where(ob_left, v1, v2)
    cvo1, cvo2 = cv_[o1], cv_[o2]
    q1x, q1y = np.where(ob_right, r2x, r1x), np.where(ob_right, r2y, r1y)
    q2x, q2y = np.where(ob_left, r1x, r2x), np.where(ob_left, r1y, r2y)
    q1s, q2s = q1x * q1x + q1y * q1y, q2x * q2x + q2y * q2y
    leg1 = np.sqrt(np.maximum(q1s - rsq, 0.0))
    leg2 = np.sqrt(np.maximum(q2s - rsq, 0.0))
    q1s, q2s = np.where(q1s > 0.0, q1s, 1.0), np.where(q2s > 0.0, q2s, 1.0)
    llx = np.where(cvo1, (q1x * leg1 - q1y * rc) / q1s, -d1x)
    lly = np.where(cvo1, (q1x * rc + q1y * leg1) / q1s, -d1y)
    rlx = np.where(cvo2, (q2x * leg2 + q2y * rc) / q2s, d1x)
    rly = np.where(cvo2, (-q2x * rc + q2y * leg2) / q2s, d1y)
    # Legs never point into a neighbouring edge at a convex vertex: use that edge ("foreign" leg).
    pdx, pdy = ud[pv[o1], 0], ud[pv[o1], 1]
    foreign_l = cvo1 & (llx * -pdy - lly * -pdx >= 0.0)
    llx, lly = np.where(foreign_l, -pdx, llx), np.where(foreign_l, -pdy, lly)
    o2dx, o2dy = ud[o2, 0], ud[o2, 1]
    foreign_r = cvo2 & (rlx * o2dy - rly * o2dx <= 0.0)
    rlx, rly = np.where(foreign_r, o2dx, rlx), np.where(foreign_r, o2dy, rly)

    lcx, lcy = inv_t * q1x, inv_t * q1y  # cut-off centres (vertex - position) / tau_obst
    rcx, rcy = inv_t * q2x, inv_t * q2y
    cvx, cvy = rcx - lcx, rcy - lcy
    wlx, wly = vxc - lcx, vyc - lcy
    wrx, wry = vxc - rcx, vyc - rcy
    t = np.where(same, 0.5, _safe_div(wlx * cvx + wly * cvy, cvx * cvx + cvy * cvy))
    t_l = wlx * llx + wly * lly
    t_r = wrx * rlx + wry * rly
    on_lc = ((t < 0.0) & (t_l < 0.0)) | (same & (t_l < 0.0) & (t_r < 0.0))
    on_rc = ~on_lc & (t > 1.0) & (t_r < 0.0)
    inf = np.inf
    dc = np.where((t < 0.0) | (t > 1.0) | same, inf, (wlx - t * cvx) ** 2 + (wly - t * cvy) ** 2)
    dl = np.where(t_l < 0.0, inf, (wlx - t_l * llx) ** 2 + (wly - t_l * lly) ** 2)
    dr = np.where(t_r < 0.0, inf, (wrx - t_r * rlx) ** 2 + (wry - t_r * rly) ** 2)
    on_cut = ~on_lc & ~on_rc & (dc <= dl) & (dc <= dr)
    on_ll = ~on_lc & ~on_rc & ~on_cut & (dl <= dr)
    on_rl = ~on_lc & ~on_rc & ~on_cut & ~on_ll
    made &= collide | ~((on_ll & foreign_l) | (on_rl & foreign_r))

    ucx, ucy = _unit(np.where(on_lc, wlx, wrx), np.where(on_lc, wly, wry))
    o1dx, o1dy = ud[o1, 0], ud[o1, 1]
    circ = on_lc | on_rc
    ndx = np.where(circ, ucy, np.where(on_cut, -o1dx, np.where(on_ll, llx, -rlx)))
    ndy = np.where(circ, -ucx, np.where(on_cut, -o1dy, np.where(on_ll, lly, -rly)))
    base_x = np.where(on_rc | on_rl, rcx, lcx)
    base_y = np.where(on_rc | on_rl, rcy, lcy)
    off = rc * inv_t
    # Circle: point = centre + r/tau * unitW; others: point = cut-off + r/tau * left normal of direction.
    nptx = base_x + off * np.where(circ, ucx, -ndy)
    npty = base_y + off * np.where(circ, ucy, ndx)

    ldx = np.where(collide, col_dx, ndx)
    ldy = np.where(collide, col_dy, ndy)
    lpx = np.where(collide, 0.0, nptx)
    lpy = np.where(collide, 0.0, npty)
    made &= slot_ok

    # "Already covered" by earlier obstacle lines (checked on the edge's original endpoints).
    valid = np.zeros_like(made)
    valid[:, 0] = made[:, 0]
    if n_slots > 1:
        a1x, a1y, a2x, a2y = inv_t * r1x, inv_t * r1y, inv_t * r2x, inv_t * r2y
        rt = (rc * inv_t)[:, :, None]
        # cov[k, j]: both endpoints of edge k (cut-off scaled) at least r/tau beyond line j.
        jx, jy, jdx, jdy = lpx[:, None, :], lpy[:, None, :], ldx[:, None, :], ldy[:, None, :]
        c1 = (a1x[:, :, None] - jx) * jdy - (a1y[:, :, None] - jy) * jdx
        c2 = (a2x[:, :, None] - jx) * jdy - (a2y[:, :, None] - jy) * jdx
        cov = (c1 - rt >= -RVO_EPSILON) & (c2 - rt >= -RVO_EPSILON)
        for k in range(1, n_slots):
            valid[:, k] = made[:, k] & ~(valid[:, :k] & cov[:, k, :k]).any(1)
    ldx = np.where(valid, ldx, 1.0)
    ldy = np.where(valid, ldy, 0.0)
    lpx = np.where(valid, lpx, 0.0)
    lpy = np.where(valid, lpy, 0.0)
    return tuple(np.ascontiguousarray(a.T) for a in (ldx, ldy, lpx, lpy, valid))  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------------------


def _positive_scalar(name: str, value: Any, allow_zero: bool = False, allow_inf: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if np.isnan(x) or (np.isinf(x) and not allow_inf) or x < 0.0 or (x == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value!r}")
    return x


def _per_agent(name: str, value: ArrayLike | None, shape: tuple[int, int], default: Any, dtype: Any) -> Any:
    if value is None:
        return np.full(shape, default, dtype=dtype)
    arr = np.asarray(value, dtype=dtype)
    if arr.shape == shape:
        return arr
    try:
        return np.broadcast_to(arr, shape)
    except ValueError:
        raise ValueError(f"{name} must broadcast to (B, N) = {shape}, got shape {arr.shape}") from None


def _clean(name: str, arr: FloatArray, present: BoolArray, nonneg: bool = False) -> FloatArray:
    """Check the present agents' values; zero the absent ones (they may hold anything, NaN included)."""
    ok = np.isfinite(arr)
    if nonneg:
        ok &= arr >= 0.0
    if ok.all():
        return arr
    if ok.ndim == 3:
        ok = ok.all(-1)
    if not ok[present].all():
        what = "finite and non-negative" if nonneg else "finite"
        raise ValueError(f"{name} must be {what} for present agents")
    return np.where(present[..., None] if arr.ndim == 3 else present, arr, 0.0)


def _prepare(
    positions: ArrayLike,
    velocities: ArrayLike,
    radii: ArrayLike,
    pref_velocities: ArrayLike,
    max_speeds: ArrayLike,
    dt: float,
    time_horizon: float,
    neighbor_dist: float,
    max_neighbors: int,
    mask: ArrayLike | None,
    obstacles: Obstacles | None,
    time_horizon_obst: float | None,
    visible: ArrayLike | None,
    update: ArrayLike | None,
) -> dict[str, Any]:
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim not in (2, 3) or pos.shape[-1] != 2:
        raise ValueError(f"positions must have shape (B, N, 2) or (N, 2), got {pos.shape}")
    unbatched = pos.ndim == 2
    vel = np.asarray(velocities, dtype=np.float64)
    pref = np.asarray(pref_velocities, dtype=np.float64)
    for name, arr in (("velocities", vel), ("pref_velocities", pref)):
        if arr.shape != pos.shape:
            raise ValueError(f"{name} must have the shape of positions {pos.shape}, got {arr.shape}")
    if unbatched:
        pos, vel, pref = pos[None], vel[None], pref[None]

        def lift(x: Any) -> Any:
            return None if x is None else (np.asarray(x)[None] if np.ndim(x) >= 1 else x)

        radii, max_speeds, mask, visible, update = map(lift, (radii, max_speeds, mask, visible, update))
    shape = pos.shape[:2]
    rad = _per_agent("radii", radii, shape, 0.0, np.float64)
    vmax = _per_agent("max_speeds", max_speeds, shape, 0.0, np.float64)
    present = _per_agent("mask", mask, shape, True, bool)
    seen = _per_agent("visible", visible, shape, True, bool)
    upd = present if update is None else _per_agent("update", update, shape, True, bool) & present

    dt_ = _positive_scalar("dt", dt)
    tau = _positive_scalar("time_horizon", time_horizon)
    tau_o = tau if time_horizon_obst is None else _positive_scalar("time_horizon_obst", time_horizon_obst)
    nd = _positive_scalar("neighbor_dist", neighbor_dist, allow_zero=True, allow_inf=True)
    try:
        mn = int(max_neighbors)
        bad = isinstance(max_neighbors, bool) or mn != max_neighbors or mn < 0
    except (TypeError, ValueError, OverflowError):
        bad = True
    if bad:
        raise ValueError(f"max_neighbors must be a non-negative integer, got {max_neighbors!r}")
    if obstacles is not None and not isinstance(obstacles, Obstacles):
        raise TypeError(f"obstacles must be None or an Obstacles instance, got {type(obstacles).__name__}")

    pos = _clean("positions", pos, present)
    vel = _clean("velocities", vel, present)
    pref = _clean("pref_velocities", pref, present)
    rad = _clean("radii", rad, present, nonneg=True)
    vmax = _clean("max_speeds", vmax, present, nonneg=True)
    return dict(
        pos=pos,
        vel=vel,
        pref=pref,
        rad=rad,
        vmax=vmax,
        present=present,
        visible=seen,
        update=upd,
        dt=dt_,
        tau=tau,
        tau_obst=tau_o,
        neighbor_dist=nd,
        max_neighbors=mn,
        obstacles=obstacles if obstacles is not None and obstacles.num_vertices > 0 else None,
        unbatched=unbatched,
    )


def _neighbours(p: dict[str, Any], rows: NDArray[np.intp], px: FloatArray, py: FloatArray) -> tuple[Any, Any]:
    """RVO2's agent neighbours of each row: ``(order, ok)`` both (K, R), nearest first (ties in index order),
    ``order`` the neighbour's index within its environment and ``ok`` whether the slot holds one."""
    pos, n = p["pos"], p["pos"].shape[1]
    k_max = min(p["max_neighbors"], n - 1)
    if k_max <= 0 or rows.size == 0:
        return None, None
    n_env = pos.shape[0]
    seen = p["present"] & p["visible"]
    nd_sq = p["neighbor_dist"] ** 2
    if 2 * rows.size >= n_env * n:
        # Most agents are updated: all pairwise distances per environment, then pick the rows.
        gx, gy = pos[..., 0], pos[..., 1]
        ddx, ddy = gx[:, None, :] - gx[:, :, None], gy[:, None, :] - gy[:, :, None]
        d_sq = ddx * ddx + ddy * ddy
        cand = (d_sq < nd_sq) & seen[:, None, :]
        cand.reshape(n_env, n * n)[:, :: n + 1] = False  # not one's own neighbour
        d_sq, cand = d_sq.reshape(-1, n), cand.reshape(-1, n)
        if rows.size < n_env * n:
            d_sq, cand = d_sq[rows], cand[rows]
    else:
        env, me = np.divmod(rows, n)
        gx, gy = pos[env, :, 0], pos[env, :, 1]
        ddx, ddy = gx - px[:, None], gy - py[:, None]
        d_sq = ddx * ddx + ddy * ddy
        cand = seen[env] & (d_sq < nd_sq)
        cand[np.arange(rows.size), me] = False
    count = cand.sum(1)
    k = min(k_max, int(count.max()))
    if k == 0:
        return None, None
    order = np.argsort(np.where(cand, d_sq, np.inf), axis=1, kind="stable")[:, :k]
    # Candidates have finite keys (d_sq < nd_sq), so they sort before every non-candidate.
    ok = np.arange(k)[:, None] < count
    return np.ascontiguousarray(order.T), ok


_PAIR_TABLES: dict[int, tuple[NDArray[np.intp], FloatArray]] = {}


def _pair_tables(n: int) -> tuple[NDArray[np.intp], FloatArray]:
    """For n agents: index of the unordered pair {i, j} in ``np.triu_indices(n, 1)`` order, and the sign
    (+1 when i < j, -1 when i > j) of agent i's line relative to that pair's."""
    tab = _PAIR_TABLES.get(n)
    if tab is None:
        iu, ju = np.triu_indices(n, 1)
        pair_id = np.zeros((n, n), dtype=np.intp)
        pair_id[iu, ju] = pair_id[ju, iu] = np.arange(iu.size)
        sign = np.where(np.arange(n)[:, None] < np.arange(n)[None, :], 1.0, -1.0)
        tab = _PAIR_TABLES[n] = (pair_id, sign)
    return tab


def _build_lines(p: dict[str, Any]) -> dict[str, Any]:
    """All ORCA lines of the rows to update, padded, as (L, R) arrays: O obstacle then K agent slots."""
    pos, vel, rad, vmax = p["pos"], p["vel"], p["rad"], p["vmax"]
    n = pos.shape[1]
    rows = np.flatnonzero(p["update"].ravel())
    fpx, fpy = pos[..., 0].ravel(), pos[..., 1].ravel()
    fvx, fvy = vel[..., 0].ravel(), vel[..., 1].ravel()
    frad = rad.ravel()
    px, py, vx, vy = fpx[rows], fpy[rows], fvx[rows], fvy[rows]
    r = frad[rows]
    vm = vmax.ravel()[rows]

    parts = []
    n_obst = 0
    if p["obstacles"] is not None and rows.size:
        # Every branch is evaluated on every lane; lanes of other branches may overflow (an agent 1e-100
        # from a vertex) but are never selected.
        with np.errstate(over="ignore"):
            o = _obstacle_lines(p["obstacles"], px, py, vx, vy, r, vm, p["tau_obst"])
        n_obst = o[0].shape[0]
        parts.append(o)
    order, ok = _neighbours(p, rows, px, py)
    if order is not None:
        me = rows % n
        n_env, n_pairs = pos.shape[0], n * (n - 1) // 2
        inv_tau, inv_dt = 1.0 / p["tau"], 1.0 / p["dt"]
        if order.size > 1.5 * n_env * n_pairs:
            # Most pairs are used from both sides: compute each unordered pair (i < j) once.
            iu, ju = np.triu_indices(n, 1)
            pair = _agent_lines(
                pos[:, iu, 0], pos[:, iu, 1], vel[:, iu, 0], vel[:, iu, 1], rad[:, iu],
                pos[:, ju, 0], pos[:, ju, 1], vel[:, ju, 0], vel[:, ju, 1], rad[:, ju],
                np.ones(1, dtype=bool), inv_tau, inv_dt,
            )  # fmt: skip
            pair_id, sign = _pair_tables(n)
            flat = (rows - me) // n * n_pairs + pair_id[me, order]
            sgn = sign[me, order]
            a = tuple(c.ravel().take(flat) * sgn for c in pair)
        else:
            flat = order + (rows - me)  # flat index of each neighbour
            a = _agent_lines(
                px, py, vx, vy, r,
                fpx.take(flat), fpy.take(flat), fvx.take(flat), fvy.take(flat), frad.take(flat),
                order > me, inv_tau, inv_dt,
            )  # fmt: skip
        a = (a[0], a[1], vx + 0.5 * a[2], vy + 0.5 * a[3])
        if not ok.all():  # empty slots: harmless finite lines (never read, but keep the arrays NaN-free)
            a = tuple(np.where(ok, c, fill) for c, fill in zip(a, (1.0, 0.0, 0.0, 0.0), strict=True))
        parts.append((*a, ok))
    if len(parts) == 1:
        dx, dy, lx, ly, valid = parts[0]
    elif parts:
        dx, dy, lx, ly, valid = (np.concatenate(c, axis=0) for c in zip(*parts, strict=True))
    else:
        z = np.zeros((0, rows.size))
        dx, dy, lx, ly, valid = z, z, z, z, np.zeros((0, rows.size), dtype=bool)
    return dict(rows=rows, dx=dx, dy=dy, px=lx, py=ly, valid=valid, n_obst=n_obst, vmax=vm)


def _solve_lines(p: dict[str, Any], lines: dict[str, Any]) -> tuple[FloatArray, NDArray[np.intp]]:
    rows = lines["rows"]
    prx, pry = p["pref"][..., 0].ravel()[rows], p["pref"][..., 1].ravel()[rows]
    dx, dy, lx, ly, valid, vm = (lines[k] for k in ("dx", "dy", "px", "py", "valid", "vmax"))
    rx, ry, fail = _linear_program2(dx, dy, lx, ly, valid, vm, prx, pry, False)
    failed = np.flatnonzero(fail < dx.shape[0])
    if failed.size:
        fx, fy = _linear_program3(
            dx[:, failed], dy[:, failed], lx[:, failed], ly[:, failed], valid[:, failed],
            lines["n_obst"], fail[failed], vm[failed], rx[failed], ry[failed],
        )  # fmt: skip
        rx[failed], ry[failed] = fx, fy
    return np.stack([rx, ry], axis=-1), fail


def solve(
    positions: ArrayLike,
    velocities: ArrayLike,
    radii: ArrayLike,
    pref_velocities: ArrayLike,
    max_speeds: ArrayLike,
    *,
    dt: float,
    time_horizon: float,
    neighbor_dist: float,
    max_neighbors: int,
    mask: ArrayLike | None = None,
    obstacles: Obstacles | None = None,
    time_horizon_obst: float | None = None,
    visible: ArrayLike | None = None,
    update: ArrayLike | None = None,
) -> FloatArray:
    """New ORCA velocities of a batch of crowds: one RVO2 ``doStep`` velocity computation per agent.

    Parameters
    ----------
    positions, velocities, pref_velocities:
        ``(B, N, 2)`` (or unbatched ``(N, 2)``), world frame.
    radii, max_speeds:
        ``(B, N)`` (or ``(N,)``), anything broadcastable to it (e.g. scalars). Non-negative.
    dt:
        Simulator time step (RVO2 ``timeStep``): the separation time of already-overlapping agents.
    time_horizon, time_horizon_obst:
        ORCA time horizons for agents / obstacles (``time_horizon_obst`` defaults to ``time_horizon``);
        ``time_horizon_obst`` also sets the obstacle query range ``time_horizon_obst * max_speed + radius``.
    neighbor_dist, max_neighbors:
        Agents at squared distance ``< neighbor_dist**2`` are neighbours, the nearest ``max_neighbors``.
    mask:
        ``(B, N)`` bool, True = agent present (default all). Absent agents are nobody's neighbour, are not
        updated, get velocity 0, and their inputs may be anything (NaN included).
    obstacles:
        :class:`Obstacles` shared by every environment, or None.
    visible:
        ``(B, N)`` bool (default all True). An invisible agent is not a neighbour of the other agents but
        still sees and avoids them (CrowdNav's invisible robot).
    update:
        ``(B, N)`` bool, which agents' velocities to compute (default: ``mask``). Present agents that are not
        updated return their input velocity.

    Returns
    -------
    ``(B, N, 2)`` (or ``(N, 2)``) float64 new velocities.
    """
    p = _prepare(
        positions, velocities, radii, pref_velocities, max_speeds, dt, time_horizon, neighbor_dist,
        max_neighbors, mask, obstacles, time_horizon_obst, visible, update,
    )  # fmt: skip
    out = p["vel"].copy()
    if not p["present"].all():
        out[~p["present"]] = 0.0
    lines = _build_lines(p)
    if lines["rows"].size:
        new, _ = _solve_lines(p, lines)
        out.reshape(-1, 2)[lines["rows"]] = new
    return out[0] if p["unbatched"] else out


def _orca_lines(*args: Any, **kwargs: Any) -> dict[str, Any]:
    """Testing/diagnostics: the padded ORCA lines that :func:`solve` builds (same arguments).

    Returns a dict with ``rows`` (flat indices ``b * N + i`` of the updated agents), ``directions`` and
    ``points`` ``(R, L, 2)``, ``valid`` ``(R, L)``, ``n_obst`` (obstacle slots come first), ``velocities``
    ``(R, 2)`` (the solution) and ``lp2_fail`` ``(R,)`` (index of LP2's failing line, ``L`` if feasible).
    """
    names = ("positions", "velocities", "radii", "pref_velocities", "max_speeds")
    kw = dict(zip(names, args, strict=False), **kwargs)
    p = _prepare(
        kw["positions"], kw["velocities"], kw["radii"], kw["pref_velocities"], kw["max_speeds"],
        kw["dt"], kw["time_horizon"], kw["neighbor_dist"], kw["max_neighbors"], kw.get("mask"),
        kw.get("obstacles"), kw.get("time_horizon_obst"), kw.get("visible"), kw.get("update"),
    )  # fmt: skip
    lines = _build_lines(p)
    new, fail = _solve_lines(p, lines)
    return dict(
        rows=lines["rows"],
        directions=np.stack([lines["dx"].T, lines["dy"].T], -1),
        points=np.stack([lines["px"].T, lines["py"].T], -1),
        valid=lines["valid"].T,
        n_obst=lines["n_obst"],
        velocities=new,
        lp2_fail=fail,
    )
