"""The shielded-agents study: does the switching shield help agents we did not train ourselves?

``python -m sb3_crowdswitch.online_agents --out DIR [--preset quick|paper]`` (and the reproduction's optional
``crowdswitch reproduce --with-online-agents`` stage, through :func:`run_online_agents`):

1. train PPO, SAC and TQC online from ``zoo/hyperparams/{ppo,sac,tqc}.yml`` through rl_zoo3 itself
   (:mod:`~sb3_crowdswitch.online_training`), one run at a time on one thread, keeping each run's monitor
   files and TensorBoard events;
2. take the reproduction's AWAC and administrators: the study builds the reproduction's task graph
   (:func:`sb3_crowdswitch.sweep.build_graph`) for the preset's first seed and the study's shield settings,
   and runs its ``dataset``, ``awac`` and ``flow`` tasks, so one fit (one cache entry, one key) serves both;
3. evaluate every agent raw and behind the shield (the preset's ORCA as fallback) in every named setting on
   the preset's test cases of every scenario; AWAC's rows are the reproduction's own ``learning`` and
   ``proposed (<setting>)`` evaluation tasks;
4. write ``DIR/online_agents.json``, ``DIR/online_agents.md`` and two figures under ``DIR/figures/``
   (:mod:`~sb3_crowdswitch.online_report`).

Everything is cached in the reproduction's storage (``DIR/cache`` by default): a rerun computes only what is
missing. ``--check`` reads every recipe the study uses and prints its plan without running anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Sequence
from concurrent.futures import as_completed
from pathlib import Path
from typing import NamedTuple

from crowdsim import ORCAPolicy
from crowdsim.processes import spawn_pool
from crowdsim.rollout import case_seeds
from sb3_crowdswitch.evaluation import metrics, run_method
from sb3_crowdswitch.flows import load_administrator
from sb3_crowdswitch.model_view import SpaceFitted
from sb3_crowdswitch.online_models import load_online_model
from sb3_crowdswitch.online_report import (
    figure_success,
    figure_training,
    keep_traces,
    render_tables,
    shield_check,
)
from sb3_crowdswitch.online_training import ONLINE_ALGOS, Agent, online_key, online_recipe, train_online_agent
from sb3_crowdswitch.recipes import load_recipe
from sb3_crowdswitch.reproduce import Stages, trained_model
from sb3_crowdswitch.shield import SwitchingPolicy
from sb3_crowdswitch.sweep import Graph, Preset, Storage, Task, build_graph, code_version, run_task
from sb3_crowdswitch.sweep.storage import Cache, file_sha256, jsonable, load_entry, read_json
from sb3_crowdswitch.sweep.tasks import package_version

STUDY_RECIPE = "experiments/online_agents.yml"


def study_preset(
    name: str, settings: Sequence[str] | None = None, scenarios: Sequence[str] | None = None
) -> tuple[Preset, dict]:
    """The reproduction preset ``name`` for the study (first seed, the study's shield settings as its
    administrator settings) and the study's own entry of ``zoo/experiments/online_agents.yml``.

    :param settings: shield settings instead of the study preset's ``shield_settings``
    :param scenarios: a subset of the preset's scenarios (default: all)
    """
    presets = load_recipe(STUDY_RECIPE).get("presets", {})
    if name not in presets:
        raise ValueError(f"{STUDY_RECIPE} has no preset {name!r}; known: {sorted(presets)}")
    study = dict(presets[name])
    unknown = sorted(set(study.get("algos", ())) - set(ONLINE_ALGOS))
    if unknown:
        raise ValueError(
            f"{STUDY_RECIPE} preset {name!r}: unknown algorithm(s) {unknown}; known: {ONLINE_ALGOS}"
        )
    settings = study.get("shield_settings") if settings is None else list(settings)
    if not settings or not all(isinstance(s, str) for s in settings):
        raise ValueError(f"{STUDY_RECIPE} preset {name!r}: shield_settings must name flow.yml settings")
    reproduction = Preset.load(name)
    unknown = sorted(set(scenarios or ()) - set(reproduction.scenarios))
    if unknown:
        raise ValueError(
            f"preset {name!r} has no scenario(s) {unknown}; known: {list(reproduction.scenarios)}"
        )
    chosen = {s: o for s, o in reproduction.scenarios.items() if scenarios is None or s in scenarios}
    preset = dataclasses.replace(
        reproduction.with_seeds(reproduction.seeds[:1]),
        flow_settings=tuple(settings),
        random_switch_match=(),
        scenarios=chosen,
    )
    return preset, study


def _steps(study: dict, algo: str) -> int | None:
    return (study.get("n_timesteps") or {}).get(algo)


def study_plan(preset: str, storage: Storage, algos: Sequence[str] | None = None) -> list[str]:
    """Read every recipe the study uses and list its work: what is cached and what would run."""
    chosen, study = study_preset(preset)
    graph = build_graph(chosen)
    cache_root = Path(storage.cache)
    lines = [f"[online agents] preset {preset}: shield settings {', '.join(graph.settings)}"]
    for algo in study["algos"] if algos is None else algos:
        hyper = online_recipe(algo, chosen.train_env)
        steps = int(_steps(study, algo) or hyper["n_timesteps"])
        key = online_key(algo, hyper, steps, int(study["seed"]))
        done = (cache_root / f"online-{algo}-{key}" / "report.json").is_file()
        lines.append(f"  {'cached' if done else 'to run':<7} train {algo} ({steps} env steps)  [{key}]")
    for task in graph.tasks.values():
        if task.stage in ("dataset", "awac", "flow"):
            lines.append(f"  {'cached' if task.done(storage) else 'to run':<7} {task.label}  [{task.key}]")
    n_agents = len(study["algos"] if algos is None else algos) + 1
    lines.append(
        f"  evaluations: {n_agents} agents x {1 + len(graph.settings)} methods x {len(chosen.scenarios)} "
        f"scenarios, {chosen.n_cases} cases each"
    )
    return lines


def file_key(path: str | os.PathLike) -> str:
    """The cache key of a model or administrator file given by path: a digest of its bytes."""
    return Cache.key("file", file_sha256(path))


def flow_sources(graph: Graph, storage: Storage, files: dict[str, str] | None = None) -> dict:
    """setting -> (administrator file, key): the graph's ``flow`` task outputs (the reproduction's), or for
    the settings in ``files`` that file (e.g. another reproduction's ``cache/flow-<setting>-<key>.pt``)."""
    (seed,) = graph.preset.seeds
    files = files or {}
    unknown = sorted(set(files) - set(graph.settings))
    if unknown:
        raise ValueError(f"administrator file(s) given for {unknown}, which the study does not evaluate")
    for setting, path in files.items():
        if not Path(path).is_file():
            raise FileNotFoundError(f"administrator file {path} ({setting}) not found")
    return {
        setting: (str(files[setting]), file_key(files[setting]))
        if setting in files
        else (str(Path(storage.cache) / graph.flow_file(seed, setting)), graph.flows[seed, setting])
        for setting in graph.settings
    }


def administrators(sources: dict) -> dict:
    """The fitted administrators of :func:`flow_sources`: setting -> (administrator, key)."""
    flows = {}
    for setting, (path, key) in sources.items():
        flows[setting] = (load_administrator(path), key)
        print(f"  flow {setting}: threshold {flows[setting][0].threshold:.3f}", flush=True)
    return flows


def _report(scenario: str, agent: str, method: str, m: dict, seconds: float) -> None:
    print(
        f"  {scenario:>22} {agent:>4} {method:<28} success {m['success']:.3f} "
        f"collision {m['collision']:.3f} switching {m['switching_rate']:.3f} ({seconds:.1f} s)",
        flush=True,
    )


class EvalItem(NamedTuple):
    """One evaluation: an agent raw or shielded in one scenario. Either a task of the reproduction's graph
    (AWAC's rows, ``task``) or a study entry (``model_file``, ``flow_file``, stored under ``key``)."""

    scenario: str
    agent: str
    method: str
    setting: str | None = None  # the administrator setting it needs (None: raw)
    task: Task | None = None
    model_file: str | None = None
    online: bool = True
    flow_file: str | None = None
    key: str = ""


def _load_agent_model(path: str, online: bool):
    from sb3_crowdswitch.model_files import load_model

    return load_online_model(path) if online else load_model(path, device="cpu")


def evaluate_item(item: EvalItem, preset: Preset, storage: Storage, progress: bool) -> tuple[dict, float]:
    """Run (or read from the cache) one evaluation on one torch thread: (metrics, seconds)."""
    import torch

    start = time.perf_counter()
    cache = storage.open()
    if item.task is not None:
        run_task(item.task, storage, progress=progress)
        episodes = load_entry(Path(storage.cache) / item.task.outputs[0])[1]
        return metrics(episodes), time.perf_counter() - start
    torch.set_num_threads(1)  # as the reproduction's evaluation tasks: the numbers must not depend on it
    model = _load_agent_model(item.model_file, item.online)
    if item.flow_file is None:
        policy = SpaceFitted(model)
    else:
        fallback = ORCAPolicy(**preset.orca_options())
        policy = SwitchingPolicy(model, load_administrator(item.flow_file), fallback=fallback)
    options = preset.scenarios[item.scenario]
    episodes = cache.episodes(
        "online-eval",
        item.key,
        lambda: run_method(policy, case_seeds(preset.n_cases), options, preset.batch_size, progress=progress),
    )
    return metrics(episodes), time.perf_counter() - start


def evaluation_items(graph: Graph, agents: dict[str, Agent], sources: dict, awac_tasks: bool) -> list:
    """Every evaluation of the study, in the tables' order (``sources``: :func:`flow_sources`).
    ``awac_tasks``: AWAC's rows are the reproduction's own ``learning`` / ``proposed (<setting>)`` tasks
    (its AWAC and administrators came from the graph)."""
    preset = graph.preset
    (seed,) = preset.seeds
    versions = (code_version("eval"), package_version())
    items = []
    for scenario, options in preset.scenarios.items():
        for name, agent in agents.items():
            for setting in (None, *graph.settings):
                method = "raw" if setting is None else f"shield ({setting})"
                if name == "awac" and awac_tasks:
                    task_name = "learning" if setting is None else f"proposed ({setting})"
                    task = graph.tasks[graph.evals[seed, scenario, task_name]]
                    items.append(EvalItem(scenario, name, method, setting, task=task))
                    continue
                flow_file, flow_key = (None, None) if setting is None else sources[setting]
                key = Cache.key(
                    scenario,
                    options,
                    preset.n_cases,
                    preset.batch_size,
                    agent.key,
                    flow_key,
                    preset.orca_options(),
                    *versions,
                )
                items.append(
                    EvalItem(
                        scenario, name, method, setting, None, str(agent.path), name != "awac", flow_file, key
                    )
                )
    return items


def evaluate(
    items: list[EvalItem],
    flow_tasks: dict[str, Task],
    preset: Preset,
    storage: Storage,
    workers: int,
    progress: bool,
) -> dict:
    """Fit the administrators (``flow_tasks``: setting -> the reproduction's task, skipped when cached) and
    run the evaluations; returns scenario -> agent -> method (``raw`` or ``shield (<setting>)``) -> metrics.

    With ``workers`` > 1 a pool of that many processes runs the fits and the evaluations together, each
    evaluation as soon as its administrator is there. Every result is a cache entry keyed by its inputs, so
    the pool changes no number.
    """
    found: dict[EvalItem, dict] = {}

    def record(item: EvalItem, value: tuple[dict, float]) -> None:
        found[item] = value[0]
        _report(item.scenario, item.agent, item.method, value[0], value[1])

    if workers == 1:
        for task in flow_tasks.values():
            run_task(task, storage, progress=progress)
        for item in items:
            record(item, evaluate_item(item, preset, storage, progress))
    else:
        with spawn_pool(workers) as pool:
            to_fit = {s: task for s, task in flow_tasks.items() if not task.done(storage)}
            ready = {item.setting for item in items} - set(to_fit)
            # the fits first: local_ensemble's is the longest job of the study
            futures = {pool.submit(run_task, task, storage): setting for setting, task in to_fit.items()}
            waiting = list(items)

            def submit_ready() -> None:
                for item in [i for i in waiting if i.setting in ready]:
                    waiting.remove(item)
                    futures[pool.submit(evaluate_item, item, preset, storage, False)] = item

            submit_ready()
            while futures:
                done = next(as_completed(futures))
                what = futures.pop(done)
                if isinstance(what, EvalItem):
                    record(what, done.result())
                else:
                    print(f"  flow {what} fitted ({done.result()['seconds']:.0f} s)", flush=True)
                    ready.add(what)
                    submit_ready()
    results: dict[str, dict[str, dict[str, dict]]] = {}
    for item in items:
        results.setdefault(item.scenario, {}).setdefault(item.agent, {})[item.method] = found[item]
    return results


def awac_from_file(path: str | os.PathLike) -> Agent:
    """An AWAC model file (:mod:`~sb3_crowdswitch.model_files`, e.g. a reproduction's
    ``cache/awac-<key>.safetensors``) as the study's AWAC; its training report is the ``.json`` beside it."""
    from sb3_crowdswitch.model_files import load_model

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"AWAC model file {path} not found")
    model = load_model(path, device="cpu")
    sidecar = path.with_suffix(".json")
    report = read_json(sidecar) if sidecar.is_file() else {}
    report = {**report, "model_file": str(path)}
    return Agent(model, file_key(path), report, path)


def run_online_agents(
    out_dir: str | os.PathLike,
    preset: str = "paper",
    cache_dir: str | os.PathLike | None = None,
    algos: Sequence[str] | None = None,
    include_awac: bool = True,
    progress: bool = True,
    awac_file: str | os.PathLike | None = None,
    workers: int = 1,
    settings: Sequence[str] | None = None,
    flow_files: dict[str, str] | None = None,
    scenarios: Sequence[str] | None = None,
) -> dict:
    """
    Run the study and write its outputs under ``out_dir``; returns ``online_agents.json``'s dict.

    :param out_dir: output folder (``online_agents.json``, ``online_agents.md``, ``figures/``, traces)
    :param preset: ``quick`` or ``paper`` (``zoo/experiments/reproduce.yml`` and ``online_agents.yml``)
    :param cache_dir: cache folder; default ``out_dir/cache``, the reproduction's, so that its AWAC, its
        administrators and its AWAC evaluations are reused when the study runs in the same folder
    :param algos: online algorithms to train (default: the preset's, ``ppo``, ``sac``, ``tqc``)
    :param include_awac: also shield the reproduction's AWAC
    :param progress: progress bars
    :param awac_file: AWAC from this model file (e.g. another reproduction's cache entry) instead of the
        reproduction's AWAC task
    :param workers: evaluation processes (each on one torch thread; results do not depend on it)
    :param settings: shield settings instead of ``zoo/experiments/online_agents.yml``'s
    :param flow_files: setting -> administrator file to use instead of the reproduction's ``flow`` task
    :param scenarios: a subset of the preset's scenarios (default: all)
    """
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    default = Storage.at(out)
    storage = default if cache_dir is None else Storage(str(Path(cache_dir).resolve()), default.datasets)
    cache = storage.open()
    chosen, study = study_preset(preset, settings, scenarios)
    algos = list(study["algos"] if algos is None else algos)
    graph = build_graph(chosen)
    stages = Stages()
    agents: dict[str, Agent] = {}
    for algo in algos:  # one training at a time: each run is timed on its own
        agents[algo] = stages.run(
            f"train {algo}",
            lambda algo=algo: train_online_agent(
                algo, chosen.train_env, int(study["seed"]), _steps(study, algo), cache, progress
            ),
        )
    if include_awac and awac_file is not None:
        agents["awac"] = awac_from_file(awac_file)
    elif include_awac:
        model, key, report = stages.run("train awac", lambda: trained_model(chosen, cache, progress))
        agents["awac"] = Agent(model, key, report, cache.path("awac", key, ".safetensors"))
    (seed,) = chosen.seeds
    for task in graph.tasks.values():
        if task.stage == "dataset":
            run_task(task, storage, progress=progress)
    sources = flow_sources(graph, storage, flow_files)
    flow_tasks = {s: graph.tasks[graph.flows[seed, s]] for s in graph.settings if s not in (flow_files or {})}
    items = evaluation_items(graph, agents, sources, awac_tasks=awac_file is None and not flow_files)
    results = stages.run(
        "flow and evaluate",
        lambda: evaluate(items, flow_tasks, chosen, storage, workers, progress),
    )
    flows = administrators(sources)
    check = shield_check(results)
    reports = {name: agent.report for name, agent in agents.items()}
    online_reports = {name: agents[name].report for name in algos}
    figures = [
        str(figure_success(results, out / "figures" / "online_agents_success.png")),
        str(figure_training(online_reports, out / "figures" / "online_agents_training.png")),
    ]
    meta = {
        "preset": preset,
        "n_cases": chosen.n_cases,
        "case_seeds": f"1000..{999 + chosen.n_cases}",
        "training": {
            name: {k: v for k, v in report.items() if k not in ("trace", "hyperparams")}
            for name, report in reports.items()
        },
        "agent_keys": {name: agent.key for name, agent in agents.items()},
        "administrators": {name: float(admin.threshold) for name, (admin, _) in flows.items()},
        "administrator_files": {name: path for name, (path, _) in sources.items()},
        "administrator_keys": {name: key for name, (_, key) in flows.items()},
        "figures": figures,
        "traces": keep_traces(online_reports, out),
        "timings_s": stages.timings,
        "workers": workers,
        "load_average_at_end": os.getloadavg(),
        "version": package_version(),
    }
    document = {"results": results, "shield_check": check, "meta": meta}
    (out / "online_agents.json").write_text(json.dumps(jsonable(document), indent=2))
    (out / "online_agents.md").write_text(render_tables(results, check, reports, meta))
    print(
        f"[online agents] wrote {out / 'online_agents.json'}, {out / 'online_agents.md'}, {out / 'figures'}/"
    )
    return document


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def setting_file(text: str) -> tuple[str, str]:
    """``SETTING=FILE`` as (setting, file): an argparse type."""
    setting, sep, path = text.partition("=")
    if not sep or not setting or not path:
        raise argparse.ArgumentTypeError(f"expected SETTING=FILE, got {text!r}")
    return setting, path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_crowdswitch.online_agents",
        description="Train PPO/SAC/TQC from the zoo recipes and evaluate them (and AWAC) raw and shielded.",
    )
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--preset", default="paper", choices=["paper", "quick"])
    parser.add_argument("--cache", help="cache directory (default OUT/cache, the reproduction's)")
    parser.add_argument(
        "--algos", nargs="+", choices=ONLINE_ALGOS, help="online agents (default: the preset's)"
    )
    parser.add_argument("--no-awac", action="store_true", help="leave the reproduction's AWAC out")
    parser.add_argument(
        "--awac", metavar="MODEL_FILE", help="AWAC from this model file instead of the reproduction's task"
    )
    parser.add_argument("--workers", type=_positive, default=1, help="evaluation processes (default 1)")
    parser.add_argument("--settings", nargs="+", help="shield settings (default: online_agents.yml's)")
    parser.add_argument("--scenarios", nargs="+", help="a subset of the preset's scenarios (default: all)")
    parser.add_argument(
        "--flow",
        nargs="+",
        default=[],
        type=setting_file,
        metavar="SETTING=FILE",
        help="administrator file for a setting instead of the reproduction's flow task",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--check", action="store_true", help="read the recipes, print the plan, run nothing")
    args = parser.parse_args(argv)
    flow_files = dict(args.flow)
    if args.check:
        default = Storage.at(args.out)
        storage = (
            default if args.cache is None else Storage(str(Path(args.cache).resolve()), default.datasets)
        )
        print("\n".join(study_plan(args.preset, storage, args.algos)))
        return 0
    run_online_agents(
        args.out,
        args.preset,
        cache_dir=args.cache,
        algos=args.algos,
        include_awac=not args.no_awac,
        progress=not args.no_progress,
        awac_file=args.awac,
        workers=args.workers,
        settings=args.settings,
        flow_files=flow_files,
        scenarios=args.scenarios,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
