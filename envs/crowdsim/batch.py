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

import math
from dataclasses import dataclass

import numba
import numpy as np

from crowdsim import orca, proximity
from crowdsim.actions import check_actions, limit_norm_xy
from crowdsim.compiled import compiled
from crowdsim.observation import build_observation, goal_frame
from crowdsim.orca.agent import PARALLEL_MIN_AGENTS, env_velocities, new_velocities, threads_for, work_buffers
from crowdsim.orca.geometry import kernel
from crowdsim.outcomes import COLLISION, OUTCOMES, RUNNING, SUCCESS, TIMEOUT, judge_env, judge_step
from crowdsim.policies import ORCA_RADIUS_PADDING
from crowdsim.proximity import obstacle_outlines, paths_near, rows_near
from crowdsim.scenarios import DISCOMFORT_DIST, AgentSpec, Layout, LayoutBatch, Scenario
from crowdsim.world import World

REWARD_MODES = ("crowdnav", "paper")
# StepResult.batched_infos' string columns: OUTCOMES by code, then None for an env that was not stepped
_OUTCOME_NAMES = np.array([*OUTCOMES, None], dtype=object)
_NOT_STEPPED = len(OUTCOMES)
# and what a collision was with: None (not stepped), "" (no collision), "human", "obstacle"
_COLLIDED_WITH = np.array([None, "", "human", "obstacle"], dtype=object)
_NOTHING, _HUMAN, _OBSTACLE = 1, 2, 3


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
    """What one :meth:`CrowdBatch.step` did, as (B,) arrays; :meth:`info` gives env b's info dict."""

    rewards: np.ndarray
    terminated: np.ndarray  # bool
    truncated: np.ndarray  # bool
    active: np.ndarray  # bool: envs that were stepped (the others get an empty info)
    outcome: np.ndarray  # int8 codes into crowdsim.outcomes.OUTCOMES
    hit_human: np.ndarray  # bool
    discomfort: np.ndarray  # bool
    min_dist: np.ndarray  # closest robot-human gap during the step (inf without humans)
    time: np.ndarray  # episode time after the step
    human_overlaps: np.ndarray  # int
    obstacle_contacts: np.ndarray  # int

    def info(self, b: int) -> dict:
        """Env b's info dict (empty for an env that was not stepped)."""
        if not self.active[b]:
            return {}
        outcome = OUTCOMES[self.outcome[b]]
        collision = outcome == "collision"
        return {
            "is_success": outcome == "success",
            "collision": collision,
            "timeout": outcome == "timeout",
            "outcome": outcome,
            "collision_with": ("human" if self.hit_human[b] else "obstacle") if collision else "",
            "min_dist": float(self.min_dist[b]),
            "discomfort": bool(self.discomfort[b]),
            "time": float(self.time[b]),
            "human_overlaps": int(self.human_overlaps[b]),
            "obstacle_contacts": int(self.obstacle_contacts[b]),
        }

    @property
    def infos(self) -> list[dict]:
        return [self.info(b) for b in range(len(self.rewards))]

    def batched_infos(self) -> dict:
        """The infos of the stepped envs as a vector env reports them: key -> (B,) array, plus a "_key" mask
        (what gymnasium's ``VectorEnv._add_info`` builds from the dicts, without building them)."""
        mask = self.active
        if not mask.any():
            return {}
        success, collision, timeout, outcome_code, with_code, min_dist, discomfort, time, overlaps, contacts = (
            _info_columns(
                mask, self.outcome, self.hit_human, self.discomfort, self.min_dist, self.time,
                self.human_overlaps, self.obstacle_contacts,
            )
        )  # fmt: skip
        values = {
            "is_success": success,
            "collision": collision,
            "timeout": timeout,
            # the two string columns picked from small object tables by code (None where not stepped)
            "outcome": _OUTCOME_NAMES[outcome_code],
            "collision_with": _COLLIDED_WITH[with_code],
            "min_dist": min_dist,
            "discomfort": discomfort,
            "time": time,
            "human_overlaps": overlaps,
            "obstacle_contacts": contacts,
        }
        infos: dict = {}
        for key, value in values.items():
            infos[key] = value
            infos["_" + key] = mask.copy()
        return infos


@compiled
def _same_values(a, b):
    """Whether two (B, 2) arrays hold the same values, exactly (NaN equals nothing, as in ``np.array_equal``):
    a quarter of numpy's cost at B = 512, where it is asked twice a step."""
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if a[i, j] != b[i, j]:
                return False
    return True


@compiled
def _info_columns(active, outcome, hit_human, discomfort, min_dist, time, human_overlaps, obstacle_contacts):
    """:meth:`StepResult.batched_infos`' columns in one pass over the envs: each stepped env's values, and
    False / 0 for the others, with the codes of the two string columns (``_OUTCOME_NAMES``,
    ``_COLLIDED_WITH``)."""
    n = active.shape[0]
    success, collision, timeout = np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n, np.bool_)
    outcome_code, with_code = np.full(n, _NOT_STEPPED, np.int64), np.zeros(n, np.int64)
    gap, uneasy, clock = np.zeros(n), np.zeros(n, np.bool_), np.zeros(n)
    overlaps, contacts = np.zeros(n, np.int64), np.zeros(n, np.int64)
    for b in range(n):
        if not active[b]:
            continue
        code = outcome[b]
        outcome_code[b] = code
        success[b], collision[b], timeout[b] = code == SUCCESS, code == COLLISION, code == TIMEOUT
        with_code[b] = (_HUMAN if hit_human[b] else _OBSTACLE) if code == COLLISION else _NOTHING
        gap[b], uneasy[b], clock[b] = min_dist[b], discomfort[b], time[b]
        overlaps[b], contacts[b] = human_overlaps[b], obstacle_contacts[b]
    return success, collision, timeout, outcome_code, with_code, gap, uneasy, clock, overlaps, contacts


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
        self._layouts: list[tuple[LayoutBatch, int] | None] = [None] * num_envs  # see layout()
        # the robot is agent 0; humans skip it in their ORCA when it is invisible
        self.visible = np.ones((num_envs, n_agents), dtype=bool)
        self.visible[:, 0] = config.robot_visible
        self.humans_update = np.ones((num_envs, n_agents), dtype=bool)
        self.humans_update[:, 0] = False
        self.present = np.ones((num_envs, n_agents), dtype=bool)
        self._case_rng = np.random.RandomState()
        self._all_active = np.ones(num_envs, dtype=bool)  # the default of step(); shared, so read-only
        self._all_active.setflags(write=False)
        self.orca_radii = np.zeros((num_envs, n_agents))  # radii + CrowdNav's padding + safety space
        cfg = config.human_orca
        self._orca_params, max_neighbors = orca.kernel_settings(
            config.time_step, cfg.time_horizon, cfg.neighbor_dist, cfg.max_neighbors, cfg.time_horizon_obst
        )
        self._orca_k_max = min(max_neighbors, n_agents - 1)
        self._orca_obstacles = orca.obstacle_arrays(self.orca_obstacles)
        # the step's proximity checks (crowdsim.proximity): pymunk only where an agent comes near an obstacle
        self._outlines = obstacle_outlines(self.polygons) if self.polygons else None  # as World.outlines
        self._contact_totals = np.zeros(num_envs, dtype=np.int64)  # each episode's obstacle contacts so far
        self._own_map = np.zeros(num_envs, dtype=bool)  # layouts with other obstacles than the scenario's
        self._n_agents = num_envs * n_agents  # of the batch, for orca.agent.threads_for
        self._frame: tuple[np.ndarray, ...] | None = None  # see goal_frame()

    # -- episodes -----------------------------------------------------------------------------------------
    def generate(self, case_seed: int) -> Layout:
        """The layout of the episode with this seed (CrowdNav test case i has seed 1000 + i)."""
        return self.generate_many([case_seed]).layout(0)

    def generate_many(self, case_seeds) -> LayoutBatch:
        """The layouts of these episodes, drawn together (see :meth:`Scenario.generate_many`)."""
        cfg = self.config
        return cfg.scenario.generate_many(
            case_seeds, cfg.human_num, cfg.robot, cfg.human, cfg.randomize_attributes, self._case_rng
        )

    def reset_env(self, index: int, layout: Layout) -> None:
        """Start env ``index``'s episode from ``layout``."""
        self.reset_envs([index], LayoutBatch.stack([layout]))

    def reset_envs(self, indices, layouts: LayoutBatch) -> None:
        """Start the episodes of envs ``indices`` from ``layouts`` (one each, in order), one write per array."""
        rows = np.asarray(indices, dtype=np.int64).reshape(-1)
        if len(rows) != len(layouts):
            raise ValueError(f"{len(rows)} envs to reset with {len(layouts)} layouts")
        if layouts.n_humans != self.config.human_num:
            raise ValueError(f"layout has {layouts.n_humans} humans, the env expects {self.config.human_num}")
        self.positions[rows] = layouts.starts
        self.velocities[rows] = 0.0
        self.goals[rows] = layouts.goals
        self.radii[rows] = layouts.radii
        self.v_prefs[rows] = layouts.v_prefs
        self.orca_radii[rows] = layouts.radii + ORCA_RADIUS_PADDING + self.config.human_orca.safety_space
        self.time[rows] = 0.0
        self._contact_totals[rows] = 0
        self._own_map[rows] = False
        for i, index in enumerate(rows.tolist()):
            self._layouts[index] = (layouts, i)  # a Layout when asked for (layout())
            self.worlds[index] = None
            if self._outlines is not None or layouts.obstacles[i]:
                # a map the step needs: pymunk's world now (an obstacle-free one waits for world())
                world = self.world(index)
                self._own_map[index] = world.outlines is not self._outlines  # one object per map

    def layout(self, index: int) -> Layout:
        """The layout env ``index``'s episode started from (views of the arrays it was reset with)."""
        start = self._layouts[index]
        if start is None:
            raise RuntimeError(f"env {index} has not been reset")
        layouts, i = start
        return layouts.layout(i)

    def world(self, index: int) -> World:
        """Env ``index``'s :class:`~crowdsim.world.World` (pymunk's bodies, contacts and casts), built when first
        asked for: an obstacle-free batch steps without it."""
        world = self.worlds[index]
        if world is None:
            obstacles = self.layout(index).obstacles
            world = World(self.positions[index], self.radii[index], obstacles, self.config.time_step)
            self.worlds[index] = world
        return world

    def observe(self, indices: np.ndarray | slice = slice(None)) -> dict[str, np.ndarray]:
        """The crowd observation of envs ``indices`` (default: all), their rows in that order."""
        cos, sin = self.goal_frame()  # every env's, shared with the step: a subset's rows are views of it
        return build_observation(
            self.positions[indices],
            self.velocities[indices],
            self.radii[indices],
            self.goals[indices, 0],
            self.v_prefs[indices, 0],
            self.config.max_humans,
            self.segments,
            self.max_segments,
            (cos[indices], sin[indices]),
        )

    def goal_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """:func:`~crowdsim.observation.goal_frame` of every env's robot and goal: the one computed last when
        both are unchanged since (compared exactly, so a write from anywhere is seen), else anew. An
        observation and the next step share it (numpy's arctan2, cos and sin, 2 x 24 us at B = 512)."""
        robots, goals = self.positions[:, 0], self.goals[:, 0]
        last = self._frame
        if (
            last is not None
            and last[0].shape == robots.shape
            and _same_values(last[0], robots)
            and _same_values(last[1], goals)
        ):
            return last[2], last[3]
        cos, sin = goal_frame(robots, goals)
        self._frame = (robots.copy(), goals.copy(), cos, sin)
        return cos, sin

    # -- velocities ---------------------------------------------------------------------------------------
    def new_velocities(self, actions: np.ndarray, active: np.ndarray) -> np.ndarray:
        """(B, 1 + n, 2) velocities of the step: the robot's from its (checked) actions, every human's ORCA
        velocity from the current snapshot, all envs in one call.

        The state is finite by construction (actions are checked), so the ORCA kernel runs without
        :func:`crowdsim.orca.solve`'s per-call input checks; its settings were checked once."""
        cos, sin = self.goal_frame()
        out = np.empty_like(self.positions)
        _plan_step(
            actions, cos, sin, self.positions, self.velocities, self.goals, self.orca_radii, self.v_prefs,
            self.present, self.visible, self.humans_update, active, self._orca_obstacles, self._orca_params,
            self._orca_k_max, threads_for(self._n_agents), out,
        )  # fmt: skip
        return out

    # -- step ---------------------------------------------------------------------------------------------
    def step(
        self, actions: np.ndarray, active: np.ndarray | None = None, *, checked: bool = False
    ) -> StepResult:
        """Advance the ``active`` envs (default: all) by one step with goal-frame robot ``actions`` (B, 2).

        Inactive envs are left untouched and get an empty info dict.

        :param checked: the actions already come from :func:`~crowdsim.actions.check_actions` (float64, finite,
            inactive rows zero), so they are not checked again.
        """
        cfg = self.config
        dt = cfg.time_step
        n_envs = self.num_envs
        if active is None:
            active = self._all_active
            if not checked:
                actions = check_actions(actions, n_envs)
        else:
            active = np.asarray(active, dtype=bool)
            if not checked:
                actions = check_actions(actions, n_envs, ignore=~active)  # rows being reset may hold anything
        if self.orca_obstacles is None:  # no pymunk in the loop: the whole step is one compiled call
            cos, sin = self.goal_frame()
            step = _threaded_free_step_of if self._n_agents >= PARALLEL_MIN_AGENTS else _free_step
            judged = step(
                actions, cos, sin, self.positions, self.velocities, self.goals, self.orca_radii, self.v_prefs,
                self.present, self.visible, self.humans_update, active, self._orca_obstacles, self._orca_params,
                self._orca_k_max, threads_for(self._n_agents), self.radii, self.time, dt, cfg.time_limit - 1,
                cfg.discomfort_dist, cfg.discomfort_penalty_factor, cfg.reward == "crowdnav", cfg.success_reward,
                cfg.collision_penalty,
            )  # fmt: skip
            return StepResult(*judged, np.zeros(n_envs, dtype=np.int64))
        new_vel = self.new_velocities(actions, active)
        outlines = (*self._outlines, proximity.PROXIMITY_MARGIN)
        hit_obstacle = np.zeros(n_envs, dtype=bool)
        shift = new_vel[:, 0] * dt
        # pymunk's swept cast where the robot's path comes within reach of an obstacle (no hit elsewhere); a
        # world with a map of its own checks itself
        near_path = paths_near(self.positions[:, 0], shift, self.radii[:, 0], active, *outlines)
        for b in np.flatnonzero(near_path | (self._own_map & active)):
            hit_obstacle[b] = self.worlds[b].swept_hit(0, shift[b])

        # judged before anyone moves; then everybody moves, also on terminal steps (CrowdNav), and time advances
        rewards, terminated, truncated, outcome, hit_human, discomfort, min_dist, overlaps = _judged(
            self.positions, self.velocities, self.radii, self.goals, new_vel, self.time, active, hit_obstacle, dt,
            cfg.time_limit - 1, cfg.discomfort_dist, cfg.discomfort_penalty_factor, cfg.reward == "crowdnav",
            cfg.success_reward, cfg.collision_penalty, False,
        )  # fmt: skip
        # pymunk moves the worlds where an agent ends within reach of an obstacle or was after pymunk's last step
        # (contacts); every other world moves by v dt, as its own step would move it
        moved = self.positions + new_vel * dt
        engaged = np.fromiter((world is not None and world.engaged for world in self.worlds), bool, n_envs)
        stepped = (rows_near(moved, self.radii, active, *outlines) | engaged | self._own_map) & active
        for b in np.flatnonzero(stepped):
            world = self.worlds[b]
            world.step(new_vel[b])
            self._contact_totals[b] = world.contact_counts.sum()
        far = active & ~stepped
        self.positions[far] = moved[far]
        self.velocities[active] = new_vel[active]
        np.add(self.time, dt, out=self.time, where=active)
        contacts = np.where(active, self._contact_totals, 0)
        return StepResult(
            rewards, terminated, truncated, active, outcome, hit_human, discomfort, min_dist, self.time.copy(),
            overlaps, contacts,
        )  # fmt: skip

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


@compiled(inline="always")
def _preferred(b, positions, goals, humans_update, active, pref, update) -> None:
    """Env ``b``'s preferred velocities and which of its agents ORCA updates (its humans, when it steps)."""
    for i in range(positions.shape[1]):
        # CrowdNav's preferred velocity: the goal vector, normalised only when longer than 1 m
        dx, dy = goals[b, i, 0] - positions[b, i, 0], goals[b, i, 1] - positions[b, i, 1]
        dist = math.hypot(dx, dy)
        if dist > 1.0:
            dx, dy = dx / max(dist, 1e-12), dy / max(dist, 1e-12)
        pref[b, i, 0], pref[b, i, 1] = dx, dy
        update[b, i] = humans_update[b, i] and active[b]


@compiled(inline="always")
def _robot_velocity(b, actions, cos, sin, v_prefs, out) -> None:
    """Env ``b``'s robot velocity: its action, norm limited to 1, rotated to the world frame."""
    x, y = limit_norm_xy(actions[b, 0], actions[b, 1])
    out[b, 0, 0] = (x * cos[b] - y * sin[b]) * v_prefs[b, 0]
    out[b, 0, 1] = (x * sin[b] + y * cos[b]) * v_prefs[b, 0]


@compiled
def _plan_step(
    actions, cos, sin, positions, velocities, goals, orca_radii, v_prefs, present, visible, humans_update, active,
    obstacles, params, k_max, threads, out,
) -> None:  # fmt: skip
    """The step's velocities: robot (agent 0) from its action, humans from ORCA towards their goals."""
    pref = np.empty_like(positions)
    update = np.empty_like(humans_update)
    for b in range(positions.shape[0]):
        _preferred(b, positions, goals, humans_update, active, pref, update)
    # neighbours' max speed is irrelevant to an agent's own solve (decentralised == centralised)
    new_velocities(
        positions, velocities, pref, orca_radii, v_prefs, present, visible, update, obstacles, params, k_max, out,
        threads,
    )  # fmt: skip
    for b in range(positions.shape[0]):
        _robot_velocity(b, actions, cos, sin, v_prefs, out)


@kernel(parallel=True)
def _threaded_free_step(
    actions, cos, sin, positions, velocities, goals, robot_goals, orca_radii, v_prefs, present, visible,
    humans_update, active, radii, time, obstacles, params, k_max, threads, dt, timeout_at, discomfort_dist,
    discomfort_factor, scale_by_dt, success_reward, collision_penalty, pref, update, new_vel, no_obstacle,
    outcome, hit_human, discomfort, min_dist, rewards, overlaps,
) -> None:  # fmt: skip
    """:func:`_plan_step` then :func:`~crowdsim.outcomes.judge_step` with the move, done env by env in one
    parallel loop (one contiguous block of envs per thread, as
    :func:`~crowdsim.orca.agent.new_velocities` splits a large batch): envs share nothing, so every number is
    the one the two serial passes give. Every array is an argument of its own and every step inlined: numba's
    parallel loop lost writes to arrays unpacked from tuples, and would not inline a body of this many arguments."""
    n_envs = positions.shape[0]
    n_blocks = min(threads, n_envs)
    for block in numba.prange(n_blocks):
        buffers = work_buffers(obstacles[0].shape[0], k_max)
        for b in range(block * n_envs // n_blocks, (block + 1) * n_envs // n_blocks):
            _preferred(b, positions, goals, humans_update, active, pref, update)
            env_velocities(
                b, positions, velocities, pref, orca_radii, v_prefs, present, visible, update, obstacles, params,
                buffers, new_vel,
            )  # fmt: skip
            _robot_velocity(b, actions, cos, sin, v_prefs, new_vel)
            judge_env(
                b, positions, velocities, radii, robot_goals, new_vel, time, active, no_obstacle, dt, timeout_at,
                discomfort_dist, discomfort_factor, scale_by_dt, success_reward, collision_penalty, True, outcome,
                hit_human, discomfort, min_dist, rewards, overlaps,
            )  # fmt: skip


@compiled
def _free_step(
    actions, cos, sin, positions, velocities, goals, orca_radii, v_prefs, present, visible, humans_update, active,
    obstacles, params, k_max, threads, radii, time, dt, timeout_at, discomfort_dist, discomfort_factor, scale_by_dt,
    success_reward, collision_penalty,
):  # fmt: skip
    """A step of a batch without static obstacles: velocities, judgement and the move, in one call; returns
    the fields of a :class:`StepResult` but the obstacle contacts (rewards ... human_overlaps). Small batches:
    the two serial passes; :func:`_threaded_free_step_of` is the same step of a large batch (a kernel of its
    own, so that a single env never compiles the parallel loop)."""
    new_vel = np.empty_like(positions)
    _plan_step(
        actions, cos, sin, positions, velocities, goals, orca_radii, v_prefs, present, visible, humans_update,
        active, obstacles, params, k_max, threads, new_vel,
    )  # fmt: skip
    rewards, terminated, truncated, outcome, hit_human, discomfort, min_dist, overlaps = _judged(
        positions, velocities, radii, goals, new_vel, time, active, np.zeros(positions.shape[0], dtype=np.bool_),
        dt, timeout_at, discomfort_dist, discomfort_factor, scale_by_dt, success_reward, collision_penalty, True,
    )  # fmt: skip
    return (rewards, terminated, truncated, active, outcome, hit_human, discomfort, min_dist, time.copy(),
            overlaps)  # fmt: skip


@compiled
def _threaded_free_step_of(
    actions, cos, sin, positions, velocities, goals, orca_radii, v_prefs, present, visible, humans_update, active,
    obstacles, params, k_max, threads, radii, time, dt, timeout_at, discomfort_dist, discomfort_factor, scale_by_dt,
    success_reward, collision_penalty,
):  # fmt: skip
    """:func:`_free_step` of a batch of :data:`~crowdsim.orca.agent.PARALLEL_MIN_AGENTS` agents or more: the
    step env by env in one parallel loop (:func:`_threaded_free_step`, on one thread too, for the parallel
    loop's faster code); the same numbers."""
    n_envs = positions.shape[0]
    pref, update, new_vel = np.empty_like(positions), np.empty_like(humans_update), np.empty_like(positions)
    outcome, hit_human, discomfort, min_dist, rewards, overlaps = _judgement_arrays(n_envs)
    _threaded_free_step(
        actions, cos, sin, positions, velocities, goals, goals[:, 0], orca_radii, v_prefs, present, visible,
        humans_update, active, radii, time, obstacles, params, k_max, threads, dt, timeout_at, discomfort_dist,
        discomfort_factor, scale_by_dt, success_reward, collision_penalty, pref, update, new_vel,
        np.zeros(n_envs, dtype=np.bool_), outcome, hit_human, discomfort, min_dist, rewards, overlaps,
    )  # fmt: skip
    terminated, truncated = _episode_ends(outcome, active)
    return (rewards, terminated, truncated, active, outcome, hit_human, discomfort, min_dist, time.copy(),
            overlaps)  # fmt: skip


@compiled
def _judgement_arrays(n_envs):
    """Fresh (B,) arrays for :func:`~crowdsim.outcomes.judge_step`'s outputs: ``(outcome, hit_human,
    discomfort, min_dist, rewards, human_overlaps)``."""
    return (
        np.empty(n_envs, dtype=np.int8),
        np.empty(n_envs, dtype=np.bool_),
        np.empty(n_envs, dtype=np.bool_),
        np.empty(n_envs),
        np.empty(n_envs),
        np.empty(n_envs, dtype=np.int64),
    )


@compiled
def _judged(
    positions, velocities, radii, goals, new_vel, time, active, hit_obstacle, dt, timeout_at, discomfort_dist,
    discomfort_factor, scale_by_dt, success_reward, collision_penalty, move,
):  # fmt: skip
    """:func:`~crowdsim.outcomes.judge_step` into new arrays, and the episode ends; returns ``(rewards,
    terminated, truncated, outcome, hit_human, discomfort, min_dist, human_overlaps)``."""
    outcome, hit_human, discomfort, min_dist, rewards, overlaps = _judgement_arrays(positions.shape[0])
    judge_step(
        positions, velocities, radii, goals[:, 0], new_vel, time, active, hit_obstacle, dt, timeout_at,
        discomfort_dist, discomfort_factor, scale_by_dt, success_reward, collision_penalty, move, outcome,
        hit_human, discomfort, min_dist, rewards, overlaps,
    )  # fmt: skip
    terminated, truncated = _episode_ends(outcome, active)
    return rewards, terminated, truncated, outcome, hit_human, discomfort, min_dist, overlaps


@compiled
def _episode_ends(outcome, active):
    """(terminated, truncated) of a step: success or collision ends an episode, a timeout truncates it."""
    terminated = np.empty(outcome.shape[0], dtype=np.bool_)
    truncated = np.empty(outcome.shape[0], dtype=np.bool_)
    for b in range(outcome.shape[0]):
        terminated[b] = active[b] and outcome[b] != RUNNING and outcome[b] != TIMEOUT
        truncated[b] = active[b] and outcome[b] == TIMEOUT
    return terminated, truncated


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
