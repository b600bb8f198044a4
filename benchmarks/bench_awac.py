"""AWAC gradient steps per second: relational-graph actor and critics vs an MLP policy, and against a baseline.

Both models train offline on the same random crowd transitions (5 humans, a random number of them valid):

- graph: ``MultiInputPolicy`` on the crowd Dict observation (RelationalGraphExtractor for the actor and for each
  twin critic and target critic);
- MLP: ``MlpPolicy`` on the same observation flattened to 46 numbers (gymnasium's ``FlattenObservation``).

Usage: ``python benchmarks/bench_awac.py [--baseline /path/to/old/checkout] [--batch-size 256] [--steps 200]
[--repeats 5] [--threads 1] [--device cpu]``

Each code version runs in a worker process of its own (``PYTHONPATH=<checkout>/envs:<checkout>``: this checkout,
and the ``--baseline`` checkout if given), and the parent alternates their timed repeats (new, old, old, new, ...)
so that both see the same machine load; the ratios new / old are of medians over the repeats. Rates are gradient
steps per second of *process CPU time* (``time.process_time``): with one thread that is the time the step costs,
which another job's load on a shared machine distorts far less than wall time (``--clock wall`` for wall time).
``model.train`` draws its minibatches as offline ``learn()`` does (rebuilt from the buffer filled below).

The last lines bound what any implementation of the MLP model could reach: the wall time of one step's matrix
products alone, at the step's shapes in torch's kernels (:func:`matrix_product_ms`), and the rate that allows;
then how many operations those products are and how near their rate comes to a large product's on this CPU
(:func:`large_product_gflops`), i.e. how much faster any matrix kernel could do them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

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


def steps_per_second(model: AWAC, batch_size: int, steps: int, clock) -> float:
    if model.device.type == "cuda":
        th.cuda.synchronize()
    start = clock()
    model.train(gradient_steps=steps, batch_size=batch_size)
    if model.device.type == "cuda":
        th.cuda.synchronize()
    return steps / (clock() - start)


def build_models(args: argparse.Namespace) -> dict[str, AWAC]:
    rng = np.random.default_rng(0)
    data = random_crowd(rng, N_TRANSITIONS, args.humans)
    next_data = random_crowd(rng, N_TRANSITIONS, args.humans)
    common = dict(buffer_size=N_TRANSITIONS, batch_size=args.batch_size, device=args.device, seed=0)
    graph = AWAC("MultiInputPolicy", RandomCrowdEnv(args.humans), **common)
    fill_buffer(graph, data, next_data, None)
    flat_env = FlattenObservation(RandomCrowdEnv(args.humans))
    mlp = AWAC("MlpPolicy", flat_env, **common)
    fill_buffer(mlp, data, next_data, flat_env)
    for model in (graph, mlp):
        model.train(gradient_steps=10, batch_size=args.batch_size)  # warm-up (allocator, lazy init)
    return {"graph": graph, "mlp": mlp}


def linear_layers(module: th.nn.Module) -> list[th.nn.Linear]:
    """A network's linear layers, input side first."""
    return [layer for layer in module.modules() if isinstance(layer, th.nn.Linear)]


def step_passes(model: AWAC, batch: int) -> list[tuple[list[th.nn.Linear], int, bool]]:
    """The network passes of one gradient step (``AWAC._gradient_step``) as (layers, rows, with backward)."""
    actor = linear_layers(model.actor)
    critics = [linear_layers(q) for q in model.critic.q_networks]
    targets = [linear_layers(q) for q in model.critic_target.q_networks]
    passes = [(actor, batch, False)]  # a' ~ pi(.|s')
    passes += [(q, batch, False) for q in targets]  # Q'_i(s', a')
    passes += [(q, batch, True) for q in critics]  # Q_i(s, a) and the critic loss's backward
    passes.append((actor, batch, True))  # log pi(a|s) and the actor loss's backward
    passes += [(q, 2 * batch, False) for q in critics]  # the updated Q_i on [a; a_hat]
    return passes


def step_products(model: AWAC, batch: int) -> list[tuple[Any, tuple[th.Tensor, ...]]]:
    """One gradient step's matrix products of an MLP model as ``(torch function, operands)``, at the step's
    shapes: per layer y = x W^T + b (addmm), and with backward dW = g^T x and, past a network's first layer
    (whose input needs no gradient), dx = g W. The last two operands are the product's matrices."""
    products = []
    for layers, rows, backward in step_passes(model, batch):
        for k, layer in enumerate(layers):
            weight, bias = layer.weight.detach(), layer.bias.detach()
            x, g = th.randn(rows, layer.in_features), th.randn(rows, layer.out_features)
            products.append((th.addmm, (bias, x, weight.t())))
            if backward:
                products.append((th.mm, (g.t(), x)))
                if k > 0:
                    products.append((th.mm, (g, weight)))
    return products


def matrix_product_ms(model: AWAC, batch: int, repeats: int = 20) -> float:
    """Milliseconds that one gradient step's matrix products (:func:`step_products`) take alone, in torch's
    own kernels. Best of ``repeats``. Everything else a step does (activations, losses, Adam, the sampling)
    comes on top, so no implementation of these networks at this precision on this CPU steps faster than
    ``1000 / matrix_product_ms`` per second."""
    products = step_products(model, batch)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for product, operands in products:
            product(*operands)
        best = min(best, time.perf_counter() - start)
    return 1e3 * best


def matrix_product_flops(model: AWAC, batch: int) -> int:
    """Floating-point operations of :func:`step_products` (2 per multiply-add of an (m, k) x (k, n) product)."""
    return sum(2 * a.shape[0] * a.shape[1] * b.shape[1] for _, (*_, a, b) in step_products(model, batch))


def large_product_gflops(size: int = 1024, repeats: int = 10) -> float:
    """GFLOP/s of torch's float32 product of two ``size`` x ``size`` matrices (best of ``repeats``): about the
    most these kernels reach on this CPU, to say how close a step's smaller products come to it."""
    a, b = th.randn(size, size), th.randn(size, size)
    th.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        th.mm(a, b)
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best / 1e9


def worker(args: argparse.Namespace) -> None:
    """Build both models, then answer each line naming one ("graph" / "mlp") with a timed repeat's rate."""
    th.set_num_threads(args.threads)
    models = build_models(args)
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    params = {name: sum(p.numel() for p in m.policy.parameters()) for name, m in models.items()}
    print(json.dumps({"ready": params}), flush=True)
    for line in sys.stdin:
        name = line.strip()
        if name == "products":
            mlp = models["mlp"]
            answer = {
                "ms": matrix_product_ms(mlp, args.batch_size),
                "flops": matrix_product_flops(mlp, args.batch_size),
                "peak_gflops": large_product_gflops(),
            }
            print(json.dumps(answer), flush=True)
            continue
        rate = steps_per_second(models[name], args.batch_size, args.steps, clock)
        print(json.dumps({"rate": rate}), flush=True)


class Worker:
    """A worker process running this script with ``checkout``'s packages first on the path."""

    def __init__(self, checkout: Path, argv: list[str]) -> None:
        env = dict(os.environ, PYTHONPATH=f"{checkout / 'envs'}{os.pathsep}{checkout}")
        command = [sys.executable, str(Path(__file__).resolve()), "--worker", *argv]
        self.process = subprocess.Popen(
            command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        self.params = self._read()["ready"]

    def _read(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"benchmark worker exited with {self.process.wait()}")
        return json.loads(line)

    def rate(self, name: str) -> float:
        return self._ask(name)["rate"]

    def matrix_products(self) -> dict:
        return self._ask("products")

    def _ask(self, line: str) -> dict:
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()
        return self._read()

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--baseline", type=Path, help="another checkout to time in the same run (e.g. old main)"
    )
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=200, help="gradient steps per timed repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--humans", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    argv = [
        f"--{key.replace('_', '-')}={getattr(args, key)}"
        for key in ("batch_size", "steps", "humans", "threads")
    ]
    argv += [f"--device={args.device}", f"--clock={args.clock}"]
    versions = {"new": Worker(Path(__file__).resolve().parents[1], argv)}
    if args.baseline is not None:
        versions["old"] = Worker(args.baseline.resolve(), argv)
    rates: dict[tuple[str, str], list[float]] = {(v, m): [] for v in versions for m in ("graph", "mlp")}
    for repeat in range(args.repeats):
        order = list(versions) if repeat % 2 == 0 else list(versions)[::-1]
        for name in ("graph", "mlp"):
            for version in order:
                rates[version, name].append(versions[version].rate(name))
    products = versions["new"].matrix_products()
    products_ms = products["ms"]
    for worker_ in versions.values():
        worker_.close()
    median = {key: statistics.median(values) for key, values in rates.items()}
    print(
        f"AWAC offline gradient steps/s ({args.clock} time), batch {args.batch_size}, {args.humans} humans, "
        f"device {args.device}, {args.threads} thread(s), median of {args.repeats} x {args.steps} steps"
    )
    labels = {
        "graph": "graph (MultiInputPolicy, RelationalGraphExtractor x5)",
        "mlp": "MLP   (MlpPolicy on the flattened observation)       ",
    }
    for name, label in labels.items():
        line = f"  {label}: new {median['new', name]:7.1f}"
        if "old" in versions:
            old = median["old", name]
            line += f"  old {old:7.1f}  new/old {median['new', name] / old:.2f}x"
        print(line + f"  ({versions['new'].params[name]} params)")
    graph, mlp = median["new", "graph"], median["new", "mlp"]
    print(f"  ratio graph / MLP (new): {graph / mlp:.3f}  (the graph model is {mlp / graph:.2f}x slower)")
    ceiling = 1e3 / products_ms
    line = (
        f"  MLP step's matrix products alone: {products_ms:.2f} ms (wall), so at most {ceiling:.1f} steps/s "
        f"({ceiling / mlp:.2f}x new"
    )
    if "old" in versions:
        line += f", {ceiling / median['old', 'mlp']:.2f}x old"
    print(line + ") with these networks in float32 on this CPU")
    rate = products["flops"] / products_ms / 1e6
    print(
        f"  those products: {products['flops'] / 1e6:.0f} MFLOP at {rate:.1f} GFLOP/s, "
        f"{rate / products['peak_gflops']:.0%} of the {products['peak_gflops']:.1f} GFLOP/s "
        "of a 1024^3 product here"
    )


if __name__ == "__main__":
    main()
