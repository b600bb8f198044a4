"""``PerceivedCrowd``: the robot sees its tracked crowd instead of the simulator's true one."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
from scipy.optimize import linear_sum_assignment

from crowdsim.batch import CrowdBatch
from crowdsim.observation import HUMAN_DIM
from crowdsim.perception.detector import (
    Detections,
    LidarDetector,
    ParametricDetector,
    obstacle_geometry,
    parametric_draws,
)
from crowdsim.perception.fused import (
    _NO_PAIRS,
    _RESERVE,
    _assigned_update_and_rows,
    _crowd,
    _crowd_rows,
    _detect_and_track,
    _scan_and_track,
)
from crowdsim.perception.info import PerceptionInfo, _info, _truth_tracks
from crowdsim.perception.presets import PerceptionConfig, perception_config
from crowdsim.perception.tracker import (
    _COMPETING,
    MultiObjectTracker,
    Tracks,
)

#: about how many of a LiDAR's uniforms are drawn at once (whole scans: at least one)
_SCAN_BLOCK = 2048


class PerceivedCrowd(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replace the true crowd in a crowdsim observation by the crowd a detector and tracker report.

    Each step the detector looks at the world (true positions, or LiDAR rays in the pymunk space), the
    tracker updates its tracks, and the ``humans`` rows are rebuilt from the confirmed tracks with
    :func:`crowdsim.observation.build_observation` -- the nearest ``max_humans`` of them; fewer tracks leave
    padded rows. The robot's own state and the static map stay exact (odometry and a known map). The
    observation space is the wrapped env's.

    Perception draws from its own generator, seeded by ``seed`` and the episode's case seed, so a case is
    perceived the same way whatever ran before it.

    :param env: a crowdsim environment (``env.unwrapped`` has ``state()`` and ``world``).
    :param level: a preset of :data:`crowdsim.perception.PRESETS` or a :class:`PerceptionConfig`.
    :param seed: seed of the perception noise.
    :param params: overrides of the level's detector and tracker fields (``miss_prob=0.2``, ``birth_hits=2``).

    Example::

        env = PerceivedCrowd(gym.make("crowdsim/CircleCrossing-v0"), level="paper", miss_prob=0.2)
        obs, info = env.reset(seed=1000)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        info["perception"].n_tracks
    """

    def __init__(
        self, env: gym.Env, level: str | PerceptionConfig = "paper", seed: int = 0, **params: Any
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, level=level, seed=seed, **params)
        gym.ObservationWrapper.__init__(self, env)
        base = self._base = env.unwrapped  # the innermost env, read every step
        if not (hasattr(base, "state") and hasattr(base, "config")):
            raise TypeError(f"PerceivedCrowd needs a crowdsim environment, got {type(base).__name__}")
        if int(seed) != seed or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        config = perception_config(level, **params)
        dt = float(base.config.time_step)
        self.config = replace(config, tracker=replace(config.tracker, dt=dt))
        self.level = level if isinstance(level, str) else "custom"
        self.seed = int(seed)
        self.max_humans = int(base.config.max_humans)
        self.tracker = MultiObjectTracker(self.config.tracker)
        self.last: PerceptionInfo | None = None
        self._rng = np.random.default_rng(self.seed)
        self._sites = np.zeros((0, 2))
        self._episodes = 0
        self._geometry: tuple | None = None  # (world, the LiDAR's fixed arguments for it): read once
        self._fused = False  # whether this episode's steps run as _fused_observation (set at reset)
        self._episode: tuple = ()  # the fused kernel's arguments that stay for the episode (set at reset)
        self._n_humans = 0
        self._parametric = isinstance(self.config.detector, ParametricDetector)
        self._truth = False  # whether this episode's truth is read from the batch's arrays (set at reset)
        self._track_radius = float(self.config.track_radius)
        detector = self.config.detector
        # parametric_draws' settings as Python numbers (it indexes them every step)
        self._draw_settings: tuple = ()
        if isinstance(detector, ParametricDetector):
            self._draw_settings = tuple(float(value) for value in detector._params[:3])
        # the scans' uniforms (lidar_draws: the rays' then the clusters', the same numbers in the same order
        # as its two calls) are drawn for several scans at once by one call into one block, which the kernel
        # reads frame by frame (numpy's call costs about as much as 300 of its numbers): the generator runs
        # ahead of the scans by the block's unread frames, wound back (PCG64.advance) before anything
        # else draws from it
        self._scan_width = self._scan_noise = 0
        self._scan_frames = self._scan_frame = 0  # frames in the block, the next one to read
        if isinstance(detector, LidarDetector):
            n_rays = int(detector.n_rays)
            self._scan_noise = n_rays + n_rays % 2 if detector.range_std > 0 else 0
            n_uniform = n_rays // int(detector.min_points) if detector.miss_prob > 0 else 0
            self._scan_width = self._scan_noise + n_uniform
            self._scan_frames = self._scan_frame = max(1, _SCAN_BLOCK // max(self._scan_width, 1))
        self._scan_block = np.empty(self._scan_frames * self._scan_width)

    # -- gymnasium ----------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        case_seed = info.get("case_seed")
        # a layout reset has no case seed: count episodes instead, still deterministic per wrapper seed
        key = [self.seed, 0, int(case_seed)] if case_seed is not None else [self.seed, 1, self._episodes]
        self._episodes += 1
        self._rng = np.random.default_rng(key)
        self._scan_frame = self._scan_frames  # the new generator has drawn no block
        self.tracker.reset()
        self._fused = self._fuses()
        self._truth = self.config.detector is None and _single_world(self._base)
        if self.config.detector is not None:
            state = self.env.unwrapped.state()
            self._sites = self.config.detector.start(self._rng, state["robot_position"], _heading(state))
            if self._fused:
                self._episode = self._episode_arguments()
            for _ in range(self.config.warmup):  # the world stands still: the same frame, perceived again
                self.observation(obs)
        return self.observation(obs), {**info, "perception": self.last}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs = self._fused_observation(obs) if self._fused else self.observation(obs)
        return obs, reward, terminated, truncated, {**info, "perception": self.last}

    def observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Perceive the current world and rebuild the crowd rows of ``observation`` from the tracks."""
        if self._fused:
            return self._fused_observation(observation)
        if self._truth:
            self.last = self._truth_info()
            return observation  # the truth's rows are the env's own (every human fits: n <= max_humans)
        state = self.env.unwrapped.state()
        detections, tracks = self.perceive(state)
        self.last = _info(detections, tracks, len(state["human_positions"]))
        if self.config.detector is None:
            return observation  # the truth's rows are the env's own (every human fits: n <= max_humans)
        return self.crowd_observation(observation, state, tracks)

    def _fuses(self) -> bool:
        """Whether this episode's steps run as :meth:`_fused_observation`: a single-world
        :class:`~crowdsim.batch.CrowdBatch` (the kernels read its arrays) seen by a parametric detector or by
        a LiDAR casting in its world."""
        detector = self.config.detector
        if not _single_world(self._base):
            return False
        if isinstance(detector, ParametricDetector):
            return True
        return isinstance(detector, LidarDetector) and getattr(self._base, "world", None) is not None

    def _truth_info(self) -> PerceptionInfo:
        """:func:`_info` of :func:`_truth_tracks` read from a single-world batch's arrays: the same copies
        and indices, without ``state()``'s other copies (every pedestrian is followed, no track is
        false)."""
        sim = self._base.sim
        humans = sim.positions[0, 1:]
        index = np.arange(len(humans))
        velocities = sim.velocities[0, 1:].copy()
        return PerceptionInfo._of(humans.copy(), index, index, humans.copy(), velocities, index, 0, 0)

    def _episode_scene(self, world) -> tuple:
        """The LiDAR scene's fixed parts for ``world`` (see :meth:`LidarDetector.scene`): the agents' radii
        with the obstacles' geometry, the rays' start distance, first angle and spacing as one array, and
        the rays' unit vectors, read once per world: each reset builds a new world, whose obstacles never
        move and whose agents keep their radii (their positions are the batch's, read by the kernel)."""
        if self._geometry is None or self._geometry[0] is not world:
            geometry = obstacle_geometry(world.obstacle_shapes)
            radii = np.asarray(world.radii, dtype=np.float64)
            scene = self.config.detector.scene(world, 0.0, geometry, radii)
            unit, first, step = self.config.detector._rays
            self._geometry = (world, (*scene[1:6], np.array([scene[8], first, step]), unit))
        return self._geometry[1]

    def _episode_arguments(self) -> tuple:
        """The fused kernel's arguments that stay for the episode, as one tuple: the batch's arrays
        (updated in place by every step), the tracks' radius, then the scene (LiDAR: see
        :meth:`_episode_scene`), the detector's settings and the draw block with the noise's count and a
        scan's (LiDAR), or the settings and the clutter sites (parametric)."""
        sim, detector = self._base.sim, self.config.detector
        world = (sim.positions, sim.velocities, sim.goals, sim.radii)
        self._n_humans = sim.positions.shape[1] - 1
        if self._parametric:
            return world, self._track_radius, detector._params, self._sites
        scene = self._episode_scene(sim.world(0))
        draws = (self._scan_block, self._scan_noise, self._scan_width)
        return (world, self._track_radius, scene, detector._params, draws)

    def _fused_observation(self, observation: dict) -> dict[str, np.ndarray]:
        """:meth:`perceive`, :func:`_info` and :meth:`crowd_observation` in one kernel call (the Hungarian
        solver called back from it when detections compete), or finished here when the tracker needs room
        first: the same numbers, without the per-step Python of the parts."""
        tracker = self.tracker
        # the observation's crowd rows, filled by the kernel (fresh arrays: an observation is kept)
        rows = np.zeros((self.max_humans, HUMAN_DIM), dtype=np.float32)
        mask = np.zeros(self.max_humans, dtype=np.float32)
        if self._parametric:
            draws = parametric_draws(self._rng, self._n_humans, len(self._sites), self._draw_settings)
            done = _detect_and_track(
                self._episode, tracker._table, tracker._n, tracker._next_id, rows, mask, draws
            )
        else:
            if self._geometry[0] is not self._base.sim.world(0):  # the inner env was reset past us
                self._episode = self._episode_arguments()
            frame = self._scan_frame
            if frame == self._scan_frames:  # the block is read: draw the next frames' numbers
                if self._scan_width:
                    self._rng.random(out=self._scan_block)
                frame = 0
            self._scan_frame = frame + 1
            done = _scan_and_track(
                self._episode, tracker._table, tracker._n, tracker._next_id, rows, mask, frame
            )
        if done[0] == _RESERVE:  # no room for the detections: grow the table, then gate and finish here
            k = done[4]
            z, labels = done[3][: 2 * k].view(np.float64).reshape(k, 2), done[3][2 * k :]
            done = (_RESERVE, *self._reserve_and_finish(z, labels, rows, mask))
        _, tracker._n, tracker._next_id, packed, k, missed, false_tracks = done
        self.last = PerceptionInfo._packed(packed, k, missed, false_tracks)
        return {**observation, "humans": rows, "mask": mask}

    def _reserve_and_finish(self, z: np.ndarray, labels: np.ndarray, rows: np.ndarray, mask: np.ndarray):
        """The fused step's tracking and rows after the kernel found no room for the detections ``z``
        (their sources ``labels``): the table grown, then the gate, assignment and update here."""
        tracker = self.tracker
        tracker._reserve(len(z))
        status = tracker._gate(z)
        assigned_rows, assigned_cols = _NO_PAIRS, _NO_PAIRS
        if status == _COMPETING:
            assigned_rows, assigned_cols = linear_sum_assignment(tracker._costs[: tracker._n, : len(z)])
        world = self._episode[0]
        return _assigned_update_and_rows(
            status,
            assigned_rows,
            assigned_cols,
            tracker._costs,
            tracker._state,
            tracker._books,
            tracker._n,
            z,
            labels,
            tracker._pairs,
            tracker._constants,
            tracker._next_id,
            *_crowd(*world, self._track_radius, rows, mask),
        )

    # -- perception ---------------------------------------------------------------------------------------
    def perceive(self, state: dict) -> tuple[Detections, Tracks]:
        """Detect and track one frame of the world ``state`` (``env.unwrapped.state()``)."""
        if self.config.detector is None:
            return _truth_tracks(state)
        self._rewind_scan_draws()
        world = self.env.unwrapped.world if hasattr(self.env.unwrapped, "world") else None
        detections = self.config.detector.detect(
            self._rng, state["robot_position"], _heading(state), state["human_positions"], self._sites, world
        )
        return detections, self.tracker.step(detections.positions, detections.sources)

    def _rewind_scan_draws(self) -> None:
        """Wind the generator back over the block's unread frames (see ``__init__``): it stands where
        scan-by-scan draws would have left it, for a draw made outside the fused steps."""
        unread = (self._scan_frames - self._scan_frame) * self._scan_width
        if unread:
            self._rng.bit_generator.advance(-unread)
        self._scan_frame = self._scan_frames

    def crowd_observation(self, observation: dict, state: dict, tracks: Tracks) -> dict[str, np.ndarray]:
        """``observation`` with its ``humans`` and ``mask`` built from ``tracks`` (nearest first if too many)."""
        if self.config.detector is None:
            radius, positions, velocities = (
                state["human_radii"],
                state["human_positions"],
                state["human_velocities"],
            )
        else:
            radius = np.full(len(tracks.positions), self.config.track_radius)
            positions, velocities = tracks.positions, tracks.velocities
        robot = np.ascontiguousarray(state["robot_position"], dtype=np.float64)
        goal = np.ascontiguousarray(state["robot_goal"], dtype=np.float64)
        # the goal direction by libm's atan2: numpy's arctan2 in crowdsim.observation.goal_frame may differ
        # from it in the last bit for some inputs (numpy's own cos and sin of it equal libm's); the scalar
        # libm call costs a sixth of numpy's
        angle = math.atan2(goal[1] - robot[1], goal[0] - robot[0])
        humans = np.zeros((self.max_humans, HUMAN_DIM), dtype=np.float32)
        mask = np.zeros(self.max_humans, dtype=np.float32)
        _crowd_rows(
            robot,
            np.ascontiguousarray(state["robot_velocity"], dtype=np.float64),
            float(state["robot_radius"]),
            goal,
            angle,
            np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 2),
            np.ascontiguousarray(velocities, dtype=np.float64).reshape(-1, 2),
            np.ascontiguousarray(radius, dtype=np.float64),
            humans,
            mask,
        )
        return {**observation, "humans": humans, "mask": mask}


def _single_world(base) -> bool:
    """Whether ``base`` steps a single-world :class:`~crowdsim.batch.CrowdBatch`, whose arrays the fused
    paths read in place of ``state()``'s copies."""
    sim = getattr(base, "sim", None)
    return isinstance(sim, CrowdBatch) and sim.num_envs == 1


def _heading(state: dict) -> float:
    """The robot faces its goal (the observation's x axis): the sensor's field of view is centred there."""
    delta = state["robot_goal"] - state["robot_position"]
    return math.atan2(float(delta[1]), float(delta[0]))
