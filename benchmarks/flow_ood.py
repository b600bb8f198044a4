"""How well the switching administrator separates familiar from unfamiliar crowds (the paper's premise).

Fits ``FlowAdministrator()`` (default hyperparameters) on the paper's training data -- 200 square-crossing
episodes, ``collect("crowdsim/SquareCrossing-v0", 200)`` -- and scores

- held-out square-crossing states (familiar): ``collect("crowdsim/SquareCrossing-v0", 200, seed=5000)``;
- circle-crossing states (unfamiliar, the paper's test scenario): ``collect("crowdsim/CircleCrossing-v0", 200,
  seed=1000)``.

For each score mode (``latent`` = eq. 10, ``nll``) it prints the AUROC between the two sets, and for each
threshold mode (``mean`` of the training scores = the paper's, ``quantile`` = held-out 1 - false_alarm
quantile, plus the calibrated setting's hysteresis exit threshold) the false-alarm rate on held-out square
states and the share of circle states above the threshold. The paper reports that its method ran ORCA on
60.4 % of circle-crossing steps (closed loop with its learned policy; here: states of the dataset's behaviour).
Every crowd has 5 pedestrians here, so the per-pedestrian normalisations only shift the thresholds; they are
printed too. ``--ablation`` also fits the Cartesian (px, py, vx, vy) features.

Usage: ``python benchmarks/flow_ood.py [--threads 2] [--episodes 200] [--ablation] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np
import torch

from sb3_crowdswitch import FlowAdministrator

PAPER_SWITCH_SHARE = 0.604


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks for ties); positives should score higher."""
    scores = np.concatenate([negatives, positives])
    order = np.argsort(scores, kind="mergesort")
    _, inverse, counts = np.unique(scores[order], return_inverse=True, return_counts=True)
    average_rank = np.cumsum(counts) - (counts - 1) / 2.0
    ranks = np.empty(len(scores))
    ranks[order] = average_rank[inverse]
    n_pos, n_neg = len(positives), len(negatives)
    return float((ranks[n_neg:].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def states(dataset) -> dict[str, np.ndarray]:
    return {
        key: np.concatenate([episode.observations[key] for episode in dataset.iterate_episodes()])
        for key in ("humans", "mask")
    }


def evaluate(admin: FlowAdministrator, familiar: dict, unfamiliar: dict) -> list[dict]:
    rows = []
    for score_mode in ("latent", "nll"):
        for normalize in ("sum", "zstat"):
            scored = admin.configure(score_mode=score_mode, normalize=normalize)
            fam, unf = scored.score(familiar), scored.score(unfamiliar)
            thresholds = {
                "mean (paper)": scored.configure(threshold_mode="mean").threshold,
                f"quantile {1 - scored.false_alarm:.0%}": scored.configure(
                    threshold_mode="quantile"
                ).threshold,
            }
            if admin.exit_false_alarm is not None:
                exit_ = scored.configure(threshold_mode="quantile").exit_threshold
                thresholds[f"exit {1 - admin.exit_false_alarm:.0%} (hysteresis)"] = exit_
            for mode, threshold in thresholds.items():
                rows.append(
                    {
                        "score": score_mode,
                        "normalize": normalize,
                        "auroc": auroc(fam, unf),
                        "threshold_mode": mode,
                        "threshold": float(threshold),
                        "false_alarm_square": float(np.mean(fam > threshold)),
                        "share_circle_above": float(np.mean(unf > threshold)),
                    }
                )
    return rows


def report(name: str, admin: FlowAdministrator, rows: list[dict]) -> None:
    info = admin.fit_info_
    print(
        f"\n== {name}: {admin!r}\n   fit {info['seconds']:.1f} s, {info['epochs']} epochs, "
        f"{info['train_states']} train / {info['val_states']} held-out states, "
        f"best held-out NLL {info['best_val_loss_per_node']:.3f} nats/pedestrian"
    )
    header = f"{'score':<7}{'norm':<6}{'AUROC':>6}  {'threshold mode':<24}{'thr':>9}{'FA square':>11}{'circle>thr':>11}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['score']:<7}{r['normalize']:<6}{r['auroc']:6.3f}  {r['threshold_mode']:<24}{r['threshold']:9.3f}"
            f"{r['false_alarm_square']:11.3f}{r['share_circle_above']:11.3f}"
        )
    paper = next(
        r
        for r in rows
        if (r["score"], r["normalize"], r["threshold_mode"]) == ("latent", "sum", "mean (paper)")
    )
    print(
        f"paper setting (latent, summed, mean threshold): {paper['share_circle_above']:.1%} of circle states "
        f"above the threshold (paper: {PAPER_SWITCH_SHARE:.1%} of steps switch), "
        f"{paper['false_alarm_square']:.1%} of held-out square states"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0, help="FlowAdministrator seed")
    parser.add_argument("--ablation", action="store_true", help="also fit Cartesian features")
    parser.add_argument("--progress", action="store_true")
    parser.add_argument("--json", help="write the rows to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="flow_ood_"))
    from sb3_crowdswitch.datasets import collect

    started = time.perf_counter()
    train = collect("crowdsim/SquareCrossing-v0", args.episodes, overwrite=True)
    familiar = states(collect("crowdsim/SquareCrossing-v0", args.episodes, seed=5000, overwrite=True))
    unfamiliar = states(collect("crowdsim/CircleCrossing-v0", args.episodes, seed=1000, overwrite=True))
    print(
        f"data: {train.total_steps + train.total_episodes} training states, {len(familiar['mask'])} held-out "
        f"square states, {len(unfamiliar['mask'])} circle states ({time.perf_counter() - started:.1f} s); "
        f"torch {torch.__version__}, {args.threads} thread(s)"
    )
    variants = {"default (logpolar features)": {}}
    if args.ablation:
        variants["ablation: cartesian features"] = {"features": "cartesian"}
    results = {}
    for name, kwargs in variants.items():
        admin = FlowAdministrator(seed=args.seed, **kwargs).fit(train, progress_bar=args.progress)
        rows = evaluate(admin, familiar, unfamiliar)
        report(name, admin, rows)
        results[name] = {"fit_info": admin.fit_info_, "rows": rows}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
