"""ORCA lines: the half-planes of permitted velocities that agents and obstacle edges impose.

A :class:`Line` is RVO2's ``Line {point, direction}`` with a unit direction; the **permitted half-plane is on
the left of the direction**: velocity u satisfies it iff ``det(direction, point - u) <= 0`` (that determinant
is the signed penetration). Kernels store lines in arrays of :data:`LINE_DTYPE` records.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from crowdsim.orca.geometry import RVO_EPSILON, kernel, maximum, unit

__all__ = ["LINE_DTYPE", "Line", "agent_line", "obstacle_line", "covered"]


class Line(NamedTuple):
    """An ORCA line: ``point`` on it and its unit ``direction``; permitted velocities lie on its left."""

    point_x: float
    point_y: float
    direction_x: float
    direction_y: float


#: record layout of a line in the kernels' line buffers (same fields as :class:`Line`)
LINE_DTYPE = np.dtype([(name, np.float64) for name in Line._fields])


@kernel(inline="always")
def store(lines: np.ndarray, k: int, line: Line) -> None:
    """Write ``line`` into record ``k`` of a :data:`LINE_DTYPE` buffer."""
    rec = lines[k]
    rec.point_x = line.point_x
    rec.point_y = line.point_y
    rec.direction_x = line.direction_x
    rec.direction_y = line.direction_y


@kernel(inline="always")
def copy(src: np.ndarray, i: int, dst: np.ndarray, k: int) -> None:
    """Copy record ``i`` of ``src`` into record ``k`` of ``dst``."""
    a, b = src[i], dst[k]
    b.point_x = a.point_x
    b.point_y = a.point_y
    b.direction_x = a.direction_x
    b.direction_y = a.direction_y


@kernel
def agent_line(
    px: float,
    py: float,
    vx: float,
    vy: float,
    r: float,
    opx: float,
    opy: float,
    ovx: float,
    ovy: float,
    orad: float,
    other_after: bool,
    inv_tau: float,
    inv_dt: float,
) -> Line:
    """ORCA line of agent (p, v, r) against agent (op, ov, orad), with half the responsibility.

    The relative velocity is projected on the truncated velocity obstacle: on the cut-off circle at time
    ``1 / inv_tau``, or on the left or right leg (an exactly head-on pair, det == 0, takes the right leg, so
    both swerve to their own right); when already overlapping, on the cut-off circle of time ``1 / inv_dt``
    (separate within one step). The line passes through ``v + u / 2`` for the smallest change u that leaves
    the obstacle. Swapping the two agents negates u and the direction exactly.

    Where RVO2 divides by zero (coincident agents with equal velocities, or ``v_rel == p_rel * inv_dt``) the
    pair is pushed apart along ``-p_rel``, or along -x / +x by agent order (``other_after``) when
    ``p_rel == 0`` too.
    """
    rpx, rpy = opx - px, opy - py  # p_B - p_A
    rvx, rvy = vx - ovx, vy - ovy  # v_A - v_B
    dist_sq = rpx * rpx + rpy * rpy
    comb = r + orad
    comb_sq = comb * comb
    free = dist_sq > comb_sq
    inv_t = inv_tau if free else inv_dt
    # w: from the cut-off centre (p / tau, or p / dt when overlapping) to the relative velocity
    wx = rvx - inv_t * rpx
    wy = rvy - inv_t * rpy
    w_sq = wx * wx + wy * wy
    w_dot_p = wx * rpx + wy * rpy
    on_circle = (w_dot_p < 0.0 and w_dot_p * w_dot_p > comb_sq * w_sq) or not free
    left = rpx * wy - rpy * wx > 0.0  # det(p, w) > 0: left leg
    w_len = math.sqrt(w_sq)
    u_len = comb * inv_t - w_len
    if w_len == 0.0:
        fx, fy = unit(-rpx, -rpy)
        if not dist_sq > 0.0:
            fx = -1.0 if other_after else 1.0
        wx, wy, w_len = fx, fy, 1.0
    wx /= w_len  # unit w
    wy /= w_len

    leg = math.sqrt(maximum(dist_sq - comb_sq, 0.0)) * (1.0 if left else -1.0)  # signed leg length
    ds = dist_sq if free else 1.0
    lx = (rpx * leg - rpy * comb) / ds
    ly = (rpx * comb + rpy * leg) / ds
    dot2 = rvx * lx + rvy * ly
    # exact 0/1 blends of both branches (the values of the branch not taken are finite)
    on = 1.0 if on_circle else 0.0
    off = 1.0 - on
    dirx = wy * on + lx * off
    diry = -(wx * on) + ly * off
    # u: circle u_len * unit(w); leg (v_rel . d) d - v_rel
    ux = (dot2 * lx - rvx) * off + (u_len * wx) * on
    uy = (dot2 * ly - rvy) * off + (u_len * wy) * on
    return Line(vx + 0.5 * ux, vy + 0.5 * uy, dirx, diry)


@kernel(inline="always")
def _sq_norm(x: float, y: float) -> float:
    return x * x + y * y


@kernel
def covered(lines: np.ndarray, n: int, a1x: float, a1y: float, a2x: float, a2y: float, rt: float) -> bool:
    """Whether both cut-off endpoints ``a1``, ``a2`` of an obstacle edge lie at least ``rt`` beyond one of the
    first ``n`` lines: the edge's velocity obstacle is then already covered (RVO2's ``alreadyCovered``)."""
    for j in range(n):
        ln = lines[j]
        c1 = (a1x - ln.point_x) * ln.direction_y - (a1y - ln.point_y) * ln.direction_x
        c2 = (a2x - ln.point_x) * ln.direction_y - (a2y - ln.point_y) * ln.direction_x
        if c1 - rt >= -RVO_EPSILON and c2 - rt >= -RVO_EPSILON:
            return True
    return False


@kernel
def obstacle_line(
    v1: int,
    verts: np.ndarray,
    nxt: np.ndarray,
    prv: np.ndarray,
    ud: np.ndarray,
    convex: np.ndarray,
    px: float,
    py: float,
    vx: float,
    vy: float,
    r: float,
    inv_t: float,
) -> tuple[bool, Line]:
    """ORCA line (full responsibility) of an agent against the obstacle edge starting at vertex ``v1``.

    Returns ``(made, line)``; ``made`` is False where RVO2 ignores the edge (a non-convex vertex seen
    obliquely, a collision with a non-convex vertex, or a cut-off on a "foreign" leg). A collision gives a
    line through velocity 0; otherwise the velocity is projected on the cut-off circles or segment, or the
    legs (both from one vertex when the edge is seen obliquely).
    """
    v2 = nxt[v1]
    r1x, r1y = verts[v1, 0] - px, verts[v1, 1] - py
    r2x, r2y = verts[v2, 0] - px, verts[v2, 1] - py
    d1x, d1y = ud[v1, 0], ud[v1, 1]
    rsq = r * r
    d_sq1 = r1x * r1x + r1y * r1y
    d_sq2 = r2x * r2x + r2y * r2y
    ovx, ovy = verts[v2, 0] - verts[v1, 0], verts[v2, 1] - verts[v1, 1]  # edge vector
    s = -(r1x * ovx + r1y * ovy) / (ovx * ovx + ovy * ovy)
    lnx, lny = -r1x - s * ovx, -r1y - s * ovy
    d_sq_line = lnx * lnx + lny * lny

    # Collisions: a line through velocity 0.
    if s < 0.0 and d_sq1 <= rsq:  # with the left vertex
        cx, cy = unit(-r1y, r1x)
        return bool(convex[v1]), Line(0.0, 0.0, cx, cy)
    if s > 1.0 and d_sq2 <= rsq:  # with the right vertex
        cx, cy = unit(-r2y, r2x)
        return bool(convex[v2]) and r2x * ud[v2, 1] - r2y * ud[v2, 0] >= 0.0, Line(0.0, 0.0, cx, cy)
    if 0.0 <= s <= 1.0 and d_sq_line <= rsq:  # with the segment
        return True, Line(0.0, 0.0, -d1x, -d1y)

    # No collision: legs, possibly both from one vertex (oblique view).
    ob_left = s < 0.0 and d_sq_line <= rsq
    ob_right = s > 1.0 and d_sq_line <= rsq
    if (ob_left and not convex[v1]) or (ob_right and not convex[v2]):
        return False, Line(0.0, 0.0, 1.0, 0.0)
    same = ob_left or ob_right
    o1 = v2 if ob_right else v1
    o2 = v1 if ob_left else v2
    q1x, q1y = (r2x, r2y) if ob_right else (r1x, r1y)
    q2x, q2y = (r1x, r1y) if ob_left else (r2x, r2y)
    q1s, q2s = q1x * q1x + q1y * q1y, q2x * q2x + q2y * q2y
    leg1 = math.sqrt(maximum(q1s - rsq, 0.0))
    leg2 = math.sqrt(maximum(q2s - rsq, 0.0))
    q1s = q1s if q1s > 0.0 else 1.0
    q2s = q2s if q2s > 0.0 else 1.0
    if convex[o1]:
        llx, lly = (q1x * leg1 - q1y * r) / q1s, (q1x * r + q1y * leg1) / q1s
    else:
        llx, lly = -d1x, -d1y
    if convex[o2]:
        rlx, rly = (q2x * leg2 + q2y * r) / q2s, (-q2x * r + q2y * leg2) / q2s
    else:
        rlx, rly = d1x, d1y
    # Legs never point into a neighbouring edge at a convex vertex: use that edge ("foreign" leg).
    pdx, pdy = ud[prv[o1], 0], ud[prv[o1], 1]
    foreign_l = bool(convex[o1]) and llx * -pdy - lly * -pdx >= 0.0
    if foreign_l:
        llx, lly = -pdx, -pdy
    o2dx, o2dy = ud[o2, 0], ud[o2, 1]
    foreign_r = bool(convex[o2]) and rlx * o2dy - rly * o2dx <= 0.0
    if foreign_r:
        rlx, rly = o2dx, o2dy

    lcx, lcy = inv_t * q1x, inv_t * q1y  # cut-off centres (vertex - position) / tau_obst
    rcx, rcy = inv_t * q2x, inv_t * q2y
    cvx, cvy = rcx - lcx, rcy - lcy
    wlx, wly = vx - lcx, vy - lcy
    wrx, wry = vx - rcx, vy - rcy
    if same:
        t = 0.5
    else:
        den = cvx * cvx + cvy * cvy
        t = (wlx * cvx + wly * cvy) / den if den != 0.0 else 0.0
    t_l = wlx * llx + wly * lly
    t_r = wrx * rlx + wry * rly
    off = r * inv_t
    if (t < 0.0 and t_l < 0.0) or (same and t_l < 0.0 and t_r < 0.0):  # left cut-off circle
        ucx, ucy = unit(wlx, wly)
        return True, Line(lcx + off * ucx, lcy + off * ucy, ucy, -ucx)
    if t > 1.0 and t_r < 0.0:  # right cut-off circle
        ucx, ucy = unit(wrx, wry)
        return True, Line(rcx + off * ucx, rcy + off * ucy, ucy, -ucx)
    inf = math.inf
    dc = inf if (t < 0.0 or t > 1.0 or same) else _sq_norm(wlx - t * cvx, wly - t * cvy)
    dl = inf if t_l < 0.0 else _sq_norm(wlx - t_l * llx, wly - t_l * lly)
    dr = inf if t_r < 0.0 else _sq_norm(wrx - t_r * rlx, wry - t_r * rly)
    if dc <= dl and dc <= dr:  # the cut-off segment
        ndx, ndy = -ud[o1, 0], -ud[o1, 1]
        return True, Line(lcx + off * -ndy, lcy + off * ndx, ndx, ndy)
    if dl <= dr:  # the left leg
        return not foreign_l, Line(lcx + off * -lly, lcy + off * llx, llx, lly)
    return not foreign_r, Line(rcx + off * rly, rcy + off * -rlx, -rlx, -rly)  # the right leg
