"""Perception overhead: steps/s of a bare crowdsim env and of it wrapped in ``PerceivedCrowd``.

Run: ``python benchmarks/bench_perception.py [--steps N] [--rounds R] [--scenario NAME]`` (default circle
crossing).  Every figure is measured in the same run, in CPU time of this process (time spent waiting for
a core while other jobs run does not count): the envs take turns for ``R`` rounds and each keeps its best
rate, so that what load remains (caches, memory bandwidth) hits the baseline and the wrapped envs alike.
The ratio column is wrapped / bare (target: >= 0.5 for every level, the ray-cast ``lidar`` included, i.e.
at most twice the cost of a bare step; with obstacles, ``--scenario pillar_crossing``, the rays are cast
at the pillar too).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from crowdsim import CrowdNavEnv
from crowdsim.perception import PerceivedCrowd

TARGET = 0.5
LEVELS = ("none", "ideal", "paper", "harsh", "lidar")


def _rate(env, n_steps: int) -> float:
    env.reset(seed=1000)
    action = np.array([0.6, 0.2])
    for _ in range(20):  # warm-up: numba kernels, scipy imports
        env.step(action)
    env.reset(seed=1000)
    start = time.process_time()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return n_steps / (time.process_time() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="steps per env and round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--scenario", default="circle_crossing", help="crowdsim scenario of every env")
    args = parser.parse_args()
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be >= 1")
    envs = {
        "bare": CrowdNavEnv(args.scenario),
        **{level: PerceivedCrowd(CrowdNavEnv(args.scenario), level=level) for level in LEVELS},
    }
    best = dict.fromkeys(envs, 0.0)
    for _ in range(args.rounds):
        for name, env in envs.items():
            best[name] = max(best[name], _rate(env, args.steps))
    bare = best["bare"]
    print(f"{'bare CrowdNavEnv ' + args.scenario:28s} {bare:9.0f} steps/s   1.00x")
    for level in LEVELS:
        rate = best[level]
        ratio = rate / bare
        verdict = "ok" if ratio >= TARGET else "BELOW TARGET"
        print(f"{'PerceivedCrowd ' + level:28s} {rate:9.0f} steps/s {ratio:6.2f}x  {verdict}")


if __name__ == "__main__":
    main()
