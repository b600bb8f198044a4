"""Perception overhead: steps/s of the bare circle-crossing env and of it wrapped in ``PerceivedCrowd``.

Run: ``python benchmarks/bench_perception.py [--steps N]``.  Every figure is measured in the same run and
the ratio column is wrapped / bare (target: >= 0.5 for the parametric levels, i.e. at most twice the cost
of a bare step).  The ``lidar`` level casts its rays one pymunk query at a time and is shown for what it
costs, not held to the target.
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
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    bare = _rate(CrowdNavEnv(), args.steps)
    print(f"{'bare CrowdNavEnv':28s} {bare:9.0f} steps/s   1.00x")
    for level in LEVELS:
        rate = _rate(PerceivedCrowd(CrowdNavEnv(), level=level), args.steps)
        ratio = rate / bare
        held = level != "lidar"
        verdict = ("ok" if ratio >= TARGET else "BELOW TARGET") if held else "(not held to the target)"
        print(f"{'PerceivedCrowd ' + level:28s} {rate:9.0f} steps/s {ratio:6.2f}x  {verdict}")


if __name__ == "__main__":
    main()
