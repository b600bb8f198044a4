"""CrowdNav's per-step episode rules (``crowd_sim.py::step``), compiled, for every environment of a batch.

For each active environment: the swept robot-human collision check (closest approach over the step, with the
humans' previous velocities and the robot's new one), the goal test on the robot's next position, the timeout
(checked first), the discomfort penalty, the reward, and the number of overlapping human pairs (CrowdNav only
logs these). Outcome codes index :data:`OUTCOMES`.
"""

from __future__ import annotations

import math

import numpy as np

from crowdsim.compiled import compiled

__all__ = ["OUTCOMES", "RUNNING", "SUCCESS", "COLLISION", "TIMEOUT", "judge_env", "judge_step"]

OUTCOMES = ("running", "success", "collision", "timeout")
RUNNING, SUCCESS, COLLISION, TIMEOUT = range(4)


@compiled(error_model="numpy")
def _closest_approach(sx: float, sy: float, ex: float, ey: float) -> float:
    """Distance from the origin to the segment start -> end (CrowdNav's ``point_to_segment_dist``)."""
    gx, gy = ex - sx, ey - sy
    length_sq = gx * gx + gy * gy
    t = -(sx * gx + sy * gy) / length_sq if length_sq > 0 else 0.0
    t = min(max(t, 0.0), 1.0)
    return math.hypot(sx + t * gx, sy + t * gy)


@compiled(error_model="numpy", inline="always")
def judge_env(
    b, positions, velocities, radii, robot_goals, new_vel, time, active, hit_obstacle, dt, timeout_at,
    discomfort_dist, discomfort_factor, scale_by_dt, success_reward, collision_penalty, move, outcome, hit_human,
    discomfort, min_dist, rewards, overlaps,
) -> None:  # fmt: skip
    """:func:`judge_step` for environment ``b`` alone (its loop body), for a step that runs each environment's
    whole step in turn (arguments as :func:`judge_step`'s). Each output is written once, after the branches,
    with no early return: the form checked inside numba's parallel loop, which inlines it."""
    n_agents = positions.shape[1]
    dmin = math.inf
    rx, ry, r0 = positions[b, 0, 0], positions[b, 0, 1], radii[b, 0]
    vx, vy = new_vel[b, 0, 0], new_vel[b, 0, 1]
    for j in range(1, n_agents):
        sx, sy = positions[b, j, 0] - rx, positions[b, j, 1] - ry
        ex = sx + (velocities[b, j, 0] - vx) * dt
        ey = sy + (velocities[b, j, 1] - vy) * dt
        gap = _closest_approach(sx, sy, ex, ey) - radii[b, j] - r0
        dmin = min(dmin, gap)
    count = 0
    for i in range(1, n_agents):
        for j in range(i + 1, n_agents):
            dx, dy = positions[b, i, 0] - positions[b, j, 0], positions[b, i, 1] - positions[b, j, 1]
            count += math.hypot(dx, dy) < radii[b, i] + radii[b, j]
    code, reward, uneasy = RUNNING, 0.0, False
    if active[b]:
        nx, ny = rx + vx * dt, ry + vy * dt
        reached = math.hypot(nx - robot_goals[b, 0], ny - robot_goals[b, 1]) < r0
        if time[b] >= timeout_at:
            code = TIMEOUT
        elif dmin < 0 or hit_obstacle[b]:
            code, reward = COLLISION, collision_penalty
        elif reached:
            code, reward = SUCCESS, success_reward
        elif dmin < discomfort_dist:
            uneasy = True
            penalty = (dmin - discomfort_dist) * discomfort_factor
            reward = penalty * dt if scale_by_dt else penalty
    overlaps[b] = count
    min_dist[b] = dmin
    hit_human[b] = dmin < 0
    outcome[b] = code
    rewards[b] = reward
    discomfort[b] = uneasy
    if move and active[b]:
        for i in range(n_agents):
            for k in range(2):
                positions[b, i, k] = positions[b, i, k] + new_vel[b, i, k] * dt
                velocities[b, i, k] = new_vel[b, i, k]
        time[b] = time[b] + dt


@compiled(error_model="numpy")
def judge_step(
    positions: np.ndarray,
    velocities: np.ndarray,
    radii: np.ndarray,
    robot_goals: np.ndarray,
    new_vel: np.ndarray,
    time: np.ndarray,
    active: np.ndarray,
    hit_obstacle: np.ndarray,
    dt: float,
    timeout_at: float,
    discomfort_dist: float,
    discomfort_factor: float,
    scale_by_dt: bool,
    success_reward: float,
    collision_penalty: float,
    move: bool,
    outcome: np.ndarray,
    hit_human: np.ndarray,
    discomfort: np.ndarray,
    min_dist: np.ndarray,
    rewards: np.ndarray,
    overlaps: np.ndarray,
) -> None:
    """Judge one step of every active env before anyone moves (arrays (B, 1 + n, ...), robot first, ``new_vel``
    the step's velocities); writes ``outcome``, ``hit_human``, ``discomfort``, ``min_dist``, ``rewards`` and
    ``overlaps`` (B,). With ``move``, every active env then moves (``p <- p + v dt``, velocities set, time
    advanced), also on terminal steps (CrowdNav).

    The discomfort penalty is ``(d - discomfort_dist) * discomfort_factor``, times ``dt`` when ``scale_by_dt``
    (CrowdNav's code; the paper's eq. 1 has no dt). Inactive envs get RUNNING and reward 0."""
    for b in range(positions.shape[0]):
        judge_env(
            b, positions, velocities, radii, robot_goals, new_vel, time, active, hit_obstacle, dt, timeout_at,
            discomfort_dist, discomfort_factor, scale_by_dt, success_reward, collision_penalty, move, outcome,
            hit_human, discomfort, min_dist, rewards, overlaps,
        )  # fmt: skip
