"""``crowdswitch reproduce``: the paper's simulation study (Section V) for one seed, stage by stage.

Stages (tasks of :mod:`sb3_crowdswitch.sweep`): collect the 200-episode square-crossing dataset -> train
AWAC -> fit the flow administrators (every setting of ``zoo/hyperparams/flow.yml``: the paper's and ours) ->
evaluate every method over the test cases of every scenario (ORCA, straight line, learning-only, the proposed
method in each setting and in each of ``flow.yml``'s ``rules`` (triggers, nothing fitted), random switching at
the measured rate of each setting the preset's ``random_switch_match`` names) -> tables and figures.  Every task's product is cached under ``DIR/cache`` by a
hash of its whole configuration and its stage's code version, so a rerun (or a run resumed after an
interruption) computes only what is missing.  Cache files load without unpickling (see
:mod:`sb3_crowdswitch.sweep.storage`); a damaged entry is refused by name (delete it to recompute).  All
numbers, the seed included, come from the preset in ``zoo/experiments/reproduce.yml`` and the recipes in
``zoo/hyperparams``; ``crowdswitch sweep`` runs the same tasks over several seeds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from crowdsim.processes import spawn_pool
from sb3_crowdswitch import plots
from sb3_crowdswitch.sweep.aggregate import EXTRA_COLUMNS, TABLE_COLUMNS, seed_results
from sb3_crowdswitch.sweep.config import Preset, as_preset
from sb3_crowdswitch.sweep.driver import execute
from sb3_crowdswitch.sweep.executors import worker_count
from sb3_crowdswitch.sweep.storage import EPISODE_ARRAYS, Cache, jsonable, load_entry, read_json, save_entry
from sb3_crowdswitch.sweep.tasks import Storage, build_graph, load_flow, load_model, package_version, run_task

__all__ = [
    "EPISODE_ARRAYS",
    "Cache",
    "Stages",
    "load_entry",
    "render_tables",
    "run",
    "save_entry",
    "trained_model",
]

_jsonable = jsonable  # the name the perception study imports


class Stages:
    """Wall-time bookkeeping of the stages."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        start = time.perf_counter()
        print(f"[reproduce] stage {name} ...", flush=True)
        value = fn()
        self.timings[name] = time.perf_counter() - start
        print(f"[reproduce] stage {name}: {self.timings[name]:.1f} s", flush=True)
        return value


def _stage_outputs(settings: Preset | dict, cache: Cache, stages: tuple[str, ...], progress: bool):
    """The first seed's graph with the tasks of ``stages`` computed into ``cache`` (datasets where Minari's
    setting says)."""
    preset = as_preset(settings)
    graph = build_graph(preset.with_seeds(preset.seeds[:1]))
    storage = Storage(str(cache.root))
    for task in graph.tasks.values():
        if task.stage in stages:
            run_task(task, storage, progress=progress)
    return graph


def trained_model(settings: Preset | dict, cache: Cache, progress: bool = False):
    """The AWAC model of the preset's first seed, trained unless cached: (model, cache key, training report)."""
    graph = _stage_outputs(settings, cache, ("dataset", "awac"), progress)
    key = next(iter(graph.awac.values()))
    return load_model(cache, key), key, read_json(cache.path("awac", key, ".json"))


def _fit_flows(settings: Preset | dict, cache: Cache, progress: bool = False) -> dict[str, tuple[Any, str]]:
    """The administrators of the preset's first seed, fitted unless cached: ``{setting: (admin, key)}``."""
    graph = _stage_outputs(settings, cache, ("dataset", "flow"), progress)
    flows = {}
    for (seed, setting), key in graph.flows.items():
        flows[setting] = (load_flow(cache, graph.flow_file(seed, setting)), key)
        print(f"  flow {setting}: threshold {flows[setting][0].threshold:.3f}", flush=True)
    return flows


def _report(scenario: str, method: str, m: dict) -> None:
    rate = (
        "" if math.isnan(m.get("switching_rate", float("nan"))) else f"  fallback {m['switching_rate']:.3f}"
    )
    print(
        f"  {scenario:>22s} {method:<22s} success {m['success']:.3f}  nav time "
        f"{m['nav_time_mean']:.2f} +- {m['nav_time_std']:.2f} s{rate}",
        flush=True,
    )


def _figures(out: Path, preset: Preset, episodes: dict, flows: dict) -> list[str]:
    """Draw every figure (in :func:`figure_jobs`' order), side by side in ``preset.workers`` processes."""
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    jobs = figure_jobs(figures, preset.trajectory_examples, episodes, flows)
    workers = worker_count(preset.workers, len(jobs))
    if workers == 1:
        written = [draw(*args) for draw, args in jobs]
    else:  # matplotlib draws on one core: the big trajectory grids take seconds each
        with spawn_pool(workers) as pool:
            written = [future.result() for future in [pool.submit(draw, *args) for draw, args in jobs]]
    return [str(p.relative_to(out)) for p in written]


def figure_jobs(
    figures: Path, n: int, episodes: dict, flows: dict
) -> list[tuple[Callable[..., Path], tuple]]:
    """Each figure as ``(plots function, its arguments)``: the trajectory grids (the slowest) first, each with
    only the episodes it draws."""
    jobs: list[tuple[Callable[..., Path], tuple]] = []
    for scenario, per_method in episodes.items():
        drawn = {method: runs[:n] for method, runs in per_method.items()}
        jobs.append((plots.trajectories, (drawn, figures / f"fig6_trajectories_{scenario}.png", n, scenario)))
    first = {s: e["ORCA"][0] for s, e in episodes.items()}
    jobs.append((plots.scenario_examples, (first, figures / "fig5_scenarios.png")))
    main = "circle_crossing" if "circle_crossing" in episodes else next(iter(episodes))
    for setting in flows:
        method = f"proposed ({setting})"
        runs = episodes[main][method]
        example = next((e for e in runs if e.success and e.extras["active"].any()), runs[0])
        title = f"{main}, {method}: case {example.case_seed - 1000}"
        jobs.append((plots.switching_points, (example, figures / f"fig7_switching_{setting}.png", title)))
        heatmap = f"{main}, {method}: fallback share"
        jobs.append((plots.switching_heatmap, (runs, figures / f"fig8_heatmap_{setting}.png", heatmap)))
        scores = {s: np.concatenate([e.extras["score"] for e in eps[method]]) for s, eps in episodes.items()}
        admin = flows[setting][0]
        lines = {"threshold": admin.threshold}
        if admin.exit_threshold != admin.threshold and np.isfinite(admin.exit_threshold):
            lines["exit threshold"] = admin.exit_threshold
        title = f"administrator scores ({setting})"
        jobs.append((plots.score_histograms, (scores, lines, figures / f"scores_{setting}.png", title)))
    return jobs


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def render_tables(results: dict, changes: dict, preset: Preset, meta: dict) -> str:
    """Markdown: Tables I-III with the paper's numbers beside ours, then the other scenarios."""
    n = preset.n_cases
    lines = [
        "# Results",
        "",
        f"{n} test cases per scenario (seeds 1000 .. {999 + n}); preset `{meta['preset']}`. "
        "Rows marked *(paper)* are the published numbers. Random switching is averaged over the switch seeds "
        "given in its row; its rate is the named setting's measured rate in that scenario.",
        "",
    ]
    titles = {"square_crossing": "Table I: square crossing", "circle_crossing": "Table II: circle crossing"}
    order = [s for s in ("square_crossing", "circle_crossing") if s in results] + [
        s for s in results if s not in titles
    ]
    paper = preset.paper_results
    columns = TABLE_COLUMNS + EXTRA_COLUMNS
    for scenario in order:
        lines += [f"## {titles.get(scenario, scenario)}", "", "| method | " + " | ".join(columns) + " |"]
        lines.append("|" + "---|" * (len(columns) + 1))
        for method, m in results[scenario].items():
            label = method + (f" ({m['n_switch_seeds']} seeds)" if "n_switch_seeds" in m else "")
            lines.append(f"| {label} | " + " | ".join(_fmt(m.get(c)) for c in columns) + " |")
        for method, m in paper.get(scenario, {}).items():
            lines.append(f"| {method} *(paper)* | " + " | ".join(_fmt(m.get(c)) for c in columns) + " |")
        lines.append("")
    lines += [
        "## Table III: outcome changes against learning-only",
        "",
        "S-F: learning-only succeeded, the method failed; F-S: the reverse (counts over the test cases).",
        "",
        "| scenario | method | S-S | S-F | F-S | F-F |",
        "|---|---|---|---|---|---|",
    ]
    for scenario in order:
        for method, c in changes.get(scenario, {}).items():
            lines.append(
                f"| {scenario} | {method} | "
                + " | ".join(_fmt(c[k]) for k in ("S-S", "S-F", "F-S", "F-F"))
                + " |"
            )
        for method, c in preset.paper_outcome_changes.get(scenario, {}).items():
            row = " | ".join(str(c[k]) for k in ("S-S", "S-F", "F-S", "F-F"))
            lines.append(f"| {scenario} | {method} *(paper)* | {row} |")
    lines += ["", "## Stage timings (s)", ""]
    lines += [f"- {stage}: {seconds:.1f}" for stage, seconds in meta["timings_s"].items()]
    return "\n".join(lines) + "\n"


def run(
    out: str | Path,
    preset: str = "paper",
    progress: bool = True,
    executor: str = "local",
    address: str | None = None,
    seed: int | None = None,
    storage: str | Path | None = None,
    num_cpus: int | None = None,
) -> dict:
    """Run the reproduction with a preset of ``zoo/experiments/reproduce.yml``; returns ``results.json``'s dict.

    :param executor: ``local`` or ``ray`` (see :mod:`sb3_crowdswitch.sweep.executors`).
    :param address: the Ray cluster (``auto``, ``ray://host:port``); None starts a private local instance.
    :param seed: the seed (default: the preset's, which must then name one).
    :param storage: the cache directory's parent (default ``OUT``); on a cluster, shared by every node.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = Preset.load(preset, None if seed is None else [seed])
    if len(chosen.seeds) != 1:
        raise ValueError(
            f"preset {preset!r} names seeds {list(chosen.seeds)}: reproduce runs one (--seed), "
            "crowdswitch sweep runs several"
        )
    stores = Storage.at(storage or out)
    graph, timings = execute(chosen, stores, executor, address, num_cpus, progress)
    cache = stores.open()
    (seed,) = chosen.seeds
    found = seed_results(graph, cache, seed, keep_episodes=True)
    for scenario, methods in found.results.items():
        for method, m in methods.items():
            _report(scenario, method, m)
    flows = {s: (load_flow(cache, graph.flow_file(seed, s)), graph.flows[seed, s]) for s in graph.settings}
    start = time.perf_counter()
    figures = _figures(out, chosen, found.episodes, flows)
    timings["figures"] = time.perf_counter() - start
    awac = graph.tasks[graph.awac[seed]]
    train_report = read_json(cache.path("awac", awac.key, ".json"))
    meta = {
        "preset": preset,
        "seed": seed,
        "n_cases": chosen.n_cases,
        "case_seeds": f"1000..{999 + chosen.n_cases}",
        "dataset_id": read_json(cache.path("dataset", awac.params["dataset"], ".json"))["dataset_id"],
        "training": {k: v for k, v in train_report.items() if k != "hyperparams"},
        "administrators": {
            name: {
                "threshold": admin.threshold,
                "exit_threshold": admin.exit_threshold,
                **admin.get_hparams(),
            }
            for name, (admin, _) in flows.items()
        },
        "rules": graph.rules,
        "figures": figures,
        "timings_s": timings,
        "version": package_version(),
    }
    document = {**found.results, "outcome_changes": found.changes, "meta": meta}
    (out / "results.json").write_text(json.dumps(jsonable(document), indent=2))
    (out / "tables.md").write_text(render_tables(found.results, found.changes, chosen, meta))
    print(f"[reproduce] wrote {out / 'results.json'}, {out / 'tables.md'}, {out / 'figures'}/")
    return document
