"""AWAC gradient steps per second: relational-graph actor and critics vs an MLP policy, in the same run.

Both models train offline on the same random crowd transitions (5 humans, a random number of them valid):

- graph: ``MultiInputPolicy`` on the crowd Dict observation (RelationalGraphExtractor for the actor and for each
  twin critic and target critic);
- MLP: ``MlpPolicy`` on the same observation flattened to 46 numbers (gymnasium's ``FlattenObservation``).

Usage: ``python benchmarks/bench_awac.py [--batch-size 256] [--steps 200] [--threads 1] [--device cpu]``

To compare two versions of the code, run this script from both checkouts in alternation on the same machine
and compare the medians (on a shared machine the load moves single runs by up to 2x). ``model.train`` draws
its minibatches as offline ``learn()`` does (``sb3_crowdswitch.replay.BufferTensors``, rebuilt from the
buffer filled below).
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation
from stable_baselines3.common.logger import Logger

from sb3_crowdswitch import AWAC

N_TRANSITIONS = 10_000


class RandomCrowdEnv(gym.Env):
    """Only its spaces matter: the offline benchmark never steps it."""

    def __init__(self, max_humans: int = 5) -> None:
        self.observation_space = spaces.Dict(
            robot=spaces.Box(-np.inf, np.inf, (6,), np.float32),
            humans=spaces.Box(-np.inf, np.inf, (max_humans, 7), np.float32),
            mask=spaces.Box(0.0, 1.0, (max_humans,), np.float32),
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def random_crowd(rng: np.random.Generator, n: int, max_humans: int) -> dict[str, np.ndarray]:
    mask = (np.arange(max_humans)[None] < rng.integers(0, max_humans + 1, (n, 1))).astype(np.float32)
    return {
        "humans": (rng.standard_normal((n, max_humans, 7)) * mask[..., None]).astype(np.float32),
        "mask": mask,
        "robot": rng.standard_normal((n, 6)).astype(np.float32),
    }


def fill_buffer(model: AWAC, data: dict, next_data: dict, flatten: FlattenObservation | None) -> None:
    buffer, rng = model.replay_buffer, np.random.default_rng(1)
    for target, source in ((buffer.observations, data), (buffer.next_observations, next_data)):
        if flatten is None:
            for key in target:
                target[key][:, 0] = source[key]
        else:
            # FlattenObservation's layout: the Dict keys in sorted order, each flattened
            target[:, 0] = np.concatenate(
                [source[k].reshape(N_TRANSITIONS, -1) for k in sorted(source)], axis=1
            )
    buffer.actions[:, 0] = rng.uniform(-1, 1, (N_TRANSITIONS, 2))
    buffer.rewards[:, 0] = rng.standard_normal(N_TRANSITIONS)
    buffer.dones[:, 0] = rng.random(N_TRANSITIONS) < 0.03
    buffer.full = True
    model.set_logger(Logger(folder=None, output_formats=[]))  # train() records; learn() would set one up


def steps_per_second(model: AWAC, batch_size: int, steps: int, repeats: int) -> float:
    model.train(gradient_steps=10, batch_size=batch_size)  # warm-up (allocator, lazy init)
    rates = []
    for _ in range(repeats):
        if model.device.type == "cuda":
            th.cuda.synchronize()
        start = time.perf_counter()
        model.train(gradient_steps=steps, batch_size=batch_size)
        if model.device.type == "cuda":
            th.cuda.synchronize()
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200, help="gradient steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--humans", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    rng = np.random.default_rng(0)
    data = random_crowd(rng, N_TRANSITIONS, args.humans)
    next_data = random_crowd(rng, N_TRANSITIONS, args.humans)
    common = dict(buffer_size=N_TRANSITIONS, batch_size=args.batch_size, device=args.device, seed=0)

    graph = AWAC("MultiInputPolicy", RandomCrowdEnv(args.humans), **common)
    fill_buffer(graph, data, next_data, None)
    flat_env = FlattenObservation(RandomCrowdEnv(args.humans))
    mlp = AWAC("MlpPolicy", flat_env, **common)
    fill_buffer(mlp, data, next_data, flat_env)

    graph_rate = steps_per_second(graph, args.batch_size, args.steps, args.repeats)
    mlp_rate = steps_per_second(mlp, args.batch_size, args.steps, args.repeats)
    n_params = (
        sum(p.numel() for p in graph.policy.parameters()),
        sum(p.numel() for p in mlp.policy.parameters()),
    )
    print(
        f"AWAC offline gradient steps/s, batch {args.batch_size}, {args.humans} humans, device {args.device}, "
        f"{args.threads} thread(s), median of {args.repeats} x {args.steps} steps"
    )
    print(
        f"  graph (MultiInputPolicy, RelationalGraphExtractor x5): {graph_rate:8.1f} steps/s  ({n_params[0]} params)"
    )
    print(
        f"  MLP   (MlpPolicy on the flattened observation)       : {mlp_rate:8.1f} steps/s  ({n_params[1]} params)"
    )
    print(
        f"  ratio graph / MLP: {graph_rate / mlp_rate:.3f}  (the graph model is {mlp_rate / graph_rate:.2f}x slower)"
    )


if __name__ == "__main__":
    main()
