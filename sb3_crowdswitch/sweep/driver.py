"""``crowdswitch sweep``: the preset's study over several seeds, on this machine or on a Ray cluster."""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path

from sb3_crowdswitch.sweep.aggregate import (
    errorbar_figures,
    render_sweep_tables,
    seed_results,
    summarize,
    summarize_changes,
)
from sb3_crowdswitch.sweep.config import Preset
from sb3_crowdswitch.sweep.executors import make_executor
from sb3_crowdswitch.sweep.storage import write_json
from sb3_crowdswitch.sweep.tasks import Graph, Storage, build_graph, package_version


def execute(
    preset: Preset,
    storage: Storage,
    executor: str = "local",
    address: str | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
) -> tuple[Graph, dict[str, float]]:
    """Build the graph of ``preset`` and compute every task not in ``storage``; returns the graph and the
    seconds spent per stage (computed tasks only)."""
    runner = make_executor(executor, address=address, workers=preset.workers, num_cpus=num_cpus)
    graph = build_graph(preset)
    storage.open()
    print(
        f"[sweep] preset {preset.name!r}: seeds {list(preset.seeds)}, {len(preset.scenarios)} scenarios, "
        f"{preset.n_cases} cases; {len(graph.tasks)} tasks on the {executor} executor; storage {storage.cache}",
        flush=True,
    )
    start = time.perf_counter()
    computed = runner.run(graph.tasks, storage, progress=progress)
    timings: dict[str, float] = defaultdict(float)
    for report in computed:
        timings[graph.tasks[report["key"]].stage] += report["seconds"]
    timings["tasks (wall)"] = time.perf_counter() - start
    print(
        f"[sweep] {len(computed)} task(s) computed, {len(graph.tasks) - len(computed)} found in the storage"
    )
    return graph, dict(timings)


def run_sweep(
    out: str | Path,
    preset: str = "quick",
    seeds: list[int] | None = None,
    executor: str = "local",
    address: str | None = None,
    storage: str | Path | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
) -> dict:
    """Run the preset over ``seeds`` (default: the preset's) and write ``OUT/results.json`` (every seed and
    the mean +- std), ``OUT/tables.md`` and ``OUT/figures/sweep_<scenario>.png``.

    :param storage: the directory of the cached stage products (default ``OUT``); on a cluster, a directory
        every node sees at the same path.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    chosen = Preset.load(preset, seeds)
    stores = Storage.at(storage or out)
    graph, timings = execute(chosen, stores, executor, address, num_cpus, progress)
    cache = stores.open()
    per_seed = {seed: seed_results(graph, cache, seed) for seed in chosen.seeds}
    summary, changes = summarize(per_seed), summarize_changes(per_seed)
    figures = errorbar_figures(summary, out / "figures")
    meta = {
        "preset": chosen.name,
        "seeds": list(chosen.seeds),
        "n_cases": chosen.n_cases,
        "case_seeds": f"1000..{999 + chosen.n_cases}",
        "executor": executor,
        "figures": [str(p.relative_to(out)) for p in figures],
        "timings_s": timings,
        "version": package_version(),
    }
    document = {
        "summary": summary,
        "outcome_changes": changes,
        "per_seed": {str(s): {**r.results, "outcome_changes": r.changes} for s, r in per_seed.items()},
        "meta": meta,
    }
    write_json(out / "results.json", document)
    (out / "tables.md").write_text(render_sweep_tables(summary, changes, per_seed, meta))
    print(f"[sweep] wrote {out / 'results.json'}, {out / 'tables.md'}, {out / 'figures'}/", flush=True)
    return document
