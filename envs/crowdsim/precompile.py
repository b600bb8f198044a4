"""Compile crowdsim's numba kernels before they are needed, several at a time: ``python -m crowdsim.precompile``.

numba compiles a kernel the first time a process calls it and caches it on disk (:mod:`crowdsim.compiled`).
After an install, or after any change to the simulator's sources, whatever runs first therefore waits for the
compiler, one kernel after another: about 16 s before the paper preset's first dataset episode, on the path
every later stage waits for, and twice that again inside its evaluations. The set-up scripts run this module
instead. It runs small workloads that call every kernel the package's own jobs use (single envs and
batches, free space and obstacles, every scenario's placement, perception, ``crowdsim.orca.solve``), each in
its own spawned process, as many at once as the machine has cores. A kernel that another process has
already cached is loaded, not compiled again. With a warm cache it only loads them (a few seconds).

The workloads run with the environment's numba settings (``NUMBA_NUM_THREADS``, the threading layer): a
process started with others would not find these kernels in the cache (their stamp holds the settings) and
would compile its own.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np

from crowdsim.processes import spawn_pool

#: cases of the batched workloads: enough agents (six per case in circle crossing) for the parallel kernels
BATCH_CASES = 400


def _free_single() -> None:
    """A single env in free space, driven by ORCA and by the straight-line policy: the serial kernels."""
    from crowdsim import CrowdNavEnv, LinearPolicy, ORCAPolicy
    from crowdsim.observation import as_batch, finite_rows

    env = CrowdNavEnv()
    observation, _ = env.reset(seed=0)
    for policy in (ORCAPolicy(), LinearPolicy()):
        observation, *_ = env.step(policy.predict(observation)[0])
    finite_rows(as_batch(observation)[0])  # the shield's check of the env's own (float32) observation


def _free_batch() -> None:
    """A batch of circle-crossing cases under ORCA: the parallel step, observation and robot-ORCA kernels."""
    from crowdsim import ORCAPolicy
    from crowdsim.rollout import case_seeds, rollout

    rollout(ORCAPolicy(), case_seeds(BATCH_CASES), env_kwargs={"scenario": "circle_crossing"})


def _obstacles_small() -> None:
    """Small pillar-crossing and corridor batches, recorded as datasets are: the serial kernels among walls,
    which a single env among walls runs too."""
    from crowdsim import LinearPolicy, ORCAPolicy
    from crowdsim.rollout import case_seeds, rollout

    for scenario in ("pillar_crossing", "corridor"):
        rollout(ORCAPolicy(), case_seeds(2), env_kwargs={"scenario": scenario}, record=True)
    rollout(LinearPolicy(), case_seeds(2), env_kwargs={"scenario": "pillar_crossing"})


def _obstacles_batch() -> None:
    """A batch of pillar-crossing cases under ORCA: the parallel kernels among walls."""
    from crowdsim import ORCAPolicy
    from crowdsim.rollout import case_seeds, rollout

    rollout(ORCAPolicy(), case_seeds(BATCH_CASES), env_kwargs={"scenario": "pillar_crossing"})


def _placements() -> None:
    """Every scenario's batched and single placement, and a recorded square-crossing batch (a dataset's)."""
    from crowdsim import CrowdNavEnv, ORCAPolicy
    from crowdsim.rollout import case_seeds, rollout
    from crowdsim.scenarios import SCENARIOS

    for scenario in SCENARIOS:
        CrowdNavEnv(scenario=scenario).reset(seed=0)
    rollout(ORCAPolicy(), case_seeds(4), env_kwargs={"scenario": "square_crossing"}, record=True)


def _perception() -> None:
    """A few steps of each perception level's detector and tracker."""
    from crowdsim import ORCAPolicy
    from crowdsim.perception.presets import PRESETS
    from crowdsim.perception.rollout import perceived_rollout

    for level in PRESETS:
        perceived_rollout(ORCAPolicy(), [1000], level=level, env_kwargs={"time_limit": 1.0})


def _solver() -> None:
    """``crowdsim.orca.solve`` on a batched scene, without and with walls (its input checks)."""
    from crowdsim import orca

    positions = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.5]]])
    preferred = np.array([[[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]]])
    walls = orca.Obstacles.from_segments([[[2.0, -1.0], [2.0, 1.0]]])
    settings = dict(dt=0.25, time_horizon=5.0, neighbor_dist=10.0, max_neighbors=10, time_horizon_obst=5.0)
    for obstacles in (None, walls):
        orca.solve(positions, np.zeros_like(positions), 0.3, preferred, 1.0, obstacles=obstacles, **settings)


#: the workloads, the longest-compiling first (so that the last to start are short)
WORKLOADS: dict[str, Callable[[], None]] = {
    "batch, free space": _free_batch,
    "single env, free space": _free_single,
    "batch, obstacles": _obstacles_batch,
    "small batches, obstacles": _obstacles_small,
    "placements": _placements,
    "perception": _perception,
    "ORCA solver": _solver,
}


def _run(name: str) -> tuple[str, float]:
    start = time.perf_counter()
    WORKLOADS[name]()
    return name, time.perf_counter() - start


def precompile(
    processes: int | None = None, names: list[str] | None = None, verbose: bool = True
) -> dict[str, float]:
    """Run the workloads ``names`` (default: all of :data:`WORKLOADS`, in its order) in ``processes`` spawned
    processes (default: one per core); returns the seconds each took. A workload that fails raises here: the
    kernels it would have cached are then compiled on first use instead."""
    names = list(WORKLOADS) if names is None else list(names)
    unknown = [name for name in names if name not in WORKLOADS]
    if unknown:
        raise ValueError(f"unknown workload(s) {unknown}; known: {list(WORKLOADS)}")
    processes = max(1, min(processes or os.cpu_count() or 1, len(names)))
    seconds = {}
    with spawn_pool(processes) as pool:  # fresh processes: each compiles or loads on its own
        for name, took in pool.map(_run, names):
            seconds[name] = took
            if verbose:
                print(f"[precompile] {name}: {took:.1f} s", flush=True)
    return seconds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--processes", type=int, default=None, help="processes at once (default: one per core)"
    )
    parser.add_argument(
        "--workload", action="append", choices=list(WORKLOADS), help="only this workload (repeatable)"
    )
    args = parser.parse_args(argv)
    if args.processes is not None and args.processes < 1:
        parser.error(f"--processes must be >= 1, got {args.processes}")
    start = time.perf_counter()
    precompile(args.processes, args.workload)
    print(f"[precompile] crowdsim's kernels are cached ({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
