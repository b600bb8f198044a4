"""Reward shaping for online training on the crowd environments.

CrowdNav's reward is sparse: +1 on reaching the goal, -0.25 on a collision and a small discomfort penalty. An
agent exploring from scratch almost never reaches a goal 8 m away by chance, so online learners (PPO, SAC,
TQC) get a progress term on top: ``weight * (d_goal before - d_goal after)`` each step, read from the
observation's ``robot`` row (column ``dg``), so it works on the crowd observation alone. Evaluation always
uses the environment's own outcome (``is_success``), never this reward.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from crowdsim.observation import RobotColumn


class ProgressReward(gym.Wrapper):
    """Add ``weight`` times the step's progress towards the goal (metres) to the reward.

    The added terms telescope: over an episode they sum to ``weight * (d_start - d_end)``, at most
    ``weight * d_start`` (8 for the 8 m crossing at the default weight): it rewards heading for the goal, the sparse terms still tell a collision from a success.

    :param env: a crowd environment (``Dict`` observation with a ``robot`` row)
    :param weight: reward per metre of progress; must be finite and >= 0
    """

    def __init__(self, env: gym.Env, weight: float = 1.0) -> None:
        super().__init__(env)
        weight = float(weight)
        if not np.isfinite(weight) or weight < 0:
            raise ValueError(f"ProgressReward weight must be finite and >= 0, got {weight}")
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or "robot" not in space.spaces:
            raise TypeError(
                f"ProgressReward needs the crowd Dict observation with a 'robot' row, got {space}"
            )
        self.weight = weight
        self._distance = 0.0

    @staticmethod
    def _goal_distance(observation: dict[str, np.ndarray]) -> float:
        return float(observation["robot"][RobotColumn.GOAL_DISTANCE])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        observation, info = self.env.reset(seed=seed, options=options)
        self._distance = self._goal_distance(observation)
        return observation, info

    def step(self, action: Any):
        observation, reward, terminated, truncated, info = self.env.step(action)
        distance = self._goal_distance(observation)
        reward = float(reward) + self.weight * (self._distance - distance)
        self._distance = distance
        return observation, reward, terminated, truncated, info
