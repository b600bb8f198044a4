"""A run-long log of what a shield did, printed when the env closes."""

from __future__ import annotations

from typing import Any

import gymnasium as gym


class ShieldLog(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Counts what the shield below it did over the whole run (all episodes) and prints it on ``close()``.

    rl_zoo3's enjoy / record_video print rewards only; this line shows whether and how often the fallback drove.
    """

    def __init__(self, env: gym.Env, verbose: int = 1) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, verbose=verbose)
        gym.Wrapper.__init__(self, env)
        self.verbose = verbose
        self.steps = self.fallback_steps = self.episodes = self.failsafe_steps = 0
        self._closed = False

    def step(self, action: Any):
        observation, reward, terminated, truncated, info = self.env.step(action)
        shield = info.get("shield", {})
        self.steps += 1
        self.fallback_steps += bool(shield.get("active", False))
        self.failsafe_steps += bool(shield.get("failsafe", False))
        self.episodes += bool(terminated or truncated)
        return observation, reward, terminated, truncated, info

    def summary(self) -> dict[str, Any]:
        """Steps, steps driven by the fallback, their share, fail-safe steps and finished episodes so far."""
        return {
            "steps": self.steps,
            "fallback_steps": self.fallback_steps,
            "fallback_share": self.fallback_steps / self.steps if self.steps else float("nan"),
            "failsafe_steps": self.failsafe_steps,
            "episodes": self.episodes,
        }

    def close(self) -> None:
        if self.verbose > 0 and not self._closed and self.steps:
            s = self.summary()
            print(
                f"Shield: the fallback drove {s['fallback_steps']}/{s['steps']} steps "
                f"({100 * s['fallback_share']:.1f} %), fail-safe {s['failsafe_steps']}, "
                f"{s['episodes']} episodes, threshold {self.env.get_wrapper_attr('threshold'):.4g}"
            )
        self._closed = True
        super().close()
