"""``crowdswitch reproduce``: the paper's simulation study (Section V), stage by stage.

Stages: collect the 200-episode square-crossing dataset -> train AWAC -> fit the flow administrators
(every setting of ``zoo/hyperparams/flow.yml``: the paper's and ours) -> evaluate every method over the test
cases of every scenario (ORCA, straight line, learning-only, the proposed method in each setting, random
switching at the measured rate of each setting the preset's ``random_switch_match`` names) -> figures.
Every stage's product is cached under ``DIR/cache`` by a hash of its inputs, so a rerun skips what is done;
each stage prints its wall time. Cache files load without unpickling: the model as a
:mod:`~sb3_crowdswitch.model_files` file, episodes with their JSON summary as one checksummed ``.npz`` (read
with ``allow_pickle=False``); a damaged entry is refused by name (delete it to recompute).  All numbers come from the preset in
``zoo/experiments/reproduce.yml`` and the recipes in ``zoo/hyperparams``.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import time
import zipfile
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

import crowdsim
from crowdsim import LinearPolicy, ORCAPolicy
from crowdsim.rollout import Episode, case_seeds
from sb3_crowdswitch import plots
from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.evaluation import metrics, outcome_changes, random_switching, run_method
from sb3_crowdswitch.flows import FlowAdministrator, FlowEnsemble, load_administrator, make_administrator
from sb3_crowdswitch.flows.administrator import FILE_VERSION as FLOW_FILE_VERSION
from sb3_crowdswitch.flows.ensemble import FILE_VERSION as ENSEMBLE_FILE_VERSION
from sb3_crowdswitch.model_files import FORMAT_VERSION as MODEL_FILE_VERSION
from sb3_crowdswitch.model_files import content_digest, load_model, save_model
from sb3_crowdswitch.observations import SpaceFitted
from sb3_crowdswitch.recipes import load_recipe
from sb3_crowdswitch.recipes import preset as load_preset
from sb3_crowdswitch.shield import SwitchingPolicy
from sb3_crowdswitch.training import algo_recipe, recipe_dataset, train

TABLE_COLUMNS = (
    "success",
    "collision",
    "timeout",
    "nav_time_mean",
    "nav_time_std",
    "switching_rate",
    "path_length",
)
EXTRA_COLUMNS = ("min_dist", "personal_space_share", "jerk")


class Cache:
    """Files keyed by a hash of the inputs that produced them."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)

    @staticmethod
    def key(*parts: Any) -> str:
        text = json.dumps(parts, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def path(self, stage: str, key: str, suffix: str) -> Path:
        return self.root / f"{stage}-{key}{suffix}"

    def stored(
        self, stage: str, key: str, compute: Callable[[], tuple[Any, list[Episode]]]
    ) -> tuple[Any, list]:
        """``compute()``'s (JSON document, episodes), or the cached pair in ``<stage>-<key>.npz``."""
        path = self.path(stage, key, ".npz")
        if not path.is_file():
            document, episodes = compute()
            save_entry(path, document, episodes)
        return load_entry(path)

    def episodes(self, stage: str, key: str, compute: Callable[[], list[Episode]]) -> list[Episode]:
        """``compute()``'s episodes, or the cached ones."""
        return self.stored(stage, key, lambda: ({}, compute()))[1]


#: Episode fields stored per episode as arrays (the rest are scalars, extras and observations dicts)
EPISODE_ARRAYS = (
    "robot",
    "humans",
    "robot_goal",
    "human_goals",
    "radii",
    "rewards",
    "separations",
    "obstacles",
)


def save_entry(path: Path, document: Any, episodes: list[Episode]) -> None:
    """A JSON document and episodes as one ``.npz`` of plain arrays (no object arrays, so no pickle), with a
    checksum of its content."""
    arrays: dict[str, np.ndarray] = {}
    index = []
    for i, episode in enumerate(episodes):
        for name in EPISODE_ARRAYS:
            arrays[f"{i}/{name}"] = np.asarray(getattr(episode, name))
        if episode.actions is not None:
            arrays[f"{i}/actions"] = np.asarray(episode.actions)
        for group in ("extras", "observations"):
            for name, value in (getattr(episode, group) or {}).items():
                arrays[f"{i}/{group}/{name}"] = np.asarray(value)
        index.append(
            {
                "case_seed": int(episode.case_seed),
                "outcome": str(episode.outcome),
                "time": float(episode.time),
                "dt": float(episode.dt),
                "extras": sorted(episode.extras),
                "observations": None if episode.observations is None else sorted(episode.observations),
                "actions": episode.actions is not None,
            }
        )
    text = json.dumps({"document": _plain(document), "episodes": index})
    arrays["entry"] = np.array(text)
    arrays["sha256"] = np.array(content_digest(text, arrays))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)  # atomic: an interrupted run never leaves a half-written cache entry


def load_entry(path: Path) -> tuple[Any, list[Episode]]:
    """What :func:`save_entry` wrote; a damaged or foreign file is a ValueError naming it."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        checksum = str(arrays.pop("sha256"))
        text = str(arrays["entry"])
        if content_digest(text, arrays) != checksum:
            raise ValueError("its checksum does not match its content")
        entry = json.loads(text)
        episodes = []
        for i, meta in enumerate(entry["episodes"]):
            observations = meta["observations"]
            episodes.append(
                Episode(
                    case_seed=int(meta["case_seed"]),
                    outcome=str(meta["outcome"]),
                    time=float(meta["time"]),
                    dt=float(meta["dt"]),
                    **{name: arrays[f"{i}/{name}"] for name in EPISODE_ARRAYS},
                    extras={name: arrays[f"{i}/extras/{name}"] for name in meta["extras"]},
                    actions=arrays[f"{i}/actions"] if meta["actions"] else None,
                    observations=None
                    if observations is None
                    else {name: arrays[f"{i}/observations/{name}"] for name in observations},
                )
            )
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, EOFError) as error:
        raise ValueError(
            f"cache file {str(path)!r} is damaged or foreign ({error}); delete it to recompute"
        ) from None
    return entry["document"], episodes


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"cache file {str(path)!r} is damaged ({error}); delete it to recompute") from None


def _plain(value: Any) -> Any:
    """JSON-ready copy: numpy scalars as Python numbers, NaN kept (``json`` writes it as ``NaN``)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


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


def trained_model(settings: dict, cache: Cache, progress: bool) -> tuple[AWAC, str, dict]:
    env_id = settings["train_env"]
    hyper = algo_recipe("awac", env_id)
    steps = settings["n_timesteps"] or hyper["n_timesteps"]
    key = Cache.key("awac", hyper, steps, settings["train_seed"], crowdsim.__version__, MODEL_FILE_VERSION)
    path = cache.path("awac", key, ".safetensors")
    report_path = cache.path("awac", key, ".json")
    if path.is_file() and report_path.is_file():
        return load_model(path), key, _read_json(report_path)
    model, report = train(
        env_id, "awac", seed=settings["train_seed"], n_timesteps=steps, progress_bar=progress
    )
    save_model(model, path)
    report_path.write_text(json.dumps(_jsonable(report)))
    return model, key, report


def _fit_flows(
    settings: dict, cache: Cache, progress: bool
) -> dict[str, tuple[FlowAdministrator | FlowEnsemble, str]]:
    env_id = settings["train_env"]
    recipe = load_recipe("hyperparams/flow.yml")
    if env_id not in recipe:
        raise ValueError(f"zoo/hyperparams/flow.yml has no entry for {env_id!r}")
    entry = recipe[env_id]
    unmatched = set(settings["random_switch_match"]) - set(entry["settings"])
    if unmatched:  # before any fit: a typo in the preset should not cost the flows' training time
        raise ValueError(
            f"random_switch_match names setting(s) {sorted(unmatched)} that zoo/hyperparams/flow.yml lacks"
        )
    dataset = recipe_dataset(env_id, entry["dataset"])
    flows = {}
    for name, setting in entry["settings"].items():
        hparams = {**entry.get("network", {}), **settings.get("flow_overrides", {}), **setting}
        versions = (FLOW_FILE_VERSION,) + ((ENSEMBLE_FILE_VERSION,) if hparams.get("members", 1) > 1 else ())
        key = Cache.key("flow", hparams, dataset.spec.dataset_id, crowdsim.__version__, *versions)
        path = cache.path(f"flow-{name}", key, ".pt")
        if path.is_file():
            admin = load_administrator(path)
        else:
            admin = make_administrator(**hparams).fit(dataset, progress_bar=progress)
            admin.save(path)
        flows[name] = (admin, key)
        print(f"  flow {name}: threshold {admin.threshold:.3f}", flush=True)
    return flows


def _evaluate_scenario(
    scenario, options, settings, model, model_key, flows, cache, progress
) -> tuple[dict, dict, dict]:
    seeds = case_seeds(settings["n_cases"])
    batch = settings["batch_size"]
    methods: dict[str, tuple[Any, str]] = {
        "ORCA": (ORCAPolicy(), "orca"),
        "Linear": (LinearPolicy(), "linear"),
        "learning": (SpaceFitted(model), model_key),
    }
    for name, (admin, key) in flows.items():
        methods[f"proposed ({name})"] = (SwitchingPolicy(model, admin), f"{model_key}+{key}")
    results, episodes = {}, {}
    for name, (policy, key) in methods.items():
        start = time.perf_counter()
        runs = cache.episodes(
            "eval",
            Cache.key(scenario, options, settings["n_cases"], name, key),
            lambda policy=policy: run_method(policy, seeds, options, batch, progress=progress),
        )
        results[name], episodes[name] = metrics(runs), runs
        _report(scenario, name, results[name], time.perf_counter() - start)
    changes = {
        name: outcome_changes(episodes["learning"], episodes[name])
        for name in episodes
        if name.startswith("proposed")
    }
    n_seeds = settings["random_switch_seeds"].get(scenario, settings["random_switch_seeds"]["default"])
    for setting in settings["random_switch_match"]:
        # the paper's control: switch at random, as often as the proposed method did in this scenario
        rate = results[f"proposed ({setting})"]["switching_rate"]
        name = f"random switching ({setting} rate)"
        start = time.perf_counter()
        document, first = cache.stored(
            "random",
            Cache.key(scenario, options, settings["n_cases"], model_key, rate, n_seeds),
            lambda rate=rate: _random_switching_entry(
                random_switching(
                    SpaceFitted(model), rate, n_seeds, seeds, options, episodes["learning"], batch
                )
            ),
        )
        summary, mean_changes = document["summary"], document["changes"]
        results[name], episodes[name], changes[name] = summary, first, mean_changes
        _report(scenario, f"random x{n_seeds} ({setting} rate)", summary, time.perf_counter() - start)
    return results, changes, episodes


def _random_switching_entry(result: tuple[dict, dict, list[Episode]]) -> tuple[dict, list[Episode]]:
    summary, mean_changes, first = result
    return {"summary": summary, "changes": mean_changes}, first


def _worker_count(requested, n_jobs: int) -> int:
    if requested == "auto":
        requested = os.cpu_count() or 1
    if not isinstance(requested, int) or requested < 1:
        raise ValueError(f"workers must be a positive integer or 'auto', got {requested!r}")
    return max(1, min(requested, n_jobs))


def _evaluate_in_worker(scenario, options, settings, model_file, model_key, flow_files, cache_root):
    """One scenario's evaluation in a worker process (models reloaded from the stage cache)."""
    import torch

    torch.set_num_threads(1)
    model = load_model(model_file)
    flows = {name: (load_administrator(path), key) for name, (path, key) in flow_files.items()}
    return _evaluate_scenario(
        scenario, options, settings, model, model_key, flows, Cache(Path(cache_root)), False
    )


def _report(scenario: str, method: str, m: dict, seconds: float) -> None:
    rate = (
        "" if math.isnan(m.get("switching_rate", float("nan"))) else f"  fallback {m['switching_rate']:.3f}"
    )
    print(
        f"  {scenario:>22s} {method:<22s} success {m['success']:.3f}  nav time "
        f"{m['nav_time_mean']:.2f} +- {m['nav_time_std']:.2f} s{rate}  ({seconds:.1f} s)",
        flush=True,
    )


def _figures(out: Path, settings: dict, episodes: dict, flows: dict) -> list[str]:
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    n = settings["trajectory_examples"]
    written = [
        plots.scenario_examples(
            {s: e["ORCA"][0] for s, e in episodes.items()}, figures / "fig5_scenarios.png"
        )
    ]
    for scenario, per_method in episodes.items():
        written.append(
            plots.trajectories(per_method, figures / f"fig6_trajectories_{scenario}.png", n, scenario)
        )
    main = "circle_crossing" if "circle_crossing" in episodes else next(iter(episodes))
    for setting in flows:
        method = f"proposed ({setting})"
        runs = episodes[main][method]
        example = next((e for e in runs if e.success and e.extras["active"].any()), runs[0])
        title = f"{main}, {method}: case {example.case_seed - 1000}"
        written.append(plots.switching_points(example, figures / f"fig7_switching_{setting}.png", title))
        written.append(
            plots.switching_heatmap(
                runs, figures / f"fig8_heatmap_{setting}.png", f"{main}, {method}: fallback share"
            )
        )
        scores = {s: np.concatenate([e.extras["score"] for e in eps[method]]) for s, eps in episodes.items()}
        admin = flows[setting][0]
        lines = {"threshold": admin.threshold}
        if admin.exit_threshold != admin.threshold and np.isfinite(admin.exit_threshold):
            lines["exit threshold"] = admin.exit_threshold
        written.append(
            plots.score_histograms(
                scores, lines, figures / f"scores_{setting}.png", f"administrator scores ({setting})"
            )
        )
    return [str(p.relative_to(out)) for p in written]


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def render_tables(results: dict, changes: dict, settings: dict, meta: dict) -> str:
    """Markdown: Tables I-III with the paper's numbers beside ours, then the other scenarios."""
    n = settings["n_cases"]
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
    paper = settings["paper_results"]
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
        for method, c in settings["paper_outcome_changes"].get(scenario, {}).items():
            row = " | ".join(str(c[k]) for k in ("S-S", "S-F", "F-S", "F-F"))
            lines.append(f"| {scenario} | {method} *(paper)* | {row} |")
    lines += ["", "## Stage timings (s)", ""]
    lines += [f"- {stage}: {seconds:.1f}" for stage, seconds in meta["timings_s"].items()]
    return "\n".join(lines) + "\n"


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float | np.floating):
        value = float(value)
        return None if math.isnan(value) or math.isinf(value) else value
    if isinstance(value, np.integer):
        return int(value)
    return value


def run(out: str | Path, preset: str = "paper", progress: bool = True) -> dict:
    """Run the reproduction with a preset of ``zoo/experiments/reproduce.yml``; returns ``results.json``'s dict."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # a self-contained run: its datasets live next to its results unless the user chose a Minari folder
    os.environ.setdefault("MINARI_DATASETS_PATH", str((out / "datasets").resolve()))
    settings = load_preset(preset)
    cache = Cache(out / "cache")
    stages = Stages()
    print(
        f"[reproduce] preset {preset!r}: {settings['n_cases']} cases x {len(settings['scenarios'])} scenarios"
    )
    awac_recipe = algo_recipe("awac", settings["train_env"])
    dataset = stages.run(
        "dataset", lambda: recipe_dataset(settings["train_env"], awac_recipe["dataset"], progress)
    )
    model, model_key, train_report = stages.run("train", lambda: trained_model(settings, cache, progress))
    flows = stages.run("flow", lambda: _fit_flows(settings, cache, progress))

    results: dict[str, dict] = {}
    changes: dict[str, dict] = {}
    episodes: dict[str, dict[str, list[Episode]]] = {}

    def evaluate_all():
        jobs = list(settings["scenario_options"].items())
        workers = _worker_count(settings.get("workers", "auto"), len(jobs))
        if workers == 1:
            outputs = [
                _evaluate_scenario(scenario, options, settings, model, model_key, flows, cache, progress)
                for scenario, options in jobs
            ]
        else:
            # one process per scenario at a time: the simulator and numpy are single-threaded
            flow_files = {
                name: (str(cache.path(f"flow-{name}", key, ".pt")), key) for name, (_, key) in flows.items()
            }
            model_file = str(cache.path("awac", model_key, ".safetensors"))
            context = multiprocessing.get_context("spawn")  # no fork after torch has started its threads
            with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
                futures = [
                    pool.submit(
                        _evaluate_in_worker,
                        scenario,
                        options,
                        settings,
                        model_file,
                        model_key,
                        flow_files,
                        cache.root,
                    )
                    for scenario, options in jobs
                ]
                outputs = [future.result() for future in futures]
        for (scenario, _), (res, chg, eps) in zip(jobs, outputs, strict=True):
            results[scenario], changes[scenario], episodes[scenario] = res, chg, eps

    stages.run("evaluate", evaluate_all)
    figures = stages.run("figures", lambda: _figures(out, settings, episodes, flows))
    meta = {
        "preset": preset,
        "n_cases": settings["n_cases"],
        "case_seeds": f"1000..{999 + settings['n_cases']}",
        "dataset_id": dataset.spec.dataset_id,
        "training": {k: v for k, v in train_report.items() if k != "hyperparams"},
        "administrators": {
            name: {
                "threshold": admin.threshold,
                "exit_threshold": admin.exit_threshold,
                **admin.get_hparams(),
            }
            for name, (admin, _) in flows.items()
        },
        "figures": figures,
        "timings_s": stages.timings,
        "version": crowdsim.__version__,
    }
    document = {**results, "outcome_changes": changes, "meta": meta}
    (out / "results.json").write_text(json.dumps(_jsonable(document), indent=2))
    (out / "tables.md").write_text(render_tables(results, changes, settings, meta))
    total = sum(stages.timings.values())
    print(
        f"[reproduce] total {total:.1f} s; wrote {out / 'results.json'}, {out / 'tables.md'}, {out / 'figures'}/"
    )
    return document
