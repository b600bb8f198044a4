"""Rule-based robot policies with SB3's ``predict`` interface, computed from the observation alone.

Both work on one observation or a batch and need nothing from the simulator, so they run unchanged on a
real robot's observations (or as the shield's fallback).
"""

from __future__ import annotations

import numpy as np

from crowdsim import orca
from crowdsim.observation import HUMAN_DIM, ROBOT_DIM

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


def _finite_rows(obs: dict[str, np.ndarray]) -> np.ndarray:
    """Rows whose real entries are all finite (padded human rows are ignored)."""
    ok = np.isfinite(obs["robot"]).all(axis=1)
    valid = obs["mask"] > 0.5
    ok &= ~(valid & ~np.isfinite(obs["humans"]).all(axis=2)).any(axis=1)
    if "obstacles" in obs:
        ok &= ~((obs["obstacle_mask"] > 0.5) & ~np.isfinite(obs["obstacles"]).all(axis=2)).any(axis=1)
    return ok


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
        ok = _finite_rows(obs)
        safe = {k: np.where(_row_mask(ok, v), v, 0.0) for k, v in obs.items()}
        velocities = self._plan(safe)
        v_pref = safe["robot"][:, 1]
        actions = np.where(
            ok[:, None] & (v_pref[:, None] > 0), velocities / np.maximum(v_pref, 1e-12)[:, None], 0.0
        )
        self.last_unplanned = ~ok
        actions = actions.astype(np.float32)
        return (actions[0] if single else actions), None

    def _plan(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        robot, humans = obs["robot"], obs["humans"]
        batch, n_humans = humans.shape[:2]
        pad = ORCA_RADIUS_PADDING + self.safety_space
        positions = np.zeros((batch, 1 + n_humans, 2))
        positions[:, 1:] = humans[..., 0:2]
        velocities = np.zeros((batch, 1 + n_humans, 2))
        velocities[:, 0] = robot[:, 4:6]
        velocities[:, 1:] = humans[..., 2:4]
        radii = np.empty((batch, 1 + n_humans))
        radii[:, 0] = robot[:, 3] + pad
        radii[:, 1:] = humans[..., 4] + pad
        max_speeds = np.full((batch, 1 + n_humans), self.human_max_speed)
        max_speeds[:, 0] = robot[:, 1]
        # CrowdNav: preferred velocity = goal vector, normalised only when longer than 1 m; humans' = 0
        pref = np.zeros((batch, 1 + n_humans, 2))
        pref[:, 0, 0] = np.minimum(robot[:, 0], 1.0)
        mask = np.ones((batch, 1 + n_humans), dtype=bool)
        mask[:, 1:] = obs["mask"] > 0.5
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
        # obstacles differ per row (each robot frame has its own), so solve row by row
        out = np.zeros((batch, 2))
        for b in range(batch):
            edges = obs["obstacles"][b][obs["obstacle_mask"][b] > 0.5].reshape(-1, 2, 2)
            obstacles = orca.Obstacles.from_segments(edges) if len(edges) else None
            row = tuple(a[b : b + 1] for a in args)
            out[b] = orca.solve(
                *row, mask=mask[b : b + 1], update=update[b : b + 1], obstacles=obstacles, **kwargs
            )[0, 0]
        return out


def _row_mask(ok: np.ndarray, value: np.ndarray) -> np.ndarray:
    return ok.reshape((-1,) + (1,) * (value.ndim - 1))
