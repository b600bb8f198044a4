"""One agent's new velocity (RVO2's ``Agent::computeNeighbors`` + ``computeNewVelocity``) and the batch loop.

Agent i's new velocity depends only on its own preferred velocity and max speed and on everyone's positions,
velocities and radii, so one call over a batch equals RVO2's ``doStep`` velocity computation in every
environment, and each agent's result is independent of the batch it is computed in.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from crowdsim.orca.geometry import kernel
from crowdsim.orca.linear_programs import linear_program2, linear_program3
from crowdsim.orca.lines import LINE_DTYPE, agent_line, covered, obstacle_line, store
from crowdsim.orca.neighbors import agent_neighbors, obstacle_neighbors

__all__ = [
    "PARALLEL_MIN_AGENTS",
    "agent_velocity",
    "new_velocities",
    "orca_lines_of",
    "threads_for",
    "env_velocities",
    "work_buffers",
]


@kernel
def work_buffers(n_vertices: int, k_max: int):
    """Work buffers of one agent's computation, for ``n_vertices`` obstacle vertices and ``k_max`` agent
    neighbours (reused from agent to agent)."""
    n_lines = n_vertices + k_max
    return (
        np.empty(n_lines, LINE_DTYPE),  # the agent's ORCA lines
        np.empty(n_lines, LINE_DTYPE),  # LP3's projected lines
        np.empty(max(n_vertices, 1), np.int64),  # obstacle neighbour ids
        np.empty(max(n_vertices, 1), np.float64),  # their distances
        np.empty(max(n_vertices, 1), np.int64),  # tree traversal stack
        np.empty(k_max, np.int64),  # agent neighbour ids
        np.empty(k_max, np.float64),  # their distances
    )


@kernel
def agent_velocity(
    b: int,
    i: int,
    pos: np.ndarray,
    vel: np.ndarray,
    pref: np.ndarray,
    rad: np.ndarray,
    vmax: np.ndarray,
    seen: np.ndarray,
    obst: tuple,
    params: tuple,
    buffers: tuple,
) -> tuple[float, float, int, int, int]:
    """New velocity of agent i of environment b; returns ``(vx, vy, n_lines, n_obstacle_lines, lp2_fail)``
    and leaves the agent's ORCA lines (obstacle lines first) in ``buffers[0]``."""
    verts, nxt, prv, ud, convex, tree_left, tree_right, root = obst
    inv_tau, inv_dt, tau_obst, range_sq = params
    lines, proj, o_ids, o_dist, stack, a_ids, a_dist = buffers
    px, py, vx, vy, r = pos[b, i, 0], pos[b, i, 1], vel[b, i, 0], vel[b, i, 1], rad[b, i]
    n = 0
    if root >= 0:
        reach = tau_obst * vmax[b, i] + r
        n_cand = obstacle_neighbors(
            verts, nxt, tree_left, tree_right, root, px, py, reach * reach, o_ids, o_dist, stack
        )
        inv_t = 1.0 / tau_obst
        rt = r * inv_t
        for k in range(n_cand):
            v1 = o_ids[k]
            made, line = obstacle_line(v1, verts, nxt, prv, ud, convex, px, py, vx, vy, r, inv_t)
            if not made:
                continue
            v2 = nxt[v1]
            a1x, a1y = inv_t * (verts[v1, 0] - px), inv_t * (verts[v1, 1] - py)
            a2x, a2y = inv_t * (verts[v2, 0] - px), inv_t * (verts[v2, 1] - py)
            if not covered(lines, n, a1x, a1y, a2x, a2y, rt):
                store(lines, n, line)
                n += 1
    n_obst = n
    n_agents = agent_neighbors(pos[b], seen[b], i, range_sq, a_ids, a_dist)
    for k in range(n_agents):
        j = a_ids[k]
        line = agent_line(
            px, py, vx, vy, r, pos[b, j, 0], pos[b, j, 1], vel[b, j, 0], vel[b, j, 1], rad[b, j], j > i,
            inv_tau, inv_dt,
        )  # fmt: skip
        store(lines, n, line)
        n += 1
    speed = vmax[b, i]
    rx, ry, fail = linear_program2(lines, n, speed, pref[b, i, 0], pref[b, i, 1], False)
    if fail < n:
        rx, ry = linear_program3(lines, n, n_obst, fail, speed, rx, ry, proj)
    # Deliberate addition: a line through the disk's edge makes LP1 take the square root of a rounded
    # discriminant, which can put the result ~sqrt(eps) outside the disk (1.5e-8 m/s at max speed 0, found by
    # the fuzz test); bring such results back to the speed limit. Ordinary rounding (ulps) is left alone.
    sq = rx * rx + ry * ry
    limit = speed * (1.0 + 1e-12) + 1e-12
    if sq > limit * limit:
        norm = math.sqrt(sq)
        rx, ry = rx / norm * speed, ry / norm * speed
    return rx, ry, n, n_obst, fail


#: batches of at least this many agents (B x N) are split over numba's threads when it has more than one
PARALLEL_MIN_AGENTS = 2048


def threads_for(n_agents: int) -> int:
    """The ``threads`` argument of :func:`new_velocities` for a batch of ``n_agents`` agents: numba's thread
    count for large batches (``numba.set_num_threads``), else 1 (asking numba costs a small batch's time)."""
    return numba.get_num_threads() if n_agents >= PARALLEL_MIN_AGENTS else 1


@kernel(inline="always")
def env_velocities(b, pos, vel, pref, rad, vmax, present, seen, update, obst, params, buffers, out) -> None:
    """:func:`new_velocities` for environment b."""
    for i in range(pos.shape[1]):
        if not present[b, i]:
            out[b, i, 0] = 0.0
            out[b, i, 1] = 0.0
        elif update[b, i]:
            vx, vy, _, _, _ = agent_velocity(b, i, pos, vel, pref, rad, vmax, seen, obst, params, buffers)
            out[b, i, 0] = vx
            out[b, i, 1] = vy
        else:
            out[b, i, 0] = vel[b, i, 0]
            out[b, i, 1] = vel[b, i, 1]


@kernel(parallel=True)
def _threaded_velocities(
    pos, vel, pref, rad, vmax, present, seen, update, obst, params, k_max, threads, out
) -> None:  # fmt: skip
    """:func:`new_velocities` with the environments split in one contiguous block per thread (each with its
    own work buffers); every agent's result is the one the serial loop computes."""
    n_envs = pos.shape[0]
    n_blocks = min(threads, n_envs)
    for block in numba.prange(n_blocks):
        buffers = work_buffers(obst[0].shape[0], k_max)
        for b in range(block * n_envs // n_blocks, (block + 1) * n_envs // n_blocks):
            env_velocities(b, pos, vel, pref, rad, vmax, present, seen, update, obst, params, buffers, out)


@kernel
def new_velocities(
    pos: np.ndarray,
    vel: np.ndarray,
    pref: np.ndarray,
    rad: np.ndarray,
    vmax: np.ndarray,
    present: np.ndarray,
    seen: np.ndarray,
    update: np.ndarray,
    obst: tuple,
    params: tuple,
    k_max: int,
    out: np.ndarray,
    threads: int = 1,
) -> None:
    """Fill ``out`` (B, N, 2): updated agents' ORCA velocities, other present agents' input velocities,
    absent agents 0. Batches of :data:`PARALLEL_MIN_AGENTS` agents or more are split over ``threads``
    threads (callers pass :func:`threads_for`: a compiled function that asked numba itself could not be
    cached), with the same results.

    Large batches take the parallel kernel even on one thread: numba's code for a parallel loop's body runs
    the same arithmetic about 1.5x faster than the plain loop (B = 512: 1.05 ms against 1.57 ms; compiling the
    plain loop with numba's non-aliasing flag or inlining the agent's solve did not close the gap). Small
    batches keep the plain loop, whose call does not wake numba's thread team."""
    if pos.shape[0] * pos.shape[1] >= PARALLEL_MIN_AGENTS:
        _threaded_velocities(
            pos, vel, pref, rad, vmax, present, seen, update, obst, params, k_max, threads, out
        )
        return
    buffers = work_buffers(obst[0].shape[0], k_max)
    for b in range(pos.shape[0]):
        env_velocities(b, pos, vel, pref, rad, vmax, present, seen, update, obst, params, buffers, out)


@kernel
def orca_lines_of(
    rows: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    pref: np.ndarray,
    rad: np.ndarray,
    vmax: np.ndarray,
    seen: np.ndarray,
    obst: tuple,
    params: tuple,
    k_max: int,
    lines_out: np.ndarray,
    counts: np.ndarray,
    velocities: np.ndarray,
) -> None:
    """Diagnostics: for each flat row ``b * N + i``, its lines (``lines_out[r, :n]``), ``counts[r] = (n,
    n_obstacle_lines, lp2_fail)`` and its new velocity."""
    buffers = work_buffers(obst[0].shape[0], k_max)
    n_agents = pos.shape[1]
    for r in range(rows.shape[0]):
        b, i = rows[r] // n_agents, rows[r] % n_agents
        vx, vy, n, n_obst, fail = agent_velocity(b, i, pos, vel, pref, rad, vmax, seen, obst, params, buffers)
        for k in range(n):
            lines_out[r, k] = buffers[0][k]
        counts[r, 0], counts[r, 1], counts[r, 2] = n, n_obst, fail
        velocities[r, 0], velocities[r, 1] = vx, vy
