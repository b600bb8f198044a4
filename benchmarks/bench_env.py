"""Simulator throughput: single-env steps/s, vector-env steps/s at B = 1, 64, 512, 500-case evaluation time.

Run: ``python benchmarks/bench_env.py``.  The vector figures are env-steps/s (B sub-env steps per call);
the ratio column compares each with the single environment measured in the same run.
"""

from __future__ import annotations

import time

import numpy as np

from crowdsim import CrowdNavEnv, CrowdNavVectorEnv, LinearPolicy, ORCAPolicy
from crowdsim.rollout import case_seeds, rollout


def _single_env_rate(n_steps: int = 2000) -> float:
    env = CrowdNavEnv()
    env.reset(seed=1000)
    action = np.array([0.6, 0.2])
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - start)


def _vector_env_rate(num_envs: int, n_calls: int) -> float:
    venv = CrowdNavVectorEnv(num_envs)
    venv.reset(seed=1000)
    actions = np.tile([0.6, 0.2], (num_envs, 1))
    start = time.perf_counter()
    for _ in range(n_calls):
        venv.step(actions)
    return num_envs * n_calls / (time.perf_counter() - start)


def _evaluation_time(policy, scenario: str) -> float:
    start = time.perf_counter()
    rollout(policy, case_seeds(500), env_kwargs={"scenario": scenario})
    return time.perf_counter() - start


def main() -> None:
    single = _single_env_rate()
    print(f"single env (5 humans, ORCA humans):      {single:10.0f} steps/s   1.00x")
    for num_envs, calls in ((1, 1000), (64, 200), (512, 40)):
        rate = _vector_env_rate(num_envs, calls)
        print(f"vector env B={num_envs:<4d}                      {rate:10.0f} steps/s {rate / single:6.2f}x")
    for scenario in ("circle_crossing", "square_crossing"):
        for policy in (ORCAPolicy(), LinearPolicy()):
            seconds = _evaluation_time(policy, scenario)
            print(
                f"500-case evaluation {scenario:16s} {type(policy).__name__:12s} {seconds:6.2f} s (target < 5 s)"
            )


if __name__ == "__main__":
    main()
