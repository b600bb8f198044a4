"""Rule-based robot policies with SB3's ``predict`` interface, computed from the observation alone.

Both work on one observation or a batch and need nothing from the simulator, so they run unchanged on a
real robot's observations (or as the shield's fallback).
"""

from __future__ import annotations

import numba
import numpy as np

from crowdsim import orca
from crowdsim.compiled import compiled
from crowdsim.observation import HumanColumn, RobotColumn, as_batch, finite_rows
from crowdsim.orca.agent import PARALLEL_MIN_AGENTS, agent_velocity, new_velocities, threads_for, work_buffers
from crowdsim.orca.obstacle_tree import ring_and_tree

#: CrowdNav's ORCA padding of every radius (``crowd_sim/envs/policy/orca.py``), for robot and humans alike
ORCA_RADIUS_PADDING = 0.01


class LinearPolicy:
    """Straight to the goal at the preferred speed (CrowdNav's ``linear`` policy), whatever the crowd."""

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs, single = as_batch(observation, np.float64)
        dg = obs["robot"][:, RobotColumn.GOAL_DISTANCE]
        # the goal frame's x axis points at the goal: full speed along it, stop if already there
        actions = np.zeros((len(dg), 2), dtype=np.float32)
        actions[:, 0] = np.where(np.isfinite(dg) & (dg > 1e-9), 1.0, 0.0)
        return (actions[0] if single else actions), None


class ORCAPolicy:
    """CrowdNav's robot ORCA: one ORCA step with the humans' preferred velocities set to zero.

    The robot's radius and every human's are padded by 0.01 m + ``safety_space`` as in CrowdNav's
    ``policy/orca.py``; the robot's max speed is its v_pref, the humans' ``human_max_speed``.  Obstacle edges
    in the observation (extra scenarios) become two-sided ORCA segments.

    Fails safe: a row whose observation is not finite, or has a negative radius or v_pref, gets the zero action
    (stop) instead of a plan, and ``last_unplanned`` records which rows that happened to. An empty batch gives
    an empty (0, 2) action array.

    :param safety_space: extra clearance added to every radius (CrowdNav trains its invisible robot with 0.15).
    :param time_step: the simulator step ORCA plans for (s).
    :param neighbor_dist: ORCA neighbour distance (m).
    :param max_neighbors: ORCA neighbour cap.
    :param time_horizon: ORCA time horizon for agents (s).
    :param time_horizon_obst: ORCA time horizon for obstacles (s).
    :param human_max_speed: max speed assumed for humans (CrowdNav: 1 m/s).
    """

    def __init__(
        self,
        safety_space: float = 0.0,
        time_step: float = 0.25,
        neighbor_dist: float = 10.0,
        max_neighbors: int = 10,
        time_horizon: float = 5.0,
        time_horizon_obst: float = 5.0,
        human_max_speed: float = 1.0,
    ) -> None:
        if safety_space < 0 or time_step <= 0 or time_horizon <= 0 or time_horizon_obst <= 0:
            raise ValueError("safety_space must be >= 0 and time_step / time horizons > 0")
        if not (np.isfinite(human_max_speed) and human_max_speed >= 0):
            raise ValueError(f"human_max_speed must be finite and >= 0, got {human_max_speed}")
        # the remaining settings are checked here too (and cached): predict need not check them again
        orca.kernel_settings(time_step, time_horizon, neighbor_dist, max_neighbors, time_horizon_obst)
        self.safety_space = float(safety_space)
        self.time_step = float(time_step)
        self.neighbor_dist = float(neighbor_dist)
        self.max_neighbors = int(max_neighbors)
        self.time_horizon = float(time_horizon)
        self.time_horizon_obst = float(time_horizon_obst)
        self.human_max_speed = float(human_max_speed)
        self.last_unplanned = np.zeros(0, dtype=bool)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs, single = as_batch(observation, np.float64)
        robot, humans, mask = obs["robot"], obs["humans"], obs["mask"]
        ok = finite_rows(obs) & _physical_rows(robot, humans, mask)
        if "obstacles" not in obs or not (obs["obstacle_mask"] > 0.5).any():
            # one compiled call; the settings were checked at construction, the rows just now
            params, max_neighbors = orca.kernel_settings(**self._orca_settings())
            pad = ORCA_RADIUS_PADDING + self.safety_space
            settings = (pad, self.human_max_speed, params, max_neighbors, _NO_OBSTACLES)
            problem = (robot, humans, mask, ok, *settings)
            n_agents = robot.shape[0] * (1 + humans.shape[1])
            if n_agents >= PARALLEL_MIN_AGENTS:
                actions = _free_robot_actions_batched(*problem, threads_for(n_agents))
            else:
                actions = _free_robot_actions(*problem)
        else:
            safe = obs if ok.all() else {k: np.where(_row_mask(ok, v), v, 0.0) for k, v in obs.items()}
            actions = _to_actions(self._plan(safe), safe["robot"], ok)
        self.last_unplanned = ~ok
        return (actions[0] if single else actions), None

    def _plan(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Robot velocities of rows whose observation holds obstacle edges."""
        pad = ORCA_RADIUS_PADDING + self.safety_space
        positions, velocities, radii, pref, max_speeds, mask = _robot_problem(
            obs["robot"], obs["humans"], obs["mask"], pad, self.human_max_speed
        )
        args = (positions, velocities, radii, pref, max_speeds)
        return self._plan_with_obstacles(obs, args, mask, self._orca_settings())

    def _orca_settings(self) -> dict:
        """The ORCA settings as :func:`crowdsim.orca.solve` and :func:`crowdsim.orca.kernel_settings` take them."""
        return dict(
            dt=self.time_step,
            time_horizon=self.time_horizon,
            neighbor_dist=self.neighbor_dist,
            max_neighbors=self.max_neighbors,
            time_horizon_obst=self.time_horizon_obst,
        )

    def _plan_with_obstacles(self, obs, args, mask, kwargs) -> np.ndarray:
        """Rows see a static map from different robot frames. Each row is moved by a rigid motion of its own
        (ORCA is invariant to it) into its map's canonical frame, so that its result depends on the map and
        not on the frame it was observed in, and on that row alone (the same in any batch). One compiled call
        builds every row's obstacle tree there and plans; the velocities are rotated back."""
        positions, velocities, radii, pref, max_speeds = args
        n_rows = len(positions)
        edges = obs["obstacles"].reshape(n_rows, -1, 2, 2)
        valid = obs["obstacle_mask"] > 0.5
        rotation, offset, segments = _canonical_frames(edges, valid)
        _check_segments(segments, valid)
        moved_pos = np.einsum("bij,bnj->bni", rotation, positions) + offset[:, None]
        moved_vel, moved_pref = (np.einsum("bij,bnj->bni", rotation, a) for a in (velocities, pref))
        params, max_neighbors = orca.kernel_settings(**kwargs)
        k_max = max(0, min(max_neighbors, positions.shape[1] - 1))
        problem = (moved_pos, moved_vel, moved_pref, radii, max_speeds, mask, segments, valid, params, k_max)
        n_agents = positions.shape[0] * positions.shape[1]
        if n_agents >= PARALLEL_MIN_AGENTS:
            result = _robot_velocities_in_maps_blocks(*problem, threads_for(n_agents))
        else:
            result = _robot_velocities_in_maps(*problem)
        return np.einsum("bji,bj->bi", rotation, result)  # back with the transpose


_NO_OBSTACLES = orca.obstacle_arrays(None)

#: decimals of the canonical map: the same map seen from different frames rounds to the same bytes
_CANONICAL_DECIMALS = 9


def _canonical_frames(edges: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row, the rigid motion ``x -> Q x + c`` that puts its first valid edge at the origin along +x, and
    the row's edges (B, E, 2, 2) in that frame, rounded so that the same map seen from another frame gives the
    same walls (rows without edges: the identity)."""
    rows = np.arange(len(edges))
    has_edges = valid.any(axis=1)
    first = edges[rows, np.argmax(valid, axis=1)]
    start, end = first[:, 0], first[:, 1]
    angle = -np.arctan2(end[:, 1] - start[:, 1], end[:, 0] - start[:, 0])
    cos, sin = np.cos(angle), np.sin(angle)
    rotation = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)
    rotation[~has_edges] = np.eye(2)
    offset = np.matmul(-rotation, start[..., None])[..., 0]
    offset[~has_edges] = 0.0
    canonical = np.round(
        np.einsum("bij,bekj->beki", rotation, edges) + offset[:, None, None], _CANONICAL_DECIMALS
    )
    return rotation, offset, canonical + 0.0  # + 0.0: no negative zeros


def _check_segments(segments: np.ndarray, valid: np.ndarray) -> None:
    """:meth:`crowdsim.orca.Obstacles.from_segments`' check of the rows' valid canonical walls: none of zero
    length (a rounded map can make one)."""
    degenerate = valid & (segments[:, :, 0] == segments[:, :, 1]).all(axis=-1)
    if degenerate.any():
        row, edge = np.argwhere(degenerate)[0]
        raise ValueError(f"obstacle edge {edge} of observation row {row} has zero length")


@compiled(inline="always")
def _robot_velocity_in_map(b, positions, velocities, pref, radii, max_speeds, present, segments, valid,
                           params, k_max, out):  # fmt: skip
    """Row b's robot (agent 0) ORCA velocity among its valid walls ``segments[b]`` (two-sided, in order, as
    :meth:`crowdsim.orca.Obstacles.from_segments` makes them) into ``out[b]``."""
    n_walls = 0
    points = np.empty((2 * segments.shape[1], 2))
    for e in range(segments.shape[1]):
        if valid[b, e]:
            points[2 * n_walls : 2 * n_walls + 2] = segments[b, e]  # the wall's start, then its end
            n_walls += 1
    obstacles = ring_and_tree(points[: 2 * n_walls], np.full(n_walls, 2, np.int64))
    buffers = work_buffers(obstacles[0].shape[0], k_max)
    vx, vy, _, _, _ = agent_velocity(
        b, 0, positions, velocities, pref, radii, max_speeds, present, obstacles, params, buffers
    )
    out[b, 0], out[b, 1] = vx, vy


@compiled
def _robot_velocities_in_maps(positions, velocities, pref, radii, max_speeds, present, segments, valid,
                              params, k_max):  # fmt: skip
    """The robot's ORCA velocity in each row, among that row's own walls, row by row."""
    out = np.zeros((positions.shape[0], 2))
    for b in range(positions.shape[0]):
        _robot_velocity_in_map(
            b, positions, velocities, pref, radii, max_speeds, present, segments, valid, params, k_max, out
        )
    return out


@compiled(parallel=True)
def _robot_velocities_in_maps_blocks(positions, velocities, pref, radii, max_speeds, present, segments, valid,
                                     params, k_max, threads):  # fmt: skip
    """:func:`_robot_velocities_in_maps` of a large batch: one contiguous block of rows per thread, in the
    parallel kernel's faster code (see :func:`crowdsim.orca.agent.new_velocities`); the same results."""
    n_rows = positions.shape[0]
    out = np.zeros((n_rows, 2))
    n_blocks = min(threads, n_rows)
    for block in numba.prange(n_blocks):
        for b in range(block * n_rows // n_blocks, (block + 1) * n_rows // n_blocks):
            _robot_velocity_in_map(
                b, positions, velocities, pref, radii, max_speeds, present, segments, valid, params, k_max, out
            )  # fmt: skip
    return out


@compiled
def _robot_problem(robot, humans, mask, pad, human_max_speed):
    """The ORCA problem of the robot (agent 0) in its goal frame: positions, velocities, padded radii,
    preferred velocities (the goal vector, normalised beyond 1 m; humans' 0), max speeds and presence. Only
    the robot is planned: its callers update agent 0 alone."""
    batch, n_humans = humans.shape[:2]
    positions = np.zeros((batch, 1 + n_humans, 2))
    velocities = np.zeros((batch, 1 + n_humans, 2))
    radii = np.empty((batch, 1 + n_humans))
    pref = np.zeros((batch, 1 + n_humans, 2))
    max_speeds = np.full((batch, 1 + n_humans), human_max_speed)
    present = np.ones((batch, 1 + n_humans), dtype=np.bool_)
    R, H = RobotColumn, HumanColumn
    for b in range(batch):
        velocities[b, 0, 0], velocities[b, 0, 1] = robot[b, R.VX], robot[b, R.VY]
        radii[b, 0] = robot[b, R.RADIUS] + pad
        max_speeds[b, 0] = robot[b, R.V_PREF]
        pref[b, 0, 0] = min(robot[b, R.GOAL_DISTANCE], 1.0)
        for j in range(n_humans):
            h = humans[b, j]
            positions[b, 1 + j, 0], positions[b, 1 + j, 1] = h[H.PX], h[H.PY]
            velocities[b, 1 + j, 0], velocities[b, 1 + j, 1] = h[H.VX], h[H.VY]
            radii[b, 1 + j] = h[H.RADIUS] + pad
            present[b, 1 + j] = mask[b, j] > 0.5
    return positions, velocities, radii, pref, max_speeds, present


@compiled
def _free_robot_actions(robot, humans, mask, ok, pad, human_max_speed, params, max_neighbors, no_obstacles):
    """The actions of rows without obstacles: :func:`_robot_problem`, the robot's ORCA velocity row by row
    and :func:`_to_actions` in one call (the rows that are not ``ok`` stop, as there)."""
    positions, velocities, radii, pref, max_speeds, present = _robot_problem(
        robot, humans, mask, pad, human_max_speed
    )
    buffers = work_buffers(0, max(0, min(max_neighbors, humans.shape[1])))
    velocity = np.zeros((robot.shape[0], 2))
    for b in range(robot.shape[0]):
        if ok[b] and robot[b, RobotColumn.V_PREF] > 0:
            velocity[b, 0], velocity[b, 1], _, _, _ = agent_velocity(
                b, 0, positions, velocities, pref, radii, max_speeds, present, no_obstacles, params, buffers
            )  # fmt: skip
    return _to_actions(velocity, robot, ok)


@compiled
def _free_robot_actions_batched(
    robot, humans, mask, ok, pad, human_max_speed, params, max_neighbors, no_obstacles, threads
):  # fmt: skip
    """:func:`_free_robot_actions` of a large batch, through the batch kernel (:func:`~crowdsim.orca.agent.
    new_velocities` with agent 0 updated: numba's threads and the parallel loop's faster code); the same
    actions. A kernel of its own, so that a single robot's decision never compiles the parallel one."""
    positions, velocities, radii, pref, max_speeds, present = _robot_problem(
        robot, humans, mask, pad, human_max_speed
    )
    update = np.zeros(present.shape, dtype=np.bool_)
    for b in range(robot.shape[0]):
        update[b, 0] = ok[b] and robot[b, RobotColumn.V_PREF] > 0
    out = np.empty_like(positions)
    k_max = max(0, min(max_neighbors, humans.shape[1]))
    new_velocities(
        positions, velocities, pref, radii, max_speeds, present, present, update, no_obstacles, params, k_max,
        out, threads,
    )  # fmt: skip
    return _to_actions(np.ascontiguousarray(out[:, 0]), robot, ok)


@compiled
def _physical_rows(robot, humans, mask):
    """Rows whose robot radius and v_pref and present humans' radii are not negative (NaN rows are left to
    :func:`~crowdsim.observation.finite_rows`)."""
    ok = np.ones(robot.shape[0], dtype=np.bool_)
    for b in range(robot.shape[0]):
        if robot[b, RobotColumn.RADIUS] < 0 or robot[b, RobotColumn.V_PREF] < 0:
            ok[b] = False
        for j in range(humans.shape[1]):
            if mask[b, j] > 0.5 and humans[b, j, HumanColumn.RADIUS] < 0:
                ok[b] = False
    return ok


@compiled
def _to_actions(velocities, robot, ok):
    """Robot velocities in units of its v_pref (float32); the zero action (stop) for rows not planned."""
    actions = np.zeros((velocities.shape[0], 2), dtype=np.float32)
    for b in range(velocities.shape[0]):
        v_pref = robot[b, RobotColumn.V_PREF]
        if ok[b] and v_pref > 0:
            actions[b, 0] = velocities[b, 0] / max(v_pref, 1e-12)
            actions[b, 1] = velocities[b, 1] / max(v_pref, 1e-12)
    return actions


def _row_mask(ok: np.ndarray, value: np.ndarray) -> np.ndarray:
    return ok.reshape((-1,) + (1,) * (value.ndim - 1))
