"""How sparse can the switch be and stay safe? The study behind the ``local`` administrator setting.

It takes the paper preset's AWAC policy and square-crossing dataset from a reproduction's stage cache
(``crowdswitch reproduce --out DIR`` first; both are rebuilt there when missing), fits one administrator per
sensing radius, and evaluates the proposed method for each decision rule on **validation** cases of circle
crossing (seeds 5000.., never the test cases 1000..1499 that the tables report). ORCA and learning-only run
on the same cases. The target is the paper's: success >= 97.8 % and a mean nav time at least 1 s below
ORCA's; rows that meet it are marked.

Rules: ``zstat`` (our ``calibrated`` score: the crowd's NLL as a z-statistic) and ``max`` (the least familiar
pedestrian's NLL); each at a few held-out false-alarm rates, exit at the 70th percentile, 4-step dwell.

Each administrator is fitted with several flow seeds (``--seeds``): a rule is only as good as its worst
seed, since the fit's randomness moves the thresholds. Per rule it prints the mean over seeds and the range.

``--members 3`` studies :class:`~sb3_crowdswitch.FlowEnsemble` s of three flows instead (ensemble seeds 100
apart, so no two share a member).

Usage: ``python benchmarks/switch_study.py [--results results/paper] [--cases 500] [--radii none 3 4]
[--seeds 0 1 2] [--members 1]``
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from crowdsim.policies import ORCAPolicy
from sb3_crowdswitch.evaluation import metrics, run_method
from sb3_crowdswitch.flows import make_administrator
from sb3_crowdswitch.model_view import SpaceFitted
from sb3_crowdswitch.recipes import load_recipe, preset
from sb3_crowdswitch.reproduce import Cache, trained_model
from sb3_crowdswitch.shield import SwitchingPolicy
from sb3_crowdswitch.training import recipe_dataset

VALIDATION_SEED = 5000
RULES = [(normalize, fa) for normalize in ("zstat", "max") for fa in (0.05, 0.08, 0.1, 0.12)]


def meets(m: dict, orca_time: float) -> bool:
    return m["success"] >= 0.978 and m["nav_time_mean"] <= orca_time - 1.0


def row(name: str, runs: list[dict], orca_time: float | None = None) -> str:
    """One line: mean over the runs (flow seeds) and, for several, the range of success and nav time."""
    success = np.array([m["success"] for m in runs])
    time_ = np.array([m["nav_time_mean"] for m in runs])
    rate = np.array([m["switching_rate"] for m in runs])
    text = f"{name:<28s} success {success.mean():.3f}  nav time {time_.mean():.2f} s"
    if len(runs) > 1:
        text += (
            f"  (success {success.min():.3f}-{success.max():.3f}, time {time_.min():.2f}-{time_.max():.2f})"
        )
    if not np.isnan(rate).all():
        text += f"  fallback {rate.mean():.3f}"
    if orca_time is not None:
        hits = sum(meets(m, orca_time) for m in runs)
        text += f"  target met by {hits}/{len(runs)} seeds"
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default="results/paper", help="a reproduction's output folder")
    parser.add_argument("--cases", type=int, default=500)
    parser.add_argument("--radii", nargs="+", default=["none", "3", "4"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument(
        "--members", type=int, default=1, help="flows per administrator (FlowEnsemble if > 1)"
    )
    args = parser.parse_args()
    out = Path(args.results)
    os.environ.setdefault("MINARI_DATASETS_PATH", str((out / "datasets").resolve()))
    settings = preset("paper")
    env_id = settings["train_env"]
    model, _, _ = trained_model(settings, Cache(out / "cache"), progress=False)
    flow_recipe = load_recipe("hyperparams/flow.yml")[env_id]
    dataset = recipe_dataset(env_id, flow_recipe["dataset"])
    seeds = list(range(VALIDATION_SEED, VALIDATION_SEED + args.cases))
    options = settings["scenario_options"]["circle_crossing"]

    def evaluate(policy) -> dict:
        return metrics(run_method(policy, seeds, options, settings["batch_size"]))

    print(f"circle crossing, validation seeds {seeds[0]}..{seeds[-1]}")
    orca = evaluate(ORCAPolicy())
    print(row("ORCA", [orca]))
    print(row("learning-only", [evaluate(SpaceFitted(model))]))
    network = {k: v for k, v in flow_recipe.get("network", {}).items() if k != "seed"}
    for radius in args.radii:
        sensing = None if radius.lower() == "none" else float(radius)
        start = time.perf_counter()
        # ensembles get seeds 100 apart, so that no two of them share a member
        admins = [
            make_administrator(
                members=args.members,
                setting="local",
                sensing_radius=sensing,
                seed=seed if args.members == 1 else seed * 100,
                **network,
            ).fit(dataset)
            for seed in args.seeds
        ]
        print(f"-- sensing radius {sensing} m ({len(admins)} fits, {time.perf_counter() - start:.0f} s)")
        for normalize, fa in RULES:
            runs = [
                evaluate(
                    SwitchingPolicy(
                        model,
                        admin.configure(
                            normalize=normalize, false_alarm=fa, exit_false_alarm=0.3, min_dwell=4
                        ),
                    )
                )
                for admin in admins
            ]
            print(row(f"{normalize} false alarm {fa:.2f}", runs, orca["nav_time_mean"]), flush=True)


if __name__ == "__main__":
    main()
