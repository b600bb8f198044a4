"""Evaluating a policy under perception: the cases side by side, each in its own :class:`PerceivedCrowd`.

The counterpart of :func:`crowdsim.rollout.rollout` (same :class:`~crowdsim.rollout.Episode` records, so
:func:`crowdsim.rollout.summarize` and the plots take them): one batched ``predict`` per step for every
robot, while each case's world is stepped and perceived by its own wrapped environment (the detector and
tracker keep per-episode state).  Each episode's ``extras`` hold, per step, what the policy was shown:
``tracks`` (T, max_humans, 2) world-frame positions of the tracks in the observation (NaN rows: padding),
``missed``, ``false_tracks`` and ``n_detections``, beside whatever ``on_step`` returns.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from crowdsim.batch import polygon_edges
from crowdsim.env import CrowdNavEnv
from crowdsim.observation import stack_observations, to_world_frame
from crowdsim.perception.presets import PerceptionConfig
from crowdsim.perception.wrapper import PerceivedCrowd
from crowdsim.rollout import Episode


def perceived_rollout(
    policy,
    seeds: Sequence[int],
    *,
    env_kwargs: dict | None = None,
    level: str | PerceptionConfig = "paper",
    perception_seed: int = 0,
    params: dict | None = None,
    on_step: Callable[[dict, np.ndarray, np.ndarray], dict | None] | None = None,
) -> list[Episode]:
    """Run ``policy`` once on each case seed under perception ``level``; episodes in seed order.

    :param policy: SB3-style ``predict`` on batched crowd observations (see :func:`crowdsim.rollout.rollout`).
    :param seeds: case seeds.
    :param env_kwargs: ``CrowdNavEnv`` options.
    :param level: perception preset name or config.
    :param perception_seed: the wrappers' seed (see :class:`PerceivedCrowd`).
    :param params: overrides of the level's detector / tracker fields.
    :param on_step: ``f(obs, actions, active) -> dict of (B,) arrays``, stored per step in ``extras``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("no case seeds to run")
    act = policy.predict if hasattr(policy, "predict") else None
    if act is None:
        raise TypeError("policy must have an SB3-style predict()")
    envs = [
        PerceivedCrowd(CrowdNavEnv(**(env_kwargs or {})), level, seed=perception_seed, **(params or {}))
        for _ in seeds
    ]
    obs = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds, strict=True)]
    if hasattr(policy, "start"):
        policy.start(seeds)
    n = len(seeds)
    active = np.ones(n, dtype=bool)
    logs = [_EpisodeLog(env) for env in envs]
    while active.any():
        batch = stack_observations(obs)
        actions = np.asarray(act(batch, deterministic=True)[0], dtype=np.float64).reshape(n, 2)
        extra = (on_step(batch, actions, active.copy()) or {}) if on_step is not None else {}
        for b in np.flatnonzero(active):
            logs[b].before_step(envs[b], batch, b, {k: v[b] for k, v in extra.items()})
            obs[b], reward, terminated, truncated, info = envs[b].step(actions[b])
            logs[b].after_step(envs[b], reward, info)
            active[b] = not (terminated or truncated)
    return [log.episode(env, seed) for log, env, seed in zip(logs, envs, seeds, strict=True)]


class _EpisodeLog:
    """Per-step records of one case, turned into an :class:`Episode` at the end."""

    def __init__(self, env: PerceivedCrowd) -> None:
        state = env.unwrapped.state()
        self.robot, self.humans = [state["robot_position"]], [state["human_positions"]]
        self.rewards: list[float] = []
        self.separations: list[float] = []
        self.extras: dict[str, list] = {}
        self.outcome, self.time = "", 0.0

    def before_step(self, env: PerceivedCrowd, batch: dict, row: int, extra: dict) -> None:
        state = env.unwrapped.state()
        humans, mask = batch["humans"][row], batch["mask"][row] > 0.5
        delta = state["robot_goal"] - state["robot_position"]
        angle = np.arctan2(delta[1], delta[0])
        world = to_world_frame(humans[:, :2].astype(np.float64), np.cos([angle]), np.sin([angle]))
        tracks = np.where(mask[:, None], world + state["robot_position"], np.nan)
        info = env.last
        values = {
            "tracks": tracks,
            "missed": info.missed,
            "false_tracks": info.false_tracks,
            "n_detections": info.n_detections,
            **extra,
        }
        for key, value in values.items():
            self.extras.setdefault(key, []).append(value)

    def after_step(self, env: PerceivedCrowd, reward: float, info: dict) -> None:
        state = env.unwrapped.state()
        self.robot.append(state["robot_position"])
        self.humans.append(state["human_positions"])
        self.rewards.append(float(reward))
        self.separations.append(float(info.get("min_dist", np.nan)))
        self.outcome, self.time = info["outcome"], float(info["time"])

    def episode(self, env: PerceivedCrowd, seed: int) -> Episode:
        base = env.unwrapped
        layout = base.sim.layout(0)
        return Episode(
            case_seed=seed,
            outcome=self.outcome,
            time=self.time,
            robot=np.stack(self.robot),
            humans=np.stack(self.humans),
            robot_goal=layout.robot_goal,
            human_goals=layout.human_goals,
            radii=base.sim.radii[0].copy(),
            dt=base.config.time_step,
            rewards=np.asarray(self.rewards),
            separations=np.asarray(self.separations),
            extras={key: np.asarray(values) for key, values in self.extras.items()},
            obstacles=polygon_edges(layout.obstacles),
        )
