"""The long fuzz run: 10,000 fuzzed observations through ORCAPolicy, FlowAdministrator, SwitchingPolicy and
SwitchingShield, 10,000 fuzzed actions through SwitchingShield (learned policy and fallback driving in turn),
and 150 single-byte flips of an administrator file; prints the cases tried and every outcome's count.

The properties are those of the CI fuzz suite (``tests/fuzzing.py``, used by ``tests/test_fuzz.py`` with a few
dozen examples each). Counts that must be 0: ``UNCAUGHT`` (an exception other than the documented ValueError /
TypeError), ``VIOLATION`` (a non-finite or out-of-space action, a malformed action executed, an error other
than the env's, a changed direction, a NaN score for finite pedestrians) and flips loaded with ``changed``
scores. The run exits with status 1 when any is not.

Usage: ``python benchmarks/fuzz_long.py [--observations 10000] [--actions 10000] [--flips 150] [--seed 0]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from crowds import TINY, crowd_states  # noqa: E402
from fuzzing import (  # noqa: E402
    ACTIONS,
    ENV_ID,
    FuzzedCrowdEnv,
    base_observations,
    check_orca,
    check_score,
    check_shield_action,
    check_shield_observation,
    check_switching_policy,
    observations,
    run_counting,
)
from stable_baselines3 import PPO  # noqa: E402
from test_administrator_files import flip_outcomes  # noqa: E402

from crowdsim.policies import ORCAPolicy  # noqa: E402
from sb3_crowdswitch import FlowAdministrator, SwitchingPolicy, SwitchingShield  # noqa: E402


def fuzz(strategy, count: int, run_seed: int, each) -> int:
    """Draw ``count`` examples of ``strategy`` (generation only: no shrinking, no database) into ``each``."""
    tried = 0

    @seed(run_seed)
    @settings(
        max_examples=count,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def run(case):
        nonlocal tried
        tried += 1
        each(case)

    run()
    return tried


def report(title: str, tried: int, counts: dict[str, Counter]) -> int:
    print(f"\n{title}: {tried} cases tried")
    bad = 0
    for component, counter in counts.items():
        line = ", ".join(f"{k} {v}" for k, v in sorted(counter.items()))
        print(f"  {component:<34} {line}")
        bad += sum(v for k, v in counter.items() if k.startswith(("UNCAUGHT", "VIOLATION")))
    return bad


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--observations", type=int, default=10_000)
    parser.add_argument("--actions", type=int, default=10_000)
    parser.add_argument("--flips", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore", RuntimeWarning)  # fail-safe notices are expected on fuzzed input
    started = time.perf_counter()

    admin = FlowAdministrator(**TINY).fit(crowd_states(300, seed=3))
    model = PPO("MultiInputPolicy", gym.make(ENV_ID), policy_kwargs=dict(net_arch=[16]), seed=0)
    orca = ORCAPolicy()
    policies = [SwitchingPolicy(model, admin, threshold=t) for t in (None, -np.inf, np.inf)]
    shield_obs = SwitchingShield(FuzzedCrowdEnv(), admin, threshold=np.inf)
    counts = {
        k: Counter() for k in ("ORCAPolicy", "FlowAdministrator.score", "SwitchingPolicy", "SwitchingShield")
    }

    def each_observation(obs):
        counts["ORCAPolicy"] += run_counting(check_orca, [obs], orca)
        counts["FlowAdministrator.score"] += run_counting(check_score, [obs], admin)
        for policy in policies:
            counts["SwitchingPolicy"] += run_counting(check_switching_policy, [obs], policy)
        counts["SwitchingShield"] += run_counting(check_shield_observation, [obs], shield_obs)

    tried = fuzz(observations(base_observations()), args.observations, args.seed, each_observation)
    bad = report("fuzzed observations", tried, counts)

    shields = {t: SwitchingShield(gym.make(ENV_ID), admin, threshold=t) for t in (-np.inf, np.inf)}
    bare = gym.make(ENV_ID)
    action_counts = {
        "SwitchingShield, learned drives": Counter(),
        "SwitchingShield, fallback drives": Counter(),
    }

    def each_action(case):
        action, threshold = case
        name = "SwitchingShield, learned drives" if threshold > 0 else "SwitchingShield, fallback drives"
        action_counts[name] += run_counting(check_shield_action, [action], shields[threshold], bare)

    strategy = st.tuples(ACTIONS, st.sampled_from([-np.inf, np.inf]))
    tried = fuzz(strategy, args.actions, args.seed, each_action)
    bad += report("fuzzed actions", tried, action_counts)

    with tempfile.TemporaryDirectory() as folder:
        flips = flip_outcomes(
            admin, FlowAdministrator.load, Path(folder) / "flow.pt", crowd_states(64, seed=9), args.flips
        )
    print(
        f"\nsingle-byte flips of an administrator file: {sum(flips.values())} tried, "
        + ", ".join(f"{k} {v}" for k, v in flips.items())
    )
    bad += flips["changed"]
    print(f"\nmust-be-zero total: {bad}   ({time.perf_counter() - started:.0f} s)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
