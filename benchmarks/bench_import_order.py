"""torch's threaded speed after each import order: torch first, crowdsim first, numba's threads first.

numba's OpenMP threading layer loads the system's ``libgomp.so.1``; torch's Linux wheels ship their own copy under
the same name, and a torch imported after the system's copy is loaded runs on it, several times slower here.
``crowdsim.compiled`` loads torch's copy first (without importing torch), so ``import crowdsim`` before torch is
as fast as torch first; the third row is what any process gets whose numba threads start before torch is
imported (crowdsim did that until it loaded torch's runtime first).

Each row runs in a fresh process: gradient steps of a graph flow (the administrator's network, 3 blocks, batch
256 crowds of 5 pedestrians) on ``--threads`` torch threads, rows taking turns over ``--rounds`` rounds, best
kept. Run: ``python benchmarks/bench_import_order.py [--steps 40] [--rounds 3] [--threads 2]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

ORDERS = {
    "torch first": "import torch, crowdsim",
    "crowdsim first": "import crowdsim, torch",
    "numba's threads first": "import numba; numba.get_num_threads(); import torch, crowdsim",
}

WORKLOAD = """
{imports}
import time
from sb3_crowdswitch.flows import GraphFlow
torch.set_num_threads({threads})
torch.manual_seed(0)
flow = GraphFlow(4, depth=3, hidden=64, heads=4)
optimizer = torch.optim.Adam(flow.parameters(), lr=1e-3, foreach=True)
x, valid = torch.randn(256, 5, 4), torch.ones(256, 5, dtype=torch.bool)

def step():
    z, log_det = flow(x, valid)
    loss = (0.5 * z.pow(2).sum(-1) - log_det).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()

for _ in range(5):
    step()
start = time.perf_counter()
for _ in range({steps}):
    step()
print((time.perf_counter() - start) / {steps})
"""


def step_seconds(imports: str, steps: int, threads: int) -> float:
    code = WORKLOAD.format(imports=imports, steps=steps, threads=threads)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"{imports!r} failed:\n{done.stderr[-2000:]}")
    return float(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=40, help="timed gradient steps per process")
    ap.add_argument("--rounds", type=int, default=3, help="rows take turns this many times; best kept")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    args = ap.parse_args()
    best = {name: float("inf") for name in ORDERS}
    for _ in range(args.rounds):
        for name, imports in ORDERS.items():
            best[name] = min(best[name], step_seconds(imports, args.steps, args.threads))
    base = best["torch first"]
    print(
        f"graph-flow gradient step, batch 256, {args.threads} torch threads (best of {args.rounds} processes)"
    )
    for name, seconds in best.items():
        print(f"  {name:<22s} {seconds * 1e3:7.2f} ms/step   {seconds / base:5.2f}x torch first")


if __name__ == "__main__":
    main()
