"""RVO2's linear programs (``linearProgram1/2/3`` of ``Agent.cc``) on a buffer of :data:`LINE_DTYPE` lines.

``linear_program2`` finds the velocity closest to the optimisation target inside the speed disk that satisfies
all lines, adding lines in order (no randomisation); when it fails at line k, ``linear_program3`` minimises
the largest penetration of the agent lines from k on, keeping the obstacle lines hard.
"""

from __future__ import annotations

import math

import numpy as np

from crowdsim.orca.geometry import RVO_EPSILON, kernel, maximum, minimum, unit
from crowdsim.orca.lines import Line, copy, store

__all__ = ["linear_program1", "linear_program2", "linear_program3"]


@kernel(inline="always")
def _penetration(ln, x: float, y: float) -> float:
    """``det(direction, point - (x, y))``: > 0 where (x, y) violates the line."""
    return ln.direction_x * (ln.point_y - y) - ln.direction_y * (ln.point_x - x)


@kernel
def linear_program1(
    lines: np.ndarray, k: int, radius: float, opt_x: float, opt_y: float, direction_opt: bool
) -> tuple[bool, float, float]:
    """Optimise on line ``k`` inside the speed disk, subject to lines ``0 .. k - 1``.

    Returns ``(feasible, x, y)``: False where the disk misses the line or the earlier lines leave nothing of
    it (``t_left > t_right``, or a parallel line excluding it); otherwise the point of the line closest to
    ``opt`` or, in direction mode, the end of the feasible segment along ``opt``.
    """
    li = lines[k]
    dix, diy, pix, piy = li.direction_x, li.direction_y, li.point_x, li.point_y
    dot = pix * dix + piy * diy
    disc = dot * dot + radius * radius - (pix * pix + piy * piy)
    if not disc >= 0.0:  # the speed disk misses the line
        return False, pix, piy
    sq = math.sqrt(disc)
    t_left = -dot - sq
    t_right = -dot + sq
    for j in range(k):
        lj = lines[j]
        denom = dix * lj.direction_y - diy * lj.direction_x  # det(d_i, d_j)
        numer = lj.direction_x * (piy - lj.point_y) - lj.direction_y * (pix - lj.point_x)
        if math.fabs(denom) <= RVO_EPSILON:  # parallel: line i is either all in or all out of line j
            if numer < 0.0:
                return False, pix, piy
            continue
        t = numer / denom
        if denom > 0.0:  # line j bounds line i on the right
            t_right = minimum(t_right, t)
        else:
            t_left = maximum(t_left, t)
        if t_left > t_right:
            return False, pix, piy
    if direction_opt:
        t = t_right if opt_x * dix + opt_y * diy > 0.0 else t_left
    else:
        t = minimum(maximum(dix * (opt_x - pix) + diy * (opt_y - piy), t_left), t_right)
    return True, pix + t * dix, piy + t * diy


@kernel
def linear_program2(
    lines: np.ndarray, n: int, radius: float, opt_x: float, opt_y: float, direction_opt: bool
) -> tuple[float, float, int]:
    """Incremental 2-D LP over lines ``0 .. n - 1``: each line the current result violates is solved with
    :func:`linear_program1`. Returns ``(x, y, fail)``: the result and the first failing line (the result is
    then the last feasible one), or ``n`` on success."""
    if direction_opt:  # opt is a unit direction: start at the disk's edge along it
        rx, ry = opt_x * radius, opt_y * radius
    else:
        sq = opt_x * opt_x + opt_y * opt_y
        if sq > radius * radius:
            norm = math.sqrt(sq)
            rx, ry = opt_x / norm * radius, opt_y / norm * radius
        else:
            rx, ry = opt_x, opt_y
    for i in range(n):
        if _penetration(lines[i], rx, ry) > 0.0:
            ok, cx, cy = linear_program1(lines, i, radius, opt_x, opt_y, direction_opt)
            if not ok:
                return rx, ry, i
            rx, ry = cx, cy
    return rx, ry, n


@kernel
def linear_program3(
    lines: np.ndarray,
    n: int,
    n_obst: int,
    begin: int,
    radius: float,
    rx: float,
    ry: float,
    proj: np.ndarray,
) -> tuple[float, float]:
    """Minimise the largest penetration of lines ``begin .. n - 1`` (agent lines), keeping the ``n_obst``
    obstacle lines hard, starting from LP2's last feasible result ``(rx, ry)``.

    A line violated by more than the current distance is handled by LP2 in direction mode on the obstacle
    lines plus the bisectors of the agent lines before it with it, optimising along its inward normal; a
    failure of that LP2 (floating-point only) keeps the previous result. ``proj`` is a scratch buffer of at
    least ``n`` lines."""
    dist = 0.0
    for i in range(begin, n):
        li = lines[i]
        if not _penetration(li, rx, ry) > dist:
            continue
        dix, diy, pix, piy = li.direction_x, li.direction_y, li.point_x, li.point_y
        for j in range(n_obst):
            copy(lines, j, proj, j)
        m = n_obst
        for j in range(n_obst, i):
            lj = lines[j]
            djx, djy, pjx, pjy = lj.direction_x, lj.direction_y, lj.point_x, lj.point_y
            det = dix * djy - diy * djx
            if math.fabs(det) <= RVO_EPSILON:
                if dix * djx + diy * djy > 0.0:  # same direction: no bisector
                    continue
                bpx, bpy = 0.5 * (pix + pjx), 0.5 * (piy + pjy)
            else:
                t = (djx * (piy - pjy) - djy * (pix - pjx)) / det
                bpx, bpy = pix + t * dix, piy + t * diy
            bdx, bdy = unit(djx - dix, djy - diy)
            store(proj, m, Line(bpx, bpy, bdx, bdy))
            m += 1
        bx, by, fail = linear_program2(proj, m, radius, -diy, dix, True)
        if fail == m:
            rx, ry = bx, by
        dist = _penetration(li, rx, ry)
    return rx, ry
