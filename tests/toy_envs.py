"""Small gymnasium envs and Minari helpers for the AWAC / extractor tests (no crowd simulator needed)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

GOOD_ACTION = 0.5


def crowd_space(max_humans: int = 5) -> spaces.Dict:
    """The crowd observation space: rotated robot state (6), per-human features (max_humans, 7), mask."""
    return spaces.Dict(
        robot=spaces.Box(-np.inf, np.inf, (6,), np.float32),
        humans=spaces.Box(-np.inf, np.inf, (max_humans, 7), np.float32),
        mask=spaces.Box(0.0, 1.0, (max_humans,), np.float32),
    )


class MixedBanditEnv(gym.Env):
    """One-step task: reward ``1 - |a - 0.5|``; the 2-D observation is irrelevant noise."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._obs = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return self._obs, {}

    def step(self, action):
        reward = float(bandit_reward(np.asarray(action).reshape(1, -1))[0])
        return self._obs, reward, True, False, {"is_success": reward > 0.9}


def bandit_reward(actions: np.ndarray) -> np.ndarray:
    return 1.0 - np.abs(actions[:, 0] - GOOD_ACTION)


class ToyCrowdEnv(gym.Env):
    """
    A tiny crowd task on the crowd observation space: reach a goal 4 m ahead among 0..max_humans walkers that
    move in straight lines. Reward: progress towards the goal, -0.25 on collision, +1 at the goal.
    """

    dt = 0.25
    radius = 0.3

    def __init__(self, max_humans: int = 5, max_steps: int = 20) -> None:
        self.max_humans = max_humans
        self.max_steps = max_steps
        self.observation_space = crowd_space(max_humans)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        self.pos = np.zeros(2)
        self.vel = np.zeros(2)
        self.goal = np.array([0.0, 4.0])
        self.n_humans = int(self.np_random.integers(0, self.max_humans + 1))
        self.h_pos = self.np_random.uniform(-3, 3, (self.n_humans, 2)) + np.array([0.0, 2.0])
        self.h_vel = self.np_random.uniform(-0.5, 0.5, (self.n_humans, 2))
        return self._obs(), {}

    def _obs(self) -> dict[str, np.ndarray]:
        to_goal = self.goal - self.pos
        rot = np.arctan2(to_goal[1], to_goal[0])
        c, s = np.cos(rot), np.sin(rot)

        def rotate(v: np.ndarray) -> np.ndarray:
            return np.stack([v[..., 0] * c + v[..., 1] * s, v[..., 1] * c - v[..., 0] * s], axis=-1)

        robot = np.array([np.linalg.norm(to_goal), 1.0, 0.0, self.radius, *rotate(self.vel)], np.float32)
        humans = np.zeros((self.max_humans, 7), np.float32)
        rel = self.h_pos - self.pos
        n = self.n_humans
        humans[:n, 0:2] = rotate(rel)
        humans[:n, 2:4] = rotate(self.h_vel)
        humans[:n, 4] = self.radius
        humans[:n, 5] = np.linalg.norm(rel, axis=1)
        humans[:n, 6] = 2 * self.radius
        mask = np.zeros(self.max_humans, np.float32)
        mask[:n] = 1.0
        return {"robot": robot, "humans": humans, "mask": mask}

    def step(self, action):
        to_goal = self.goal - self.pos
        rot = np.arctan2(to_goal[1], to_goal[0])
        a = np.clip(np.asarray(action, dtype=float).reshape(2), -1, 1)
        a = a / max(1.0, np.linalg.norm(a))
        # goal-aligned frame -> world frame
        self.vel = np.array(
            [a[0] * np.cos(rot) - a[1] * np.sin(rot), a[0] * np.sin(rot) + a[1] * np.cos(rot)]
        )
        before = np.linalg.norm(to_goal)
        self.pos = self.pos + self.vel * self.dt
        self.h_pos = self.h_pos + self.h_vel * self.dt
        self.t += 1
        dist = np.linalg.norm(self.goal - self.pos)
        collision = bool(np.any(np.linalg.norm(self.h_pos - self.pos, axis=1) < 2 * self.radius))
        reached = bool(dist < self.radius)
        reward = (before - dist) * 0.5 + (1.0 if reached else 0.0) - (0.25 if collision else 0.0)
        terminated = reached or collision
        truncated = not terminated and self.t >= self.max_steps
        return self._obs(), float(reward), terminated, truncated, {"is_success": reached}


def collect_episodes(
    env: gym.Env, policy: Callable[[Any, np.random.Generator], np.ndarray], n_episodes: int, seed: int = 0
) -> list:
    """Roll ``policy(obs, rng)`` out into Minari ``EpisodeBuffer`` s (T + 1 observations per episode)."""
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        done = False
        while not done:
            action = np.asarray(policy(obs, rng), dtype=np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terms.append(terminated)
            truncs.append(truncated)
            done = terminated or truncated
        if isinstance(observations[0], dict):
            stacked: Any = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
        else:
            stacked = np.stack(observations)
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=stacked,
                actions=np.stack(actions),
                rewards=rewards,
                terminations=terms,
                truncations=truncs,
                infos={},
            )
        )
    return episodes


def make_dataset(
    dataset_id: str, episodes: list, observation_space: spaces.Space, action_space: spaces.Space
):
    """Write episode buffers as a local Minari dataset (under $MINARI_DATASETS_PATH)."""
    import warnings

    import minari

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # metadata fields (author, description, ...) we do not fill
        return minari.create_dataset_from_buffers(
            dataset_id,
            episodes,
            observation_space=observation_space,
            action_space=action_space,
            algorithm_name="test",
        )


def mixed_bandit_policy(obs: Any, rng: np.random.Generator) -> np.ndarray:
    """Half good (around +0.5), half bad (around -0.5) actions: a mixed-quality behaviour policy."""
    centre = GOOD_ACTION if rng.random() < 0.5 else -GOOD_ACTION
    return np.clip(centre + 0.05 * rng.standard_normal(1), -1, 1)


def noisy_goal_policy(obs: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """Towards the goal (x axis of the goal-aligned frame) with noise."""
    return np.clip(np.array([0.8, 0.0]) + 0.4 * rng.standard_normal(2), -1, 1)
