"""The batched crowd simulation behind both the single and the vector environment.

One :class:`CrowdBatch` advances B independent episodes with one ORCA call for all humans of all
episodes.  The single environment is a batch of one, so a vector environment's episodes equal those of
single environments with the same seeds by construction (and a test checks it).

Episode logic follows CrowdNav's ``CrowdSim.step`` (``crowd_sim/envs/crowd_sim.py``), in this order:

1. humans' actions from the current snapshot (ORCA: radius + 0.01 m, preferred velocity = goal vector
   normalised only when longer than 1 m, self max speed v_pref; the robot is a neighbour only if visible);
2. swept robot-human collision check with the humans' *current* velocities and the robot's action;
3. goal check on the robot's next position (within its radius);
4. outcome precedence: timeout (time >= time_limit - 1) > collision > goal > discomfort > nothing;
5. everybody moves (also on terminal steps) and time advances, so a success's time is the goal step + dt.

Static obstacles (extra scenarios) add ORCA obstacle lines for the humans and a swept circle cast of the
robot against the pymunk world; touching one is a collision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdsim import orca
from crowdsim.observation import build_observation, goal_frame, to_world_frame
from crowdsim.policies import ORCA_RADIUS_PADDING
from crowdsim.scenarios import DISCOMFORT_DIST, AgentSpec, Layout, Scenario
from crowdsim.world import World

REWARD_MODES = ("crowdnav", "paper")


@dataclass(frozen=True)
class ORCAParams:
    """ORCA settings of the simulated humans (CrowdNav ``policy/orca.py``)."""

    neighbor_dist: float = 10.0
    max_neighbors: int = 10
    time_horizon: float = 5.0
    time_horizon_obst: float = 5.0
    safety_space: float = 0.0


@dataclass(frozen=True)
class CrowdConfig:
    """Everything that defines an episode distribution (see :class:`crowdsim.env.CrowdNavEnv`)."""

    scenario: Scenario
    human_num: int = 5
    max_humans: int = 5
    robot: AgentSpec = AgentSpec()
    human: AgentSpec = AgentSpec()
    randomize_attributes: bool = False
    robot_visible: bool = True
    time_step: float = 0.25
    time_limit: float = 30.0
    reward: str = "crowdnav"
    success_reward: float = 1.0
    collision_penalty: float = -0.25
    discomfort_dist: float = DISCOMFORT_DIST
    discomfort_penalty_factor: float = 0.5
    human_orca: ORCAParams = ORCAParams()
    observe_obstacles: bool | None = None

    def __post_init__(self) -> None:
        if self.human_num < 0:
            raise ValueError(f"human_num must be >= 0, got {self.human_num}")
        if self.max_humans < self.human_num:
            raise ValueError(f"max_humans ({self.max_humans}) must be >= human_num ({self.human_num})")
        if self.reward not in REWARD_MODES:
            raise ValueError(f"unknown reward mode {self.reward!r}; choose one of {REWARD_MODES}")
        if not (self.time_step > 0 and self.time_limit > self.time_step):
            raise ValueError("need time_step > 0 and time_limit > time_step")
        for name, spec in (("robot", self.robot), ("human", self.human)):
            if not (spec.radius > 0 and spec.v_pref > 0):
                raise ValueError(f"{name} radius and v_pref must be positive, got {spec}")


@dataclass
class StepResult:
    rewards: np.ndarray  # (B,)
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray  # (B,) bool
    infos: list[dict]


class CrowdBatch:
    """B crowd episodes advanced together.

    :param config: the episode distribution.
    :param num_envs: B.
    """

    def __init__(self, config: CrowdConfig, num_envs: int = 1) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config
        self.num_envs = num_envs
        n_agents = 1 + config.human_num
        self.polygons = config.scenario.obstacles()
        self.orca_obstacles = orca.Obstacles(self.polygons) if self.polygons else None
        observe = config.observe_obstacles
        self.observe_obstacles = bool(self.polygons) if observe is None else bool(observe)
        self.segments: np.ndarray | None = None
        self.max_segments = 0
        if self.observe_obstacles:
            self.segments = polygon_edges(self.polygons)
            self.max_segments = max(1, len(self.segments))
        self.positions = np.zeros((num_envs, n_agents, 2))
        self.velocities = np.zeros((num_envs, n_agents, 2))
        self.goals = np.zeros((num_envs, n_agents, 2))
        self.radii = np.zeros((num_envs, n_agents))
        self.v_prefs = np.zeros((num_envs, n_agents))
        self.time = np.zeros(num_envs)
        self.worlds: list[World | None] = [None] * num_envs
        self.layouts: list[Layout | None] = [None] * num_envs
        # the robot is agent 0; humans skip it in their ORCA when it is invisible
        self.visible = np.ones((num_envs, n_agents), dtype=bool)
        self.visible[:, 0] = config.robot_visible
        self.humans_update = np.ones((num_envs, n_agents), dtype=bool)
        self.humans_update[:, 0] = False

    # -- episodes -----------------------------------------------------------------------------------------
    def generate(self, case_seed: int) -> Layout:
        """The layout of the episode with this seed (CrowdNav test case i has seed 1000 + i)."""
        cfg = self.config
        rng = np.random.RandomState(case_seed)
        return cfg.scenario.generate(rng, cfg.human_num, cfg.robot, cfg.human, cfg.randomize_attributes)

    def reset_env(self, index: int, layout: Layout) -> None:
        if layout.n_humans != self.config.human_num:
            raise ValueError(f"layout has {layout.n_humans} humans, the env expects {self.config.human_num}")
        self.positions[index, 0] = layout.robot_start
        self.positions[index, 1:] = layout.human_starts
        self.velocities[index] = 0.0
        self.goals[index, 0] = layout.robot_goal
        self.goals[index, 1:] = layout.human_goals
        self.radii[index, 0] = layout.robot_radius
        self.radii[index, 1:] = layout.human_radii
        self.v_prefs[index, 0] = layout.robot_v_pref
        self.v_prefs[index, 1:] = layout.human_v_prefs
        self.time[index] = 0.0
        self.layouts[index] = layout
        self.worlds[index] = World(
            self.positions[index], self.radii[index], layout.obstacles, self.config.time_step
        )

    def observe(self, indices: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        return build_observation(
            self.positions[indices],
            self.velocities[indices],
            self.radii[indices],
            self.goals[indices, 0],
            self.v_prefs[indices, 0],
            self.config.max_humans,
            self.segments,
            self.max_segments,
        )

    # -- actions ------------------------------------------------------------------------------------------
    def action_to_velocity(self, actions: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Goal-frame actions (B, 2) in units of v_pref -> world velocities; longer than 1 is scaled to 1."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape {(self.num_envs, 2)}, got {actions.shape}")
        actions = np.where(active[:, None], actions, 0.0)  # rows being reset may hold anything
        if not np.all(np.isfinite(actions)):
            bad = np.flatnonzero(~np.isfinite(actions).all(axis=1)).tolist()
            raise ValueError(f"actions must be finite; got non-finite actions for env(s) {bad}")
        norms = np.hypot(actions[:, 0], actions[:, 1])
        scale = np.where(norms > 1.0, 1.0 / np.maximum(norms, 1e-12), 1.0)
        cos, sin = goal_frame(self.positions[:, 0], self.goals[:, 0])
        return to_world_frame(actions * scale[:, None], cos, sin) * self.v_prefs[:, :1]

    def human_velocities(self, active: np.ndarray) -> np.ndarray:
        """Every human's ORCA velocity from the current snapshot, all envs in one call."""
        cfg = self.config.human_orca
        to_goal = self.goals - self.positions
        dist = np.hypot(to_goal[..., 0], to_goal[..., 1])
        pref = np.where((dist > 1.0)[..., None], to_goal / np.maximum(dist, 1e-12)[..., None], to_goal)
        # neighbours' max speed is irrelevant to an agent's own solve (decentralised == centralised)
        return orca.solve(
            self.positions,
            self.velocities,
            self.radii + ORCA_RADIUS_PADDING + cfg.safety_space,
            pref,
            self.v_prefs,
            dt=self.config.time_step,
            time_horizon=cfg.time_horizon,
            neighbor_dist=cfg.neighbor_dist,
            max_neighbors=cfg.max_neighbors,
            obstacles=self.orca_obstacles,
            time_horizon_obst=cfg.time_horizon_obst,
            visible=self.visible,
            update=self.humans_update & active[:, None],
        )

    # -- step ---------------------------------------------------------------------------------------------
    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> StepResult:
        """Advance the ``active`` envs (default: all) by one step with goal-frame robot ``actions`` (B, 2).

        Inactive envs are left untouched and get an empty info dict.
        """
        cfg = self.config
        dt = cfg.time_step
        active = np.ones(self.num_envs, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        robot_vel = self.action_to_velocity(actions, active)
        new_vel = self.human_velocities(active)
        new_vel[:, 0] = robot_vel

        dmin = _swept_min_separation(self.positions, self.velocities, self.radii, robot_vel, dt)
        hit_human = dmin < 0
        hit_obstacle = np.array(
            [bool(active[b]) and world.swept_hit(0, robot_vel[b] * dt) for b, world in enumerate(self.worlds)]
        )
        next_robot = self.positions[:, 0] + robot_vel * dt
        reached = np.hypot(*(next_robot - self.goals[:, 0]).T) < self.radii[:, 0]
        timeout = self.time >= cfg.time_limit - 1
        collision = ~timeout & (hit_human | hit_obstacle)
        success = ~timeout & ~collision & reached
        discomfort = ~timeout & ~collision & ~success & (dmin < cfg.discomfort_dist)

        rewards = np.zeros(self.num_envs)
        rewards[collision] = cfg.collision_penalty
        rewards[success] = cfg.success_reward
        penalty = (dmin - cfg.discomfort_dist) * cfg.discomfort_penalty_factor
        if cfg.reward == "crowdnav":
            penalty = penalty * dt  # CrowdNav's code scales the discomfort term by the time step
        rewards[discomfort] = penalty[discomfort]
        human_overlaps = _human_overlaps(self.positions, self.radii)

        # everybody moves, also on terminal steps (CrowdNav), then time advances
        infos: list[dict] = []
        for b, world in enumerate(self.worlds):
            if not active[b]:
                infos.append({})
                continue
            self.positions[b] = world.step(new_vel[b])
            self.velocities[b] = new_vel[b]
            self.time[b] += dt
            outcome = (
                "timeout"
                if timeout[b]
                else "collision"
                if collision[b]
                else "success"
                if success[b]
                else "running"
            )
            infos.append(
                {
                    "is_success": bool(success[b]),
                    "collision": bool(collision[b]),
                    "timeout": bool(timeout[b]),
                    "outcome": outcome,
                    "collision_with": ("human" if hit_human[b] else "obstacle") if collision[b] else "",
                    "min_dist": float(dmin[b]),
                    "discomfort": bool(discomfort[b]),
                    "time": float(self.time[b]),
                    "human_overlaps": int(human_overlaps[b]),
                    "obstacle_contacts": int(world.contact_counts.sum()),
                }
            )
        rewards[~active] = 0.0
        return StepResult(rewards, (collision | success) & active, timeout & active, infos)

    def state(self, index: int) -> dict[str, np.ndarray]:
        """World-frame state of env ``index`` (for plotting and analysis)."""
        return {
            "robot_position": self.positions[index, 0].copy(),
            "robot_velocity": self.velocities[index, 0].copy(),
            "robot_goal": self.goals[index, 0].copy(),
            "robot_radius": float(self.radii[index, 0]),
            "human_positions": self.positions[index, 1:].copy(),
            "human_velocities": self.velocities[index, 1:].copy(),
            "human_goals": self.goals[index, 1:].copy(),
            "human_radii": self.radii[index, 1:].copy(),
            "time": float(self.time[index]),
        }


def _swept_min_separation(positions, velocities, radii, robot_vel, dt) -> np.ndarray:
    """CrowdNav's collision test: closest approach of each human to the robot over the step, minus radii.

    Relative motion uses the human's current (previous-step) velocity and the robot's action; the
    minimum over humans is returned (B,), +inf without humans.
    """
    if positions.shape[1] == 1:
        return np.full(len(positions), np.inf)
    start = positions[:, 1:] - positions[:, :1]  # (B, n, 2)
    end = start + (velocities[:, 1:] - robot_vel[:, None]) * dt
    closest = _point_to_segment_distance(start, end)
    return (closest - radii[:, 1:] - radii[:, :1]).min(axis=1)


def _point_to_segment_distance(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Distance from the origin to segments start->end (CrowdNav's ``point_to_segment_dist``)."""
    seg = end - start
    length_sq = seg[..., 0] ** 2 + seg[..., 1] ** 2
    t = np.where(length_sq > 0, -(start * seg).sum(axis=-1) / np.where(length_sq > 0, length_sq, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    closest = start + t[..., None] * seg
    return np.hypot(closest[..., 0], closest[..., 1])


def _human_overlaps(positions: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Number of overlapping human pairs per env (CrowdNav only logs these)."""
    humans = positions[:, 1:]
    if humans.shape[1] < 2:
        return np.zeros(len(positions), dtype=np.int64)
    diff = humans[:, :, None] - humans[:, None]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    limit = radii[:, 1:, None] + radii[:, None, 1:]
    upper = np.triu(np.ones(dist.shape[1:], dtype=bool), k=1)
    return ((dist < limit) & upper).sum(axis=(1, 2))


def polygon_edges(polygons: list[np.ndarray]) -> np.ndarray:
    """Edges of polygons (a 2-vertex polygon is one segment) as (E, 2, 2)."""
    edges = []
    for poly in polygons:
        poly = np.asarray(poly, dtype=np.float64)
        if len(poly) == 2:
            edges.append(poly)
        else:
            edges.extend(np.stack([poly[k], poly[(k + 1) % len(poly)]]) for k in range(len(poly)))
    return np.asarray(edges, dtype=np.float64).reshape(-1, 2, 2)
