"""Issue 12's study: switching rules beyond the paper's, chosen on validation cases, read once on test cases.

``python -m sb3_crowdswitch.beyond_study validate --out DIR --awac A0 A1 A2`` runs the learned policy alone and
every candidate trigger setting (horizon x margin x hold of :class:`~sb3_crowdswitch.triggers.ClearanceTrigger`)
on the validation cases 5000-5499 of circle crossing for every AWAC model, then picks the setting: the fastest
mean navigation time among those whose mean success over the models reaches ``--target-success``, else the
most successful.  ``... test --out DIR --awac ... --paper-flows P0 ... --dataset-id ID`` reads the chosen rule and the baselines
(learning-only, the one-step action shield, random switching and a kNN detector at the chosen rule's rate, the
paper's flow rule) on the test cases 1000-1499 once, and the chosen rule in the other scenarios.

Every run is one JSON file under ``DIR/runs`` (metrics, switching rate, per-case successes for Table III), so an
interrupted study resumes where it stopped; ``DIR/validation.json`` and ``DIR/test.json`` collect them with the
mean and std over the models.  The rules read only the observation and the proposed action
(:class:`~sb3_crowdswitch.shield.SwitchingPolicy` with triggers); nothing reads the simulator's state.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from crowdsim.rollout import Episode, rollout
from sb3_crowdswitch.beyond_report import by_setting, frontier_figure, mean_std, mean_success, render
from sb3_crowdswitch.evaluation import count_outcome_changes, metrics, run_method
from sb3_crowdswitch.triggers import ClearanceTrigger, NeverSwitch, ObstacleTrigger

VALIDATION_OFFSET = 5000
TEST_OFFSET = 1000
#: the scenarios of the reproduction's preset, by name (zoo/experiments/reproduce.yml's options)
OTHER_SCENARIOS = ("square_crossing", "dense_circle_crossing", "pillar_crossing", "corridor")
#: the one-step action shield (SNCP-PPO's training-free baseline): does the next 0.25 s step make contact?
ONE_STEP = {"horizon": 0.25, "margin": 0.0, "hold": 1}


def trigger_rule(
    model: Any, horizon: float, margin: float, hold: int = 1, obstacle_radius: float | None = 4.0
):
    """The trigger-only switch: ORCA drives where the proposed action's predicted clearance is short (or a
    static obstacle is within ``obstacle_radius``; None: no such trigger)."""
    from sb3_crowdswitch.shield import SwitchingPolicy

    triggers = [ClearanceTrigger(horizon, margin)]
    if obstacle_radius is not None:
        triggers.append(ObstacleTrigger(obstacle_radius))
    return SwitchingPolicy(model, NeverSwitch(hold), triggers=triggers)


def rule_label(horizon: float, margin: float, hold: int) -> str:
    return f"trigger h={horizon:g} m={margin:g} hold={hold}"


def outcome_changes(reference: dict, record: dict) -> dict[str, int]:
    """Table III counts of ``record`` against the learning-only ``reference`` run on the same cases."""
    ref = dict(zip(reference["cases"], reference["successes"], strict=True))
    return count_outcome_changes(ref, zip(record["cases"], record["successes"], strict=True))


def run_record(episodes: Sequence[Episode], seconds: float, **extra: Any) -> dict[str, Any]:
    """The metrics of one run, its per-case successes (Table III) and how long it took."""
    m = metrics(episodes)
    record = {k: float(m[k]) for k in ("success", "collision", "timeout", "nav_time_mean", "nav_time_std")}
    record["switching_rate"] = float(m["switching_rate"])
    record["cases"] = [int(e.case_seed) for e in episodes]
    record["successes"] = [bool(e.success) for e in episodes]
    record["seconds"] = seconds
    return {**extra, **record}


def choose(
    rows: Sequence[dict],
    target_success: float,
    guard_rows: Sequence[dict] = (),
    guard_success: float | None = None,
) -> dict[str, Any]:
    """The validation choice: the fastest setting whose mean success reaches the target (and, with a guard,
    whose mean success in the guard scenario reaches ``guard_success``), else the most successful.

    :param guard_rows: the trigger settings' runs in the guard scenario (validation cases too).
    :param guard_success: the least mean success a setting may have there (None: no guard).
    """
    settings = by_setting(rows)
    if not settings:
        raise ValueError("no trigger settings were validated")
    summaries = {key: mean_std(runs) for key, runs in settings.items()}
    guarded = mean_success(guard_rows)
    if guard_success is not None:
        missing = sorted(set(summaries) - set(guarded))
        if missing:
            raise ValueError(f"settings {missing} have no run in the guard scenario")
    reaching = [
        k
        for k, s in summaries.items()
        if s["success"]["mean"] >= target_success and (guard_success is None or guarded[k] >= guard_success)
    ]
    if reaching:
        key = min(
            reaching, key=lambda k: (summaries[k]["nav_time_mean"]["mean"], -summaries[k]["success"]["mean"])
        )
    else:
        key = max(
            summaries, key=lambda k: (summaries[k]["success"]["mean"], -summaries[k]["nav_time_mean"]["mean"])
        )
    horizon, margin, hold = key
    return {
        "horizon": horizon,
        "margin": margin,
        "hold": hold,
        "reached_target": bool(reaching),
        **({"guard_success": guarded[key]} if key in guarded else {}),
        **summaries[key],
    }


class Runs:
    """One JSON file per run under ``DIR/runs``: computed once, read back on a rerun."""

    def __init__(self, out: Path) -> None:
        self.root = out / "runs"
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, name: str) -> Path:
        return self.root / (name.replace(" ", "_").replace("/", "-") + ".json")

    def matching(self, pattern: str) -> list[dict]:
        """The records whose run name matches ``pattern`` (``*`` for any text)."""
        return [json.loads(p.read_text()) for p in sorted(self.root.glob(self._path(pattern).name))]

    def get(self, name: str, episodes: Callable[..., list[Episode]], *args: Any, **extra: Any) -> dict:
        """The record of run ``name``: read back, or ``run_record(episodes(*args), **extra)`` computed now."""
        path = self._path(name)
        if path.is_file():
            return json.loads(path.read_text())
        start = time.perf_counter()
        found = episodes(*args)
        record = run_record(found, time.perf_counter() - start, **extra)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record))
        tmp.replace(path)
        print(
            f"[beyond] {name}: success {record['success']:.3f} nav {record['nav_time_mean']:.3f} s "
            f"switching {record['switching_rate']:.3f} ({record['seconds']:.0f} s)",
            flush=True,
        )
        return record


def awac_files(entries: Sequence[str]) -> dict[int, str]:
    """``SEED=PATH`` entries (or bare paths, numbered from 0) as ``{AWAC seed: model file}``."""
    files = {}
    for k, entry in enumerate(entries):
        seed, sep, path = entry.partition("=")
        if not sep:
            seed, path = str(k), entry
        if not seed.isdigit() or int(seed) in files:
            raise ValueError(f"--awac entries are SEED=PATH with distinct seeds, got {entry!r}")
        files[int(seed)] = path
    return files


def _models(files: dict[int, str]) -> list[tuple[int, Any]]:
    from sb3_crowdswitch.model_files import load_model
    from sb3_crowdswitch.model_view import SpaceFitted

    return [(seed, SpaceFitted(load_model(path, device="cpu"))) for seed, path in files.items()]


def _scenario_options(name: str) -> dict:
    from sb3_crowdswitch.recipes import load_recipe

    return dict(load_recipe("experiments/reproduce.yml")["scenarios"][name])


def validate(
    out: Path,
    awac: dict[int, str],
    grid: Sequence[tuple[float, float, int]],
    cases: int,
    target_success: float,
    guard: tuple[str, dict[int, str], float] | None = None,
) -> dict:
    """Learning-only and every trigger setting of ``grid`` on the validation cases; writes ``validation.json``.

    The choice is made among every setting validated in ``out`` for all the models (earlier grids included),
    so a grid may be extended by a later call.

    :param guard: ``(scenario, {AWAC seed: administrator file}, tolerance)``: every setting also runs on that
        scenario's validation cases, and may be chosen only where its mean success there is at most
        ``tolerance`` below the administrator's (the issue's "no scenario loses more than 0.5 points").
    """
    runs, seeds = Runs(out), [VALIDATION_OFFSET + i for i in range(cases)]
    env = _scenario_options("circle_crossing")
    rows, models = [], _models(awac)
    for a, model in models:
        learning = runs.get(
            f"val circle learning a{a}", run_method, model, seeds, env, rule="learning", awac=a
        )
        triggered = _setting_runs(runs, "circle", a, model, grid, seeds, env)
        for record in triggered:
            record["outcome_changes"] = outcome_changes(learning, record)
        rows += [learning, *triggered]
    guard_rows, guard_success, guard_doc = _guard_runs(runs, models, grid, seeds, guard)
    complete = Counter((r["horizon"], r["margin"], r["hold"]) for r in rows if r["rule"] == "trigger")
    rows = [
        r
        for r in rows
        if r["rule"] == "learning" or complete[r["horizon"], r["margin"], r["hold"]] == len(awac)
    ]
    document = {
        "cases": f"{seeds[0]}..{seeds[-1]}",
        "target_success": target_success,
        "choice": choose(rows, target_success, guard_rows, guard_success),
        "learning": mean_std([r for r in rows if r["rule"] == "learning"]),
        "rows": _without_cases(rows),
        **guard_doc,
    }
    (out / "validation.json").write_text(json.dumps(document, indent=2))
    return document


def _setting_runs(
    runs: Runs,
    label: str,
    a: int,
    model: Any,
    grid: Sequence[tuple[float, float, int]],
    seeds: Sequence[int],
    env: dict,
) -> list[dict]:
    """AWAC seed ``a``'s runs of every trigger setting of ``grid`` in one scenario (``label`` names its runs),
    then of the settings earlier calls validated there on the same cases."""
    rows = []
    for horizon, margin, hold in grid:
        extra = {"rule": "trigger", "horizon": horizon, "margin": margin, "hold": hold, "awac": a}
        name = f"val {label} {rule_label(horizon, margin, hold)} a{a}"
        rows.append(runs.get(name, _trigger_run, model, (horizon, margin, hold), seeds, env, **extra))
    for record in runs.matching(f"val {label} trigger * a{a}"):
        if (record["horizon"], record["margin"], record["hold"]) not in grid and record["cases"] == seeds:
            rows.append(record)
    return rows


def _without_cases(rows: Sequence[dict]) -> list[dict]:
    """The records as ``validation.json`` keeps them: without the per-case lists."""
    return [{k: v for k, v in r.items() if k not in ("cases", "successes")} for r in rows]


def _guard_runs(
    runs: Runs,
    models: list[tuple[int, Any]],
    grid: Sequence[tuple[float, float, int]],
    seeds: Sequence[int],
    guard: tuple[str, dict[int, str], float] | None,
) -> tuple[list[dict], float | None, dict]:
    """The guard scenario's runs: its administrator's per model, every setting of ``grid`` (and earlier
    ones of ``out``), the least success a setting may have, and what ``validation.json`` records of it."""
    if guard is None:
        return [], None, {}
    scenario, flows, tolerance = guard
    if set(flows) != {a for a, _ in models}:
        raise ValueError(f"--guard-flows must name one administrator per AWAC seed {[a for a, _ in models]}")
    env, rows, references = _scenario_options(scenario), [], []
    for a, model in models:
        references.append(
            runs.get(
                f"val {scenario} admin a{a}", _admin_run, model, flows[a], seeds, env, rule="admin", awac=a
            )
        )
        rows += _setting_runs(runs, scenario, a, model, grid, seeds, env)
    reference = mean_std(references)["success"]["mean"]
    doc = {"guard": {"scenario": scenario, "administrator_success": reference, "tolerance": tolerance}}
    doc["guard"]["rows"] = _without_cases(rows)
    return rows, reference - tolerance, doc


def _trigger_run(
    model: Any, setting: tuple, seeds: Sequence[int], env: dict, obstacle_radius: float | None = 4.0
):
    return run_method(trigger_rule(model, *setting, obstacle_radius=obstacle_radius), seeds, env)


def _admin_run(model: Any, flow_file: str, seeds: Sequence[int], env: dict) -> list[Episode]:
    from sb3_crowdswitch.flows import load_administrator
    from sb3_crowdswitch.shield import SwitchingPolicy

    return run_method(SwitchingPolicy(model, load_administrator(flow_file)), seeds, env)


def _knn_run(dataset_id: str, model: Any, rate: float, val_seeds, seeds, env: dict) -> list[Episode]:
    from sb3_crowdswitch.shield import SwitchingPolicy

    return run_method(
        SwitchingPolicy(model, _knn_matched(dataset_id, model, rate, val_seeds, env)), seeds, env
    )


def _knn_matched(dataset_id: str, model: Any, rate: float, seeds: Sequence[int], env: dict) -> Any:
    """A kNN detector fitted on the training dataset, its threshold set so that it flags a share ``rate`` of
    the states the learned policy alone visits on the validation cases ``seeds``."""
    from sb3_crowdswitch.dataset_files import open_dataset
    from sb3_crowdswitch.knn_detector import KNNDetector

    detector = KNNDetector().fit(open_dataset(dataset_id)[0])
    visited = rollout(model, seeds, env_kwargs=env, record=True)
    states = {k: np.concatenate([e.observations[k] for e in visited]) for k in ("humans", "mask")}
    return detector.match_rate(states, rate)


def test(
    out: Path,
    awac: dict[int, str],
    paper_flows: Sequence[str],
    dataset_id: str | None,
    cases: int,
    scenarios: Sequence[str],
    random_seeds: int,
) -> dict:
    """The chosen rule and the baselines on the test cases (read once); writes ``test.json``."""
    from sb3_crowdswitch.shield import RandomSwitch, SwitchingPolicy

    validation = json.loads((out / "validation.json").read_text())
    choice = validation["choice"]
    chosen = (choice["horizon"], choice["margin"], choice["hold"])
    label = rule_label(*chosen)
    # the kNN detector flags the share of states the chosen rule hands over on the validation cases
    val_rate = choice["switching_rate"]["mean"]
    runs, seeds = Runs(out), [TEST_OFFSET + i for i in range(cases)]
    val_seeds = [VALIDATION_OFFSET + i for i in range(cases)]
    circle = _scenario_options("circle_crossing")
    by_rule: dict[str, list[dict]] = {}

    def add(rule: str, record: dict, reference: dict | None) -> None:
        if reference is not None:
            record["outcome_changes"] = outcome_changes(reference, record)
        by_rule.setdefault(rule, []).append(record)

    for a, model in _models(awac):
        learning = runs.get(f"test circle learning a{a}", run_method, model, seeds, circle, awac=a)
        add("learning", learning, learning)
        rule = runs.get(f"test circle {label} a{a}", _trigger_run, model, chosen, seeds, circle, awac=a)
        add(f"proposed ({label})", rule, learning)
        one_step = (ONE_STEP["horizon"], ONE_STEP["margin"], ONE_STEP["hold"])
        one = runs.get(
            f"test circle one-step a{a}", _trigger_run, model, one_step, seeds, circle, None, awac=a
        )
        add("one-step action shield", one, learning)
        for s in range(random_seeds):
            policy = SwitchingPolicy(model, RandomSwitch(rule["switching_rate"], seed=s))
            rand = runs.get(
                f"test circle random a{a} s{s}", run_method, policy, seeds, circle, awac=a, switch_seed=s
            )
            add("random switching (matched rate)", rand, learning)
        if dataset_id is not None:
            rate = val_rate
            knn = runs.get(
                f"test circle knn a{a}",
                _knn_run,
                dataset_id,
                model,
                rate,
                val_seeds,
                seeds,
                circle,
                awac=a,
                matched_rate=rate,
            )
            add("kNN detector (matched rate)", knn, learning)
        for f, flow in enumerate(paper_flows):
            paper = runs.get(
                f"test circle paper a{a} f{f}", _admin_run, model, flow, seeds, circle, awac=a, flow=f
            )
            add("proposed (paper)", paper, learning)
    others: dict[str, dict[str, list[dict]]] = {}
    for scenario in scenarios:
        options = _scenario_options(scenario)
        for a, model in _models(awac):
            record = runs.get(
                f"test {scenario} {label} a{a}", _trigger_run, model, chosen, seeds, options, awac=a
            )
            others.setdefault(scenario, {}).setdefault(f"proposed ({label})", []).append(record)
    strip = ("cases", "successes")
    document = {
        "cases": f"{seeds[0]}..{seeds[-1]}",
        "choice": choice,
        "circle_crossing": {
            rule: {
                "mean_std": mean_std(rs),
                "runs": [{k: v for k, v in r.items() if k not in strip} for r in rs],
            }
            for rule, rs in by_rule.items()
        },
        "other_scenarios": {
            sc: {
                rule: {
                    "mean_std": mean_std(rs),
                    "runs": [{k: v for k, v in r.items() if k not in strip} for r in rs],
                }
                for rule, rs in per.items()
            }
            for sc, per in others.items()
        },
    }
    (out / "test.json").write_text(json.dumps(document, indent=2))
    (out / "tables.md").write_text(render(document))
    return document


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_crowdswitch.beyond_study", description=__doc__.split("\n")[0]
    )
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--out", required=True, type=Path)
    common.add_argument(
        "--awac", nargs="+", required=True, help="AWAC model files (SEED=PATH), one per AWAC seed"
    )
    common.add_argument("--cases", type=int, default=500)
    sub = parser.add_subparsers(dest="phase", required=True)
    val = sub.add_parser("validate", parents=[common])
    val.add_argument("--horizons", type=float, nargs="+", default=[0.5, 1.0, 1.5])
    val.add_argument("--margins", type=float, nargs="+", default=[0.05])
    val.add_argument("--holds", type=int, nargs="+", default=[1])
    val.add_argument("--target-success", type=float, default=0.99)
    val.add_argument("--guard-scenario", default=None, help="also run every setting here (validation cases)")
    val.add_argument("--guard-flows", nargs="*", default=[], help="SEED=PATH: the guard's administrators")
    val.add_argument("--guard-tolerance", type=float, default=0.005, help="success it may lose to them")
    tst = sub.add_parser("test", parents=[common])
    tst.add_argument("--paper-flows", nargs="*", default=[], help="paper-setting administrator files")
    tst.add_argument("--dataset-id", default=None, help="Minari dataset of the kNN detector (None: no kNN)")
    tst.add_argument("--scenarios", nargs="*", default=list(OTHER_SCENARIOS))
    tst.add_argument("--random-seeds", type=int, default=1)
    fig = sub.add_parser("figure", help="the validation frontier (success against navigation time)")
    fig.add_argument("--out", required=True, type=Path)
    fig.add_argument("path", type=Path)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)  # as the sweep's evaluations: the numbers do not depend on the machine's cores
    args.out.mkdir(parents=True, exist_ok=True)
    if args.phase == "validate":
        grid = list(itertools.product(args.horizons, args.margins, args.holds))
        guard = None
        if args.guard_scenario is not None:
            guard = (args.guard_scenario, awac_files(args.guard_flows), args.guard_tolerance)
        doc = validate(args.out, awac_files(args.awac), grid, args.cases, args.target_success, guard)
        print(json.dumps(doc["choice"], indent=2))
    elif args.phase == "test":
        doc = test(
            args.out,
            awac_files(args.awac),
            args.paper_flows,
            args.dataset_id,
            args.cases,
            args.scenarios,
            args.random_seeds,
        )
        print((args.out / "tables.md").read_text())
    else:
        frontier_figure(json.loads((args.out / "validation.json").read_text()), args.path)


if __name__ == "__main__":
    main()
