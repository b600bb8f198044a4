"""The AWAC recipe end to end: dataset, training time on this machine, and the result over 500 test cases.

Run: ``python benchmarks/bench_recipe.py [--threads N]``.  Prints the recipe's total training time (target:
<= 10 minutes on the 2-core machine) and success / navigation time in square crossing (the training
scenario; target >= 90 % and faster than ORCA) and circle crossing (never seen), beside ORCA measured in
the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import torch

from crowdsim import ORCAPolicy
from crowdsim.rollout import case_seeds, rollout, summarize
from sb3_crowdswitch.training import train


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cases", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="crowdswitch-bench-"))
    start = time.perf_counter()
    model, report = train("crowdsim/SquareCrossing-v0", "awac", seed=args.seed)
    total = time.perf_counter() - start
    print(
        f"recipe: {report['gradient_steps']} gradient steps in {report['train_time_s']:.1f} s "
        f"({report['gradient_steps_per_s']:.1f} steps/s), dataset {report['dataset_time_s']:.1f} s, "
        f"total {total:.1f} s (target <= 600 s)"
    )
    seeds = case_seeds(args.cases)
    rows = {}
    for scenario in ("square_crossing", "circle_crossing"):
        for name, policy in (("AWAC", model), ("ORCA", ORCAPolicy())):
            s = summarize(rollout(policy, seeds, env_kwargs={"scenario": scenario}))
            rows[f"{scenario}/{name}"] = {
                k: s[k] for k in ("success", "collision", "timeout", "nav_time_mean", "nav_time_std")
            }
            print(
                f"{scenario:16s} {name:5s} success {s['success']:.3f} collision {s['collision']:.3f} "
                f"timeout {s['timeout']:.3f} nav time {s['nav_time_mean']:.2f} +- {s['nav_time_std']:.2f} s"
            )
    print(json.dumps({"report": {k: v for k, v in report.items() if k != "hyperparams"}, "results": rows}))


if __name__ == "__main__":
    main()
