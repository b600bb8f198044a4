"""The sweep's stages as tasks with explicit dependencies, keyed by their full inputs.

Stages: ``dataset`` (the Minari dataset of the recipes) -> ``awac`` (one model per seed) -> ``flow`` (one
administrator per seed and setting) -> ``eval`` (one method in one scenario; ORCA and the straight line once
for all seeds) -> ``random`` (random switching at the rate its setting measured, which needs that
evaluation first).  A task's key hashes its whole configuration, the keys of the tasks it reads, the package
version and the *code version* of its stage (a digest of the source files the stage runs), so a changed
setting or changed code never reuses a stale entry.  Tasks carry only JSON parameters and keys; what they
produce lives in the storage directory (:class:`Storage`), which every worker of a cluster must share.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from functools import cache
from importlib import metadata
from importlib.util import find_spec
from pathlib import Path
from typing import Any

import crowdsim
from sb3_crowdswitch.recipes import load_recipe
from sb3_crowdswitch.sweep.config import Method, Preset
from sb3_crowdswitch.sweep.storage import Cache, read_json, write_json

#: source the stages run, by module (a package means its own files; subpackages are listed by name)
STAGE_CODE = {
    "dataset": ("crowdsim", "crowdsim.orca", "sb3_crowdswitch.datasets", "sb3_crowdswitch.dataset_files"),
    "awac": (
        "sb3_crowdswitch.awac",
        "sb3_crowdswitch.training",
        "sb3_crowdswitch.replay",
        "sb3_crowdswitch.dataset_files",
        "sb3_crowdswitch.extractors",
        "sb3_crowdswitch.model_files",
        "sb3_crowdswitch.model_view",
    ),
    "flow": ("sb3_crowdswitch.flows",),
    "eval": (
        "crowdsim",
        "crowdsim.orca",
        "sb3_crowdswitch.evaluation",
        "sb3_crowdswitch.shield",
        "sb3_crowdswitch.model_view",
        "sb3_crowdswitch.sweep.storage",
    ),
}
STAGE_CODE["random"] = STAGE_CODE["eval"]
#: what an evaluation of a rule setting runs on top of ``eval``'s code: its digest is one of those tasks'
#: parameters (not ``eval``'s code list, so that the other evaluations keep their keys)
STAGE_CODE["rule"] = (
    "sb3_crowdswitch.switch_settings",
    "sb3_crowdswitch.triggers",
    "sb3_crowdswitch.flows.data",
)


@cache
def code_version(stage: str) -> str:
    """A digest of the source files of ``stage`` (:data:`STAGE_CODE`)."""
    digest = hashlib.sha256()
    for module in STAGE_CODE[stage]:
        spec = find_spec(module)
        if spec is None or spec.origin is None:
            raise RuntimeError(f"stage {stage!r}: module {module} not found")
        origin = Path(spec.origin)
        files = sorted(origin.parent.glob("*.py")) if origin.name == "__init__.py" else [origin]
        for path in files:
            digest.update(f"{module}:{path.name}\n".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@cache
def package_version() -> str:
    try:
        return metadata.version("sb3-crowdswitch")
    except metadata.PackageNotFoundError:  # a source tree on the path, not installed
        return crowdsim.__version__


@dataclass(frozen=True)
class Storage:
    """Where the tasks read and write: ``cache`` (stage products) and ``datasets`` (Minari's folder).

    On a cluster both must be one shared directory (the same path on every node).
    """

    cache: str
    datasets: str | None = None

    @classmethod
    def at(cls, root: str | Path) -> Storage:
        """``root/cache``, and Minari's folder: ``$MINARI_DATASETS_PATH`` if set, else ``root/datasets``."""
        root = Path(root).resolve()
        datasets = os.environ.get("MINARI_DATASETS_PATH") or str(root / "datasets")
        return cls(str(root / "cache"), str(Path(datasets).resolve()))

    def open(self) -> Cache:
        """The cache, with Minari pointed at the datasets folder (``None``: Minari's own setting)."""
        if self.datasets is not None:  # read by minari (and our collect) at call time, in every worker
            os.environ["MINARI_DATASETS_PATH"] = self.datasets
        return Cache(self.cache)


@dataclass(frozen=True)
class Task:
    """One stage run: what it computes (``params``, JSON), which tasks it reads (``deps``), its key."""

    stage: str
    key: str
    label: str
    params: dict = field(compare=False)
    deps: tuple[str, ...] = ()

    @property
    def outputs(self) -> tuple[str, ...]:
        """The files (under the cache folder) whose presence means the task is done."""
        if self.stage == "awac":
            return (f"awac-{self.key}.safetensors", f"awac-{self.key}.json")
        if self.stage == "flow":
            return (f"flow-{self.params['setting']}-{self.key}.pt",)
        suffix = ".json" if self.stage == "dataset" else ".npz"
        return (f"{self.stage}-{self.key}{suffix}",)

    @property
    def threads(self) -> int:
        """Torch threads (and CPUs) the task uses."""
        return int(self.params.get("threads", 1))

    def done(self, storage: Storage) -> bool:
        return all((Path(storage.cache) / name).is_file() for name in self.outputs)


def _task(stage: str, label: str, params: dict, deps: tuple[str, ...] = ()) -> Task:
    key = Cache.key(stage, params, code_version(stage), package_version())
    return Task(stage, key, label, params, deps)


@dataclass
class Graph:
    """The sweep's tasks in a topological order, with look-ups by role."""

    preset: Preset
    settings: list[str]
    #: the rule settings evaluated (:func:`~sb3_crowdswitch.switch_settings.rule_settings`' entries)
    rules: dict[str, dict] = field(default_factory=dict)
    tasks: dict[str, Task] = field(default_factory=dict)
    awac: dict[int, str] = field(default_factory=dict)
    flows: dict[tuple[int, str], str] = field(default_factory=dict)
    #: (seed, scenario, method name) -> key; rule-based methods share one task for every seed
    evals: dict[tuple[int, str, str], str] = field(default_factory=dict)

    def add(self, task: Task) -> str:
        self.tasks.setdefault(task.key, task)
        return task.key

    @property
    def methods(self) -> list[Method]:
        """Every evaluated method, in the tables' order (fitted settings, then rules)."""
        return self.preset.methods([*self.settings, *self.rules])

    def flow_file(self, seed: int, setting: str) -> str:
        """The administrator file of ``seed`` and ``setting`` (under the cache folder)."""
        return self.tasks[self.flows[seed, setting]].outputs[0]


def flow_recipe(preset: Preset) -> tuple[dict, list[str], dict[str, dict]]:
    """The administrator recipe of the preset's training env, the settings the preset fits and the rule
    settings it evaluates."""
    from sb3_crowdswitch.switch_settings import rule_settings

    recipe = load_recipe("hyperparams/flow.yml")
    if preset.train_env not in recipe:
        raise ValueError(f"zoo/hyperparams/flow.yml has no entry for {preset.train_env!r}")
    entry = recipe[preset.train_env]
    settings = list(preset.flow_settings or entry["settings"])
    missing = set(settings) - set(entry["settings"])
    if missing:
        raise ValueError(
            f"preset {preset.name!r} names flow setting(s) {sorted(missing)} that flow.yml lacks"
        )
    known_rules = rule_settings(preset.train_env)
    chosen = list(known_rules if preset.rule_settings is None else preset.rule_settings)
    missing = set(chosen) - set(known_rules)
    if missing:
        raise ValueError(
            f"preset {preset.name!r} names rule setting(s) {sorted(missing)} that flow.yml's rules lack"
        )
    rules = {name: known_rules[name] for name in chosen}
    needs = {n: r["administrator"] for n, r in rules.items() if r["administrator"] not in ("none", *settings)}
    if needs:
        raise ValueError(f"preset {preset.name!r}: rule setting(s) {needs} need setting(s) it does not fit")
    unmatched = set(preset.random_switch_match) - set(settings) - set(rules)
    if unmatched:  # before any fit: a typo in the preset should not cost the flows' training time
        raise ValueError(
            f"random_switch_match names setting(s) {sorted(unmatched)} that zoo/hyperparams/flow.yml lacks"
            " or the preset does not fit"
        )
    return entry, settings, rules


def awac_recipe(preset: Preset) -> dict:
    from sb3_crowdswitch.training import algo_recipe  # torch: only where a graph is built

    return algo_recipe("awac", preset.train_env)


def build_graph(preset: Preset) -> Graph:
    """Every task of the sweep over ``preset.seeds``."""
    from sb3_crowdswitch.flows.administrator import FILE_VERSION as FLOW_FILE_VERSION
    from sb3_crowdswitch.flows.ensemble import FILE_VERSION as ENSEMBLE_FILE_VERSION
    from sb3_crowdswitch.model_files import FORMAT_VERSION as MODEL_FILE_VERSION
    from sb3_crowdswitch.switch_settings import fit_signature, fitted_setting_hparams

    entry, settings, rules = flow_recipe(preset)
    hyper = awac_recipe(preset)
    graph = Graph(preset, settings, rules)
    env_id = preset.train_env

    def dataset(spec: dict) -> str:
        spec = {**spec, **preset.dataset_overrides}
        return graph.add(_task("dataset", f"dataset {env_id}", {"env_id": env_id, "spec": spec}))

    awac_data, flow_data = dataset(hyper["dataset"]), dataset(entry["dataset"])
    steps = preset.n_timesteps or hyper["n_timesteps"]
    for seed in preset.seeds:
        params = {
            "env_id": env_id,
            "hyper": {**hyper, "dataset": {**hyper["dataset"], **preset.dataset_overrides}},
            "n_timesteps": steps,
            "seed": seed,
            "dataset": awac_data,
            "file_version": MODEL_FILE_VERSION,
            "threads": preset.train_threads,
        }
        graph.awac[seed] = graph.add(_task("awac", f"awac seed {seed}", params, (awac_data,)))
        fits: dict[str, str] = {}  # what a single flow's fit depends on -> the task that fits it
        for setting in settings:
            hparams = {**fitted_setting_hparams(setting, preset.flow_overrides, env_id), "seed": seed}
            versions = [FLOW_FILE_VERSION] + (
                [ENSEMBLE_FILE_VERSION] if hparams.get("members", 1) > 1 else []
            )
            params = {
                "setting": setting,
                "hparams": hparams,
                "dataset": flow_data,
                "dataset_spec": {**entry["dataset"], **preset.dataset_overrides},
                "env_id": env_id,
                "file_versions": versions,
                "threads": preset.train_threads,
            }
            label = f"flow {setting} seed {seed}"
            fit = fit_signature(hparams)
            if fit in fits:  # the same network fitted on the same data: only the decision options differ
                source = fits[fit]
                params.update(source=source, source_file=graph.tasks[source].outputs[0], threads=1)
                task = _task("flow", label + f" (the fit of {graph.tasks[source].params['setting']})", params,
                             (source,))  # fmt: skip
            else:
                task = _task("flow", label, params, (flow_data,))
                if fit is not None:
                    fits[fit] = task.key
            graph.flows[seed, setting] = graph.add(task)
    for scenario, options in preset.scenarios.items():
        _add_evaluations(graph, scenario, options)
    return graph


def _add_evaluations(graph: Graph, scenario: str, options: dict) -> None:
    preset = graph.preset
    base = {
        "scenario": scenario,
        "options": options,
        "n_cases": preset.n_cases,
        "batch_size": preset.batch_size,
        "threads": 1,
    }
    orca = preset.orca_options()
    shared = {
        "ORCA": graph.add(_task("eval", f"eval {scenario} ORCA", {**base, "method": "orca", "orca": orca})),
        "Linear": graph.add(_task("eval", f"eval {scenario} Linear", {**base, "method": "linear"})),
    }
    for seed in preset.seeds:
        model = graph.awac[seed]
        for method in graph.methods:
            if not method.per_seed:
                graph.evals[seed, scenario, method.name] = shared[method.name]
                continue
            label = f"eval {scenario} {method.name} seed {seed}"
            params = {**base, "method": method.kind, "setting": method.setting, "model": model}
            if method.kind == "learning":
                task = _task("eval", label, params, (model,))
            elif method.kind == "proposed" and method.setting in graph.rules:
                rule = graph.rules[method.setting]
                params.update(rule=rule, rule_code=code_version("rule"), orca=orca)
                deps: tuple[str, ...] = (model,)
                if rule["administrator"] != "none":
                    flow = graph.flows[seed, rule["administrator"]]
                    params.update(flow=flow, flow_file=graph.tasks[flow].outputs[0])
                    deps += (flow,)
                task = _task("eval", label, params, deps)
            elif method.kind == "proposed":
                flow = graph.flows[seed, method.setting]
                params.update(flow=flow, flow_file=graph.tasks[flow].outputs[0], orca=orca)
                task = _task("eval", label, params, (model, flow))
            else:
                proposed = graph.evals[seed, scenario, Method("proposed", method.setting).name]
                learning = graph.evals[seed, scenario, "learning"]
                params.update(
                    proposed=proposed, learning=learning, n_switch_seeds=preset.switch_seeds(scenario)
                )
                label = f"random {scenario} ({method.setting} rate) seed {seed}"
                task = _task("random", label, params, (model, proposed, learning))
            graph.evals[seed, scenario, method.name] = graph.add(task)


# --- running one task (in the driver, a local worker process or a Ray worker) ---------------------------


def run_task(task: Task, storage: Storage, progress: bool = False) -> dict[str, Any]:
    """Compute ``task`` into ``storage`` unless its outputs are there; returns a small report.

    Torch runs on the task's own thread count (``params["threads"]``, one by default), so that a task computes
    the same numbers whichever executor or machine runs it; numba's threads (the batched ORCA kernel) are
    capped at that count too, so that workers side by side do not oversubscribe the cores they were given.
    """
    if task.done(storage):
        return {"key": task.key, "label": task.label, "computed": False, "seconds": 0.0}
    import numba
    import torch

    torch.set_num_threads(task.threads)
    numba.set_num_threads(max(1, min(task.threads, numba.config.NUMBA_NUM_THREADS)))
    cache = storage.open()
    start = time.perf_counter()
    _RUNNERS[task.stage](task.params, task.key, cache, progress)
    return {"key": task.key, "label": task.label, "computed": True, "seconds": time.perf_counter() - start}


def _dataset(params: dict, key: str, cache: Cache, progress: bool) -> None:
    from sb3_crowdswitch.datasets import collect, default_dataset_id

    spec = params["spec"]
    n, behavior, seed = int(spec["n_episodes"]), spec.get("behavior", "default"), int(spec.get("seed", 2000))
    dataset_id = spec.get("dataset_id") or default_dataset_id(params["env_id"], behavior, n, seed)
    # overwrite: a dataset of this id left by other code (or a killed run) is not known to be this one
    collect(
        params["env_id"],
        n,
        behavior=behavior,
        seed=seed,
        dataset_id=dataset_id,
        overwrite=True,
        progress=progress,
    )
    write_json(cache.path("dataset", key, ".json"), {"dataset_id": dataset_id, "spec": spec})


def _awac(params: dict, key: str, cache: Cache, progress: bool) -> None:
    from sb3_crowdswitch.model_files import save_model
    from sb3_crowdswitch.training import train

    hyper = params["hyper"]
    model, report = train(
        params["env_id"],
        "awac",
        seed=params["seed"],
        n_timesteps=params["n_timesteps"],
        overrides=hyper,
        progress_bar=progress,
    )
    save_model(model, cache.path("awac", key, ".safetensors"))
    write_json(cache.path("awac", key, ".json"), report)  # last: its presence marks the task done


def _flow(params: dict, key: str, cache: Cache, progress: bool) -> None:
    from sb3_crowdswitch.dataset_files import open_dataset
    from sb3_crowdswitch.flows import make_administrator
    from sb3_crowdswitch.switch_settings import reuse_fit

    if "source" in params:  # another setting's fit, with this setting's decision options
        admin = reuse_fit(load_flow(cache, params["source_file"]), params["hparams"])
    else:
        dataset_id = read_json(cache.path("dataset", params["dataset"], ".json"))["dataset_id"]
        dataset = open_dataset(dataset_id)[0]
        admin = make_administrator(**params["hparams"]).fit(dataset, progress_bar=progress)
    path = cache.path(f"flow-{params['setting']}", key, ".pt")
    tmp = path.with_name(path.name + ".tmp.pt")
    admin.save(tmp)
    tmp.replace(path)


def load_model(cache: Cache, key: str):
    from sb3_crowdswitch.model_files import load_model as load

    return load(cache.path("awac", key, ".safetensors"), device="cpu")


def load_flow(cache: Cache, file_name: str):
    from sb3_crowdswitch.flows import load_administrator

    return load_administrator(Path(cache.root) / file_name)


def _policy(params: dict, cache: Cache):
    from crowdsim import LinearPolicy, ORCAPolicy
    from sb3_crowdswitch.model_view import SpaceFitted
    from sb3_crowdswitch.shield import SwitchingPolicy

    kind = params["method"]
    if kind == "orca":
        return ORCAPolicy(**params["orca"])
    if kind == "linear":
        return LinearPolicy()
    model = load_model(cache, params["model"])
    if kind == "learning":
        return SpaceFitted(model)
    if "rule" in params:  # a rule setting: triggers, on a fitted administrator or none
        from sb3_crowdswitch.switch_settings import rule_shield

        flow = load_flow(cache, params["flow_file"]) if "flow_file" in params else None
        administrator, triggers = rule_shield(params["rule"], flow, params["setting"])
        return SwitchingPolicy(model, administrator, fallback=ORCAPolicy(**params["orca"]), triggers=triggers)
    return SwitchingPolicy(
        model, load_flow(cache, params["flow_file"]), fallback=ORCAPolicy(**params["orca"])
    )


def _eval(params: dict, key: str, cache: Cache, progress: bool) -> None:
    from crowdsim.rollout import case_seeds
    from sb3_crowdswitch.evaluation import run_method

    policy = _policy(params, cache)
    seeds = case_seeds(params["n_cases"])
    cache.episodes(
        "eval",
        key,
        lambda: run_method(policy, seeds, params["options"], params["batch_size"], progress=progress),
    )


def _random(params: dict, key: str, cache: Cache, progress: bool) -> None:
    from crowdsim.rollout import case_seeds
    from sb3_crowdswitch.evaluation import metrics, random_switching
    from sb3_crowdswitch.model_view import SpaceFitted

    model = load_model(cache, params["model"])
    _, proposed = cache.stored("eval", params["proposed"], _missing("eval", params["proposed"]))
    _, learning = cache.stored("eval", params["learning"], _missing("eval", params["learning"]))
    rate = metrics(proposed)["switching_rate"]

    def compute():
        summary, changes, first = random_switching(
            SpaceFitted(model),
            rate,
            params["n_switch_seeds"],
            case_seeds(params["n_cases"]),
            params["options"],
            learning,
            params["batch_size"],
        )
        return {"summary": summary, "changes": changes}, first

    cache.stored("random", key, compute)


def _missing(stage: str, key: str):
    def fail():
        raise RuntimeError(f"{stage} entry {key} is missing: its task must run first")

    return fail


_RUNNERS = {"dataset": _dataset, "awac": _awac, "flow": _flow, "eval": _eval, "random": _random}
