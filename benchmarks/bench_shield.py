"""Decision latency of the switching shield: learned policy + flow score + ORCA fallback, per step.

For 5 and 12 pedestrians (circle crossing), batch 1, it times each part alone and the whole
``SwitchingPolicy.predict`` -- once with the fallback driving every step (the score and ORCA run; the policy's
action would be unused, so a feed-forward SB3 model is not evaluated) and once with the learned policy driving
(policy + score) -- for one flow and for a 3-member ``FlowEnsemble``, and prints p50 / p99 in ms and each
decision's p50 as a ratio to the bare ``model.predict`` p50 measured in the same run. The parts are timed
round-robin (each round calls every part once on the same observation, see :func:`round_robin`); ``--blocks``
times each part in a block of its own instead, where every network runs on caches it warmed itself (the
decision's two networks then evict each other while the bare ``predict`` does not: higher ratios). Then it times batched
decisions for 512 crowds at once (fallback on every row) and prints decisions per second.

The learned policy is an untrained AWAC ``MultiInputPolicy`` (the relational-graph extractor; weights do not
change its cost); the administrator is ``FlowAdministrator()`` with default architecture, fitted for two epochs
on a few episodes (training does not change its cost either). Target (issue 8): every decision's p50 <= 1.5x
the bare ``model.predict`` for 5 pedestrians, one thread.

Times are the calling thread's CPU time (``time.thread_time_ns``), so that other jobs on shared cores do not
decide the ratios (wall-clock times on a loaded 2-core machine moved them by more than the differences measured);
``--wall`` times wall-clock instead.

``--baseline DIR`` first runs the same benchmark in a child process that imports ``sb3_crowdswitch`` from ``DIR``
(an export of an older commit: ``git archive <commit> sb3_crowdswitch | tar -x -C DIR``; ``crowdsim`` and this
script stay the current ones), then this tree's, and prints each part's p50 for both and their ratio, so old and new
are timed back to back on the same machine with the same models.

Usage: ``python benchmarks/bench_shield.py [--threads 1] [--repeats 2000] [--batch 512] [--humans 5 12] [--wall]
[--blocks] [--baseline DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

import crowdsim  # noqa: F401  (registers the envs)
from crowdsim.observation import stack_observations
from crowdsim.policies import ORCAPolicy
from sb3_crowdswitch import AWAC, FlowAdministrator, FlowEnsemble, SwitchingPolicy

try:
    from sb3_crowdswitch.shield import direct_policy
except ImportError:  # a --baseline checkout older than the decision's direct path: that row is left out
    direct_policy = None

ENV_ID = "crowdsim/CircleCrossing-v0"


def observations(human_num: int, count: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Crowd observations along ORCA-driven circle-crossing episodes."""
    env = gym.make(ENV_ID, human_num=human_num)
    orca, out, case = ORCAPolicy(), [], 1000 + seed
    while len(out) < count:
        obs, _ = env.reset(seed=case)
        case += 1
        for _ in range(40):
            out.append(obs)
            obs, _, term, trunc, _ = env.step(orca.predict(obs)[0])
            if term or trunc or len(out) >= count:
                break
    return out


#: the clock of :func:`timings` (nanoseconds): the thread's CPU time unless ``--wall``
CLOCK = time.thread_time_ns


def timings(fn, inputs, repeats: int) -> np.ndarray:
    """Milliseconds of ``fn(obs)`` over ``repeats`` calls cycling through ``inputs``, after a warm-up."""
    return round_robin({"fn": fn}, inputs, repeats)["fn"]


def round_robin(parts: dict, inputs, repeats: int) -> dict[str, np.ndarray]:
    """Milliseconds of each part over ``repeats`` rounds; each round calls every part once on the same input.

    Interleaved, so that every part sees the caches another network left behind -- as in a control loop, where
    the env step and the other networks run between two decisions -- and the load of the shared machine
    drifts alike for all of them.
    """
    for obs in inputs[:50]:
        for fn in parts.values():
            fn(obs)
    out = {name: np.empty(repeats) for name in parts}
    clock = CLOCK
    for k in range(repeats):
        obs = inputs[k % len(inputs)]
        for name, fn in parts.items():
            start = clock()
            fn(obs)
            out[name][k] = clock() - start
    return {name: ms * 1e-6 for name, ms in out.items()}


def fitted_administrators() -> tuple[FlowAdministrator, FlowEnsemble]:
    os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="bench_shield_"))
    from sb3_crowdswitch.datasets import collect

    dataset = collect("crowdsim/SquareCrossing-v0", 10, dataset_id="bench/shield-square-v0", overwrite=True)
    return FlowAdministrator(max_epochs=2).fit(dataset), FlowEnsemble(3, max_epochs=2).fit(dataset)


def baseline_p50s(directory: str) -> dict[str, dict[str, float]]:
    """Each part's p50 (ms) per pedestrian count, from this benchmark run on ``sb3_crowdswitch`` from
    ``directory`` (in a child process, with the same arguments)."""
    args = [a for a in sys.argv[1:]]
    k = args.index("--baseline")
    del args[k : k + 2]
    # the checkout's own crowdsim (its envs/ folder) and sb3_crowdswitch, ahead of the installed ones
    paths = [os.path.join(os.path.abspath(directory), "envs"), os.path.abspath(directory)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([*paths, os.environ.get("PYTHONPATH", "")]))
    out = subprocess.run(
        [sys.executable, os.path.abspath(__file__), *args, "--p50-json"],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--humans", type=int, nargs="+", default=[5, 12], help="pedestrian counts to time")
    parser.add_argument(
        "--wall", action="store_true", help="wall-clock time instead of the thread's CPU time"
    )
    parser.add_argument(
        "--blocks", action="store_true", help="time each part in a block of its own (warm caches) instead"
    )
    parser.add_argument(
        "--baseline", metavar="DIR", help="also time sb3_crowdswitch from DIR (run first) and compare"
    )
    parser.add_argument("--p50-json", action="store_true", help=argparse.SUPPRESS)  # the baseline's child
    args = parser.parse_args()
    old = baseline_p50s(args.baseline) if args.baseline else None
    torch.set_num_threads(args.threads)
    global CLOCK
    CLOCK = time.perf_counter_ns if args.wall else time.thread_time_ns

    admin, ensemble = fitted_administrators()
    clock = "wall-clock" if args.wall else "thread CPU"
    order = "each part in its own block" if args.blocks else "parts round-robin"
    say = (lambda *a, **k: None) if args.p50_json else print
    say(
        f"torch {torch.__version__}, {args.threads} thread(s), {clock} time, {order}; {admin!r}; {ensemble!r}"
    )
    say(f"flow: depth {admin.depth}, hidden {admin.hidden}, heads {admin.heads}, features {admin.features}")
    if old is not None:
        say(f"baseline: sb3_crowdswitch from {args.baseline}, timed first in a child process")
    orca = ORCAPolicy()
    header = f"{'pedestrians':>11}  {'part':<40} {'p50 ms':>8} {'p99 ms':>8} {'p50 / predict':>14}"
    if old is not None:
        header += f" {'old p50':>8} {'old / predict':>14} {'new / old':>10}"
    say(header)
    say("-" * len(header))
    p50s: dict[str, dict[str, float]] = {}
    for human_num in args.humans:
        inputs = observations(human_num, 400)
        env = gym.make(ENV_ID, human_num=human_num)
        model = AWAC("MultiInputPolicy", env, seed=0, device="cpu")
        parts = {"policy (AWAC model.predict)": lambda obs, m=model: m.predict(obs, deterministic=True)}
        if direct_policy is not None:
            direct = direct_policy(model)
            parts["policy (the decision's direct path)"] = lambda obs, d=direct: d.predict(obs, True, True)
        parts |= {
            "score (flow)": admin.score,
            "score (ensemble of 3)": ensemble.score,
            "fallback (ORCA)": orca.predict,
        }
        for name, adm in (("flow", admin), ("ensemble", ensemble)):
            parts[f"decision {name}, fallback drives"] = SwitchingPolicy(
                model, adm, threshold=-np.inf
            ).predict
            parts[f"decision {name}, learned drives"] = SwitchingPolicy(model, adm, threshold=np.inf).predict
        if args.blocks:
            times = {name: timings(fn, inputs, args.repeats) for name, fn in parts.items()}
        else:
            times = round_robin(parts, inputs, args.repeats)
        p50s[str(human_num)] = {name: float(np.percentile(ms, 50)) for name, ms in times.items()}
        bare = p50s[str(human_num)]["policy (AWAC model.predict)"]
        for name, ms in times.items():
            p50 = p50s[str(human_num)][name]
            decision = name.startswith("decision")
            line = f"{human_num:>11}  {name:<40} {p50:8.3f} {np.percentile(ms, 99):8.3f} "
            line += f"{p50 / bare:13.2f}x" if decision else " " * 14
            if old is not None and name not in old[str(human_num)]:
                line += f" {'-':>8}"  # a row the baseline checkout does not have
            elif old is not None:
                before = old[str(human_num)][name]
                ratio = (
                    f"{before / old[str(human_num)]['policy (AWAC model.predict)']:13.2f}x"
                    if decision
                    else ""
                )
                line += f" {before:8.3f} {ratio:>14} {p50 / before:9.2f}x"
            say(line.rstrip())
    if args.p50_json:
        print(json.dumps(p50s))
        return

    print(f"\nbatched decisions, batch {args.batch} (fallback drives every row: score + ORCA)")
    for human_num in args.humans:
        batch = stack_observations(observations(human_num, args.batch, seed=7))
        env = gym.make(ENV_ID, human_num=human_num)
        policy = SwitchingPolicy(
            AWAC("MultiInputPolicy", env, seed=0, device="cpu"), admin, threshold=-np.inf
        )
        ms = timings(lambda obs, p=policy: p.predict(obs), [batch], max(20, args.repeats // 50))
        p50 = np.percentile(ms, 50)
        print(
            f"{human_num:>11} pedestrians: {p50:8.2f} ms per batch, {args.batch / p50 * 1e3:10.0f} decisions/s"
        )


if __name__ == "__main__":
    main()
