"""Rule-based robot policies with SB3's ``predict`` interface, computed from the observation alone.

Both work on one observation or a batch and need nothing from the simulator, so they run unchanged on a
real robot's observations (or as the shield's fallback).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from crowdsim import orca
from crowdsim.observation import HUMAN_DIM, ROBOT_DIM, finite_rows

#: CrowdNav's ORCA padding of every radius (``crowd_sim/envs/policy/orca.py``), for robot and humans alike
ORCA_RADIUS_PADDING = 0.01


def as_batch(observation: dict) -> tuple[dict[str, np.ndarray], bool]:
    """Validate a crowd observation and give it a batch axis; returns (batched obs, was_single)."""
    if not isinstance(observation, dict):
        raise TypeError(f"expected a dict crowd observation, got {type(observation).__name__}")
    missing = {"robot", "humans", "mask"} - set(observation)
    if missing:
        raise KeyError(f"crowd observation lacks key(s) {sorted(missing)}")
    robot = np.asarray(observation["robot"], dtype=np.float64)
    single = robot.ndim == 1
    batched = {key: np.asarray(value, dtype=np.float64) for key, value in observation.items()}
    if single:
        batched = {key: value[None] for key, value in batched.items()}
    robot, humans, mask = batched["robot"], batched["humans"], batched["mask"]
    if robot.ndim != 2 or robot.shape[1] != ROBOT_DIM:
        raise ValueError(
            f"observation['robot'] must have shape (B, {ROBOT_DIM}) or ({ROBOT_DIM},), got {robot.shape}"
        )
    if humans.ndim != 3 or humans.shape[2] != HUMAN_DIM or humans.shape[0] != robot.shape[0]:
        raise ValueError(f"observation['humans'] must have shape (B, n, {HUMAN_DIM}), got {humans.shape}")
    if mask.shape != humans.shape[:2]:
        raise ValueError(f"observation['mask'] must have shape {humans.shape[:2]}, got {mask.shape}")
    return batched, single


class LinearPolicy:
    """Straight to the goal at the preferred speed (CrowdNav's ``linear`` policy), whatever the crowd."""

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs, single = as_batch(observation)
        dg = obs["robot"][:, 0]
        # the goal frame's x axis points at the goal: full speed along it, stop if already there
        actions = np.zeros((len(dg), 2), dtype=np.float32)
        actions[:, 0] = np.where(np.isfinite(dg) & (dg > 1e-9), 1.0, 0.0)
        return (actions[0] if single else actions), None


class ORCAPolicy:
    """CrowdNav's robot ORCA: one ORCA step with the humans' preferred velocities set to zero.

    The robot's radius and every human's are padded by 0.01 m + ``safety_space`` as in CrowdNav's
    ``policy/orca.py``; the robot's max speed is its v_pref, the humans' ``human_max_speed``.  Obstacle edges
    in the observation (extra scenarios) become two-sided ORCA segments.

    Fails safe: a row whose observation is not finite gets the zero action (stop) instead of a plan, and
    ``last_unplanned`` records which rows that happened to.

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
        self.safety_space = float(safety_space)
        self.time_step = float(time_step)
        self.neighbor_dist = float(neighbor_dist)
        self.max_neighbors = int(max_neighbors)
        self.time_horizon = float(time_horizon)
        self.time_horizon_obst = float(time_horizon_obst)
        self.human_max_speed = float(human_max_speed)
        self.last_unplanned = np.zeros(0, dtype=bool)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs, single = as_batch(observation)
        ok = finite_rows(obs)
        safe = obs if ok.all() else {k: np.where(_row_mask(ok, v), v, 0.0) for k, v in obs.items()}
        velocities = self._plan(safe)
        v_pref = safe["robot"][:, 1]
        actions = np.where(
            ok[:, None] & (v_pref[:, None] > 0), velocities / np.maximum(v_pref, 1e-12)[:, None], 0.0
        )
        self.last_unplanned = ~ok
        actions = actions.astype(np.float32)
        return (actions[0] if single else actions), None

    def _plan(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        pad = ORCA_RADIUS_PADDING + self.safety_space
        positions, velocities, radii, pref, max_speeds, mask = _robot_problem(
            obs["robot"], obs["humans"], obs["mask"], pad, self.human_max_speed
        )
        update = np.zeros_like(mask)
        update[:, 0] = True
        kwargs = dict(
            dt=self.time_step,
            time_horizon=self.time_horizon,
            neighbor_dist=self.neighbor_dist,
            max_neighbors=self.max_neighbors,
            time_horizon_obst=self.time_horizon_obst,
        )
        args = (positions, velocities, radii, pref, max_speeds)
        if "obstacles" not in obs or not (obs["obstacle_mask"] > 0.5).any():
            return orca.solve(*args, mask=mask, update=update, **kwargs)[:, 0]
        return self._plan_with_obstacles(obs, args, mask, update, kwargs)

    def _plan_with_obstacles(self, obs, args, mask, update, kwargs) -> np.ndarray:
        """Rows see the same static map from different robot frames: move each row into the frame of a
        reference row with the same map (a rigid motion, which ORCA is invariant to), solve every such
        group with one call and rotate the velocities back."""
        positions, velocities, radii, pref, max_speeds = args
        edges = obs["obstacles"].reshape(len(positions), -1, 2, 2)
        valid = obs["obstacle_mask"] > 0.5
        out = np.zeros((len(positions), 2))
        pending = np.ones(len(positions), dtype=bool)
        while pending.any():
            ref = int(np.flatnonzero(pending)[0])
            ref_edges = edges[ref][valid[ref]]
            rotation, offset, group = _rigid_matches(edges, valid, ref_edges, pending)
            obstacles = orca.Obstacles.from_segments(ref_edges) if len(ref_edges) else None
            moved_pos = np.einsum("bij,bnj->bni", rotation, positions[group]) + offset[:, None]
            moved = [np.einsum("bij,bnj->bni", rotation, a[group]) for a in (velocities, pref)]
            result = orca.solve(
                moved_pos,
                moved[0],
                radii[group],
                moved[1],
                max_speeds[group],
                mask=mask[group],
                update=update[group],
                obstacles=obstacles,
                **kwargs,
            )[:, 0]
            out[group] = np.einsum("bji,bj->bi", rotation, result)  # back with the transpose
            pending[group] = False
        return out


@njit(cache=True)
def _robot_problem(robot, humans, mask, pad, human_max_speed):
    """The ORCA problem of the robot (agent 0) in its goal frame: positions, velocities, padded radii,
    preferred velocities (the goal vector, normalised beyond 1 m; humans' 0), max speeds and presence."""
    batch, n_humans = humans.shape[:2]
    positions = np.zeros((batch, 1 + n_humans, 2))
    velocities = np.zeros((batch, 1 + n_humans, 2))
    radii = np.empty((batch, 1 + n_humans))
    pref = np.zeros((batch, 1 + n_humans, 2))
    max_speeds = np.full((batch, 1 + n_humans), human_max_speed)
    present = np.ones((batch, 1 + n_humans), dtype=np.bool_)
    for b in range(batch):
        velocities[b, 0, 0], velocities[b, 0, 1] = robot[b, 4], robot[b, 5]
        radii[b, 0] = robot[b, 3] + pad
        max_speeds[b, 0] = robot[b, 1]
        pref[b, 0, 0] = min(robot[b, 0], 1.0)
        for j in range(n_humans):
            h = humans[b, j]
            positions[b, 1 + j, 0], positions[b, 1 + j, 1] = h[0], h[1]
            velocities[b, 1 + j, 0], velocities[b, 1 + j, 1] = h[2], h[3]
            radii[b, 1 + j] = h[4] + pad
            present[b, 1 + j] = mask[b, j] > 0.5
    return positions, velocities, radii, pref, max_speeds, present


def _rigid_matches(edges, valid, ref_edges, candidates, tol: float = 1e-6):
    """Rows (among ``candidates``) whose valid edges are a rigid motion of ``ref_edges``.

    Returns per matching row the rotation Q (2, 2) and offset c with ``Q x_row + c = x_ref``, and the
    row indices.  The first edge fixes the motion; all edges must then agree within ``tol``.
    """
    count = len(ref_edges)
    rows = np.flatnonzero(candidates & (valid.sum(axis=1) == count))
    rows_edges = np.stack([edges[r][valid[r]] for r in rows]) if count else np.zeros((len(rows), 0, 2, 2))
    if count == 0:
        eye = np.broadcast_to(np.eye(2), (len(rows), 2, 2)).copy()
        return eye, np.zeros((len(rows), 2)), rows
    d_ref = ref_edges[0, 1] - ref_edges[0, 0]
    d_row = rows_edges[:, 0, 1] - rows_edges[:, 0, 0]
    angle = np.arctan2(d_ref[1], d_ref[0]) - np.arctan2(d_row[:, 1], d_row[:, 0])
    cos, sin = np.cos(angle), np.sin(angle)
    rotation = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)
    offset = ref_edges[0, 0] - np.einsum("bij,bj->bi", rotation, rows_edges[:, 0, 0])
    moved = np.einsum("bij,bekj->beki", rotation, rows_edges) + offset[:, None, None]
    match = np.abs(moved - ref_edges[None]).max(axis=(1, 2, 3)) < tol
    return rotation[match], offset[match], rows[match]


def _row_mask(ok: np.ndarray, value: np.ndarray) -> np.ndarray:
    return ok.reshape((-1,) + (1,) * (value.ndim - 1))
