"""``CrowdNavEnv``: a gymnasium environment with CrowdNav's semantics, backed by pymunk and batched ORCA."""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from crowdsim.actions import check_actions
from crowdsim.batch import CrowdBatch, CrowdConfig, ORCAParams
from crowdsim.observation import observation_space
from crowdsim.scenarios import AgentSpec, Layout, make_scenario

RESET_OPTIONS = ("layout",)


def build_config(
    scenario: str = "circle_crossing",
    *,
    scenario_kwargs: dict | None = None,
    human_num: int = 5,
    max_humans: int | None = None,
    randomize_attributes: bool = False,
    robot_visible: bool = True,
    time_step: float = 0.25,
    time_limit: float = 30.0,
    reward: str = "crowdnav",
    robot_radius: float = 0.3,
    robot_v_pref: float = 1.0,
    human_radius: float = 0.3,
    human_v_pref: float = 1.0,
    human_orca: ORCAParams | dict | None = None,
    observe_obstacles: bool | None = None,
) -> CrowdConfig:
    """Validate the environment options and turn them into a :class:`CrowdConfig` (see CrowdNavEnv)."""
    if isinstance(human_orca, dict):
        try:
            human_orca = ORCAParams(**human_orca)
        except TypeError as err:
            raise ValueError(f"bad human_orca option: {err}") from None
    return CrowdConfig(
        scenario=make_scenario(scenario, **(scenario_kwargs or {})),
        human_num=int(human_num),
        max_humans=int(human_num if max_humans is None else max_humans),
        robot=AgentSpec(float(robot_radius), float(robot_v_pref)),
        human=AgentSpec(float(human_radius), float(human_v_pref)),
        randomize_attributes=bool(randomize_attributes),
        robot_visible=bool(robot_visible),
        time_step=float(time_step),
        time_limit=float(time_limit),
        reward=reward,
        human_orca=human_orca or ORCAParams(),
        observe_obstacles=observe_obstacles,
    )


def draw_case_seed(np_random: np.random.Generator) -> int:
    """The case seed of an unseeded reset, drawn from the env's own generator (vector env slots too)."""
    return int(np_random.integers(2**31 - 1))


def check_reset_options(options: dict | None) -> Layout | None:
    if not options:
        return None
    unknown = set(options) - set(RESET_OPTIONS)
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; known: {list(RESET_OPTIONS)}")
    layout = options.get("layout")
    if layout is not None and not isinstance(layout, Layout):
        raise TypeError(f"options['layout'] must be a crowdsim.scenarios.Layout, got {type(layout).__name__}")
    return layout


class CrowdNavEnv(gym.Env):
    """A holonomic robot crossing a crowd of ORCA pedestrians (CrowdNav / RGL semantics).

    Defaults are the paper's setting: 5 humans, robot visible to the humans, time step 0.25 s, circle radius
    4 m or square width 20 m, radius 0.3 m, v_pref 1 m/s, time limit 30 s (RGL) with CrowdNav's rule that
    the episode times out once ``time >= time_limit - 1``.

    ``reset(seed=1000 + i)`` is CrowdNav test case ``i`` (seed 2000 + i: training case i). Without a seed
    a case seed is drawn from the env's own generator, so runs are still reproducible.

    Action: ``Box(-1, 1, (2,))`` = (vx, vy) / v_pref in the goal-aligned robot frame; longer vectors are scaled
    back to norm 1. Observation: see :mod:`crowdsim.observation`. ``info`` carries ``is_success``,
    ``collision``, ``timeout``, ``outcome``, ``min_dist`` (closest robot-human separation over the step),
    ``discomfort``, ``time``, ``case_seed`` (on reset) and more; world-frame state via :meth:`state`.

    A collision or success terminates the episode; the timeout truncates it (it is a time limit).

    :param scenario: ``circle_crossing``, ``square_crossing``, ``pillar_crossing``, ``corridor`` or a
        :class:`~crowdsim.scenarios.Scenario`.
    :param scenario_kwargs: options of the scenario (``circle_radius``, ``square_width``, ...).
    :param human_num: number of pedestrians.
    :param max_humans: rows of the ``humans`` observation (padding with mask 0); default ``human_num``.
    :param randomize_attributes: humans' v_pref ~ U(0.5, 1.5) and radius ~ U(0.3, 0.5) (CrowdNav).
    :param robot_visible: whether humans see (and avoid) the robot; False is the SARL/RGL setting.
    :param time_step: simulation step (s).
    :param time_limit: episode time limit (s); RGL 30, CrowdNav 25.
    :param reward: ``"crowdnav"`` -- the discomfort term (d - 0.2) * 0.5 is multiplied by the time step as
        CrowdNav's code does -- or ``"paper"`` -- eq. 1 of the paper as printed, without that factor.
    :param robot_radius: robot radius (m).
    :param robot_v_pref: robot preferred (and maximum) speed (m/s).
    :param human_radius: human radius (m) when attributes are not randomised.
    :param human_v_pref: human preferred speed (m/s) when attributes are not randomised.
    :param human_orca: the humans' ORCA parameters (:class:`~crowdsim.batch.ORCAParams` or a dict).
    :param observe_obstacles: add obstacle edges to the observation (default: when the map has obstacles).
    :param render_mode: ``"rgb_array"`` or ``"human"``.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 4}

    def __init__(self, scenario="circle_crossing", *, render_mode: str | None = None, **options: Any) -> None:
        super().__init__()
        try:
            config = build_config(scenario, **options)
        except TypeError as err:
            valid = [name for name in inspect.signature(build_config).parameters if name != "scenario"]
            raise TypeError(f"{err}; valid CrowdNavEnv options: {valid}") from None
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; choose from {self.metadata['render_modes']}"
            )
        self.render_mode = render_mode
        self.sim = CrowdBatch(config, num_envs=1)
        self.config = config
        self.observation_space = observation_space(config.max_humans, self.sim.max_segments)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.case_seed: int | None = None
        self._renderer = None
        self._needs_reset = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        layout = check_reset_options(options)
        if layout is None:
            self.case_seed = int(seed) if seed is not None else draw_case_seed(self.np_random)
            layout = self.sim.generate(self.case_seed)
        else:
            self.case_seed = None
        self.sim.reset_env(0, layout)
        self._needs_reset = False
        if self.render_mode == "human":
            self.render()
        return self._observation(), {"case_seed": self.case_seed, "time": 0.0}

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        action = check_actions(action)
        result = self.sim.step(action[None], checked=True)
        terminated, truncated = bool(result.terminated[0]), bool(result.truncated[0])
        self._needs_reset = terminated or truncated
        if self.render_mode == "human":
            self.render()
        return self._observation(), float(result.rewards[0]), terminated, truncated, result.info(0)

    def _observation(self) -> dict[str, np.ndarray]:
        return {key: value[0] for key, value in self.sim.observe().items()}

    def state(self) -> dict[str, np.ndarray]:
        """World-frame positions, velocities, goals and radii of robot and humans, and the time."""
        return self.sim.state(0)

    @property
    def world(self):
        """The pymunk :class:`~crowdsim.world.World` of the current episode."""
        return self.sim.world(0)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from crowdsim.render import Renderer  # matplotlib only when rendering

        if self._renderer is None:
            self._renderer = Renderer(self.config.scenario.view, interactive=self.render_mode == "human")
        frame = self._renderer.draw(self.world, self.state())
        return frame if self.render_mode == "rgb_array" else None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
