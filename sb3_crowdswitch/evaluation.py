"""Evaluating navigation methods over CrowdNav's test cases: metrics, switching rates, outcome changes.

A *method* is anything with SB3's batched ``predict`` -- a rule-based policy, an SB3 model, or a
:class:`~sb3_crowdswitch.shield.SwitchingPolicy`.  For switching methods the fallback's share of steps
(``switching_rate``) and the administrator's scores are recorded per step.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from crowdsim.rollout import Episode, rollout, summarize
from sb3_crowdswitch.shield import RandomSwitch, SwitchingPolicy

OUTCOME_CHANGES = ("S-S", "S-F", "F-S", "F-F")


def run_method(
    policy, seeds: Sequence[int], env_kwargs: dict, batch_size: int = 500, progress: bool = False
) -> list[Episode]:
    """Episodes of ``policy`` on the case seeds; switching policies also record ``active`` and ``score``."""
    on_step = None
    if isinstance(policy, SwitchingPolicy):

        def on_step(obs, actions, alive):
            return {"active": policy.last_active.copy(), "score": policy.last_scores.copy()}

    return rollout(
        policy, seeds, env_kwargs=env_kwargs, batch_size=batch_size, on_step=on_step, progress=progress
    )


def switching_rate(episodes: Sequence[Episode]) -> float:
    """Share of all steps on which the fallback drove (NaN for a method without switching)."""
    flags = [e.extras["active"] for e in episodes if "active" in e.extras]
    if not flags:
        return float("nan")
    return float(np.concatenate(flags).mean())


def metrics(episodes: Sequence[Episode]) -> dict[str, float]:
    """:func:`crowdsim.rollout.summarize` plus the switching rate."""
    result = summarize(episodes)
    result["switching_rate"] = switching_rate(episodes)
    return result


def count_outcome_changes(
    reference: Mapping[int, bool], method: Iterable[tuple[int, bool]]
) -> dict[str, int]:
    """Table III counts: per ``(case, success)`` of ``method``, success (S) or failure (F) of the
    ``reference`` (learning-only) on that case, then of the method."""
    counts = dict.fromkeys(OUTCOME_CHANGES, 0)
    for case, success in method:
        if case not in reference:
            raise ValueError(f"case {case} missing from the reference episodes")
        counts[("S" if reference[case] else "F") + "-" + ("S" if success else "F")] += 1
    return counts


def outcome_changes(reference: Sequence[Episode], method: Sequence[Episode]) -> dict[str, int]:
    """Table III: per case, success (S) or failure (F) of ``reference`` (learning-only) then of ``method``."""
    ref = {e.case_seed: e.success for e in reference}
    return count_outcome_changes(ref, ((e.case_seed, e.success) for e in method))


def random_switching(
    model,
    rate: float,
    n_seeds: int,
    seeds: Sequence[int],
    env_kwargs: dict,
    reference: Sequence[Episode],
    batch_size: int = 500,
) -> tuple[dict[str, float], dict[str, float], list[Episode]]:
    """The paper's random-switching baseline averaged over ``n_seeds`` switch seeds (0 .. n_seeds - 1).

    At rate 0 or 1 every switch seed makes the same decisions (:attr:`RandomSwitch.constant`), so seed 0's
    episodes are run once and stand for every seed; the averages are taken over ``n_seeds`` entries as usual.

    :param rate: probability of handing a step to the fallback (the proposed method's measured rate).
    :param reference: the learning-only episodes on the same cases, for the outcome changes.
    :return: metrics averaged over switch seeds (with ``success_seed_std`` and ``nav_time_mean_seed_std``
        across seeds), outcome changes averaged over seeds, and the episodes of switch seed 0 (figures).
    """
    if n_seeds < 1:
        raise ValueError(f"n_seeds must be >= 1, got {n_seeds}")
    per_seed, changes, first = [], [], []
    for switch_seed in range(n_seeds):
        switch = RandomSwitch(rate, seed=switch_seed)
        if switch.constant and per_seed:  # rate 0 or 1: this seed drives seed 0's episodes, draw for draw
            per_seed.append(per_seed[0])
            changes.append(changes[0])
            continue
        policy = SwitchingPolicy(model, switch)
        episodes = run_method(policy, seeds, env_kwargs, batch_size)
        per_seed.append(metrics(episodes))
        changes.append(outcome_changes(reference, episodes))
        first = first or episodes
    keys = [k for k, v in per_seed[0].items() if isinstance(v, float)]
    mean = {k: float(np.nanmean([m[k] for m in per_seed])) for k in keys}
    for key in ("success", "nav_time_mean"):
        mean[f"{key}_seed_std"] = float(np.nanstd([m[key] for m in per_seed]))
    mean["episodes"] = per_seed[0]["episodes"]
    mean["n_switch_seeds"] = n_seeds
    mean["rate"] = float(rate)
    mean_changes = {k: float(np.mean([c[k] for c in changes])) for k in OUTCOME_CHANGES}
    return mean, mean_changes, first
