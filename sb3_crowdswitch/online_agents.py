"""The shielded-agents study: does the switching shield help agents we did not train ourselves?

``python -m sb3_crowdswitch.online_agents --out DIR [--preset quick|paper]`` (and, later, the reproduction's
optional ``--with-online-agents`` stage, through :func:`run_online_agents`):

1. train PPO, SAC and TQC online from ``zoo/hyperparams/{ppo,sac,tqc}.yml`` through rl_zoo3 itself
   (``python -m sb3_crowdswitch.zoo train``), one run at a time on one thread, keeping each run's monitor
   files and TensorBoard events; take the reproduction's AWAC (its cache entry, or trained from its recipe);
2. fit each named administrator setting of ``zoo/hyperparams/flow.yml`` once, on the square-crossing dataset;
3. evaluate every agent raw and behind the shield in every setting, on the preset's test cases of every
   scenario: success, collision, timeout, navigation time, switching rate;
4. write ``DIR/online_agents.json``, ``DIR/online_agents.md`` (the table and the shield check: success never
   lower by more than :data:`TOLERANCE`, higher in circle crossing) and two figures under ``DIR/figures/``:
   success raw vs shielded, and the training curves (episode reward and success against env steps).

Every product is cached under the cache folder (``DIR/cache`` by default, the reproduction's) by a hash of its
inputs with :class:`sb3_crowdswitch.reproduce.Cache`; models are stored as files that load without
unpickling (:mod:`~sb3_crowdswitch.online_models`, :mod:`~sb3_crowdswitch.model_files`).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

import crowdsim
from crowdsim.rollout import case_seeds
from sb3_crowdswitch.evaluation import metrics, run_method
from sb3_crowdswitch.flows import load_administrator, make_administrator
from sb3_crowdswitch.flows.administrator import FILE_VERSION as FLOW_FILE_VERSION
from sb3_crowdswitch.flows.ensemble import FILE_VERSION as ENSEMBLE_FILE_VERSION
from sb3_crowdswitch.model_view import SpaceFitted
from sb3_crowdswitch.online_models import FORMAT_VERSION, load_online_model
from sb3_crowdswitch.recipes import load_recipe, zoo_dir
from sb3_crowdswitch.recipes import preset as reproduction_preset
from sb3_crowdswitch.reproduce import Cache, Stages, trained_model
from sb3_crowdswitch.shield import SwitchingPolicy
from sb3_crowdswitch.training import recipe_dataset

ONLINE_ALGOS = ("ppo", "sac", "tqc")
STUDY_RECIPE = "experiments/online_agents.yml"
#: the shield may lower an agent's success by at most this much (a share: 0.005 = 0.5 points) in any scenario
TOLERANCE = 0.005
CHECK_SCENARIO = "circle_crossing"  # where the shield must raise success
COLUMNS = ("success", "collision", "timeout", "nav_time_mean", "nav_time_std", "switching_rate")
MONITOR_WINDOW = 100  # episodes in the training curves' moving average


class Agent(NamedTuple):
    """A trained agent of the study and what its training reported."""

    model: Any
    key: str
    report: dict


def study_preset(name: str) -> dict:
    """The reproduction preset ``name`` with the study's own entries (``zoo/experiments/online_agents.yml``)."""
    settings = reproduction_preset(name)
    presets = load_recipe(STUDY_RECIPE).get("presets", {})
    if name not in presets:
        raise ValueError(f"{STUDY_RECIPE} has no preset {name!r}; known: {sorted(presets)}")
    study = dict(presets[name])
    unknown = sorted(set(study["algos"]) - set(ONLINE_ALGOS))
    if unknown:
        raise ValueError(
            f"{STUDY_RECIPE} preset {name!r}: unknown algorithm(s) {unknown}; known: {ONLINE_ALGOS}"
        )
    settings["online"] = study
    return settings


# ------------------------------------------------------------------------------------------ training
def monitor_trace(run_dir: Path) -> dict[str, list[float]]:
    """The run's episodes from its SB3 monitor files, in wall-clock order: env steps at the end of each
    episode (all envs together), reward, length, success."""
    rows = []
    for path in sorted(run_dir.glob("*.monitor.csv")):
        with path.open() as handle:
            handle.readline()  # SB3's JSON header line
            for row in csv.DictReader(handle):
                rows.append((float(row["t"]), float(row["r"]), int(row["l"]), row.get("is_success", "")))
    rows.sort()
    steps = np.cumsum([row[2] for row in rows]).tolist()
    success = [float(row[3] in ("True", "1", "1.0")) for row in rows]
    return {
        "steps": steps,
        "reward": [row[1] for row in rows],
        "length": [row[2] for row in rows],
        "success": success,
    }


def train_online_agent(
    algo: str, env_id: str, seed: int, n_timesteps: int | None, cache: Cache, progress: bool
) -> Agent:
    """
    ``algo`` trained from its recipe through rl_zoo3 (``sb3_crowdswitch.zoo train``), or the cached run.

    The run folder (``<cache>/online-<algo>-<key>/``) keeps rl_zoo3's layout, the monitor files and the
    TensorBoard events; ``report.json`` beside it holds the wall time and the monitor trace.
    """
    from sb3_crowdswitch import zoo  # rl_zoo3 is the optional [zoo] extra: import it only to train

    if algo not in ONLINE_ALGOS:
        raise ValueError(f"unknown online algorithm {algo!r}; known: {ONLINE_ALGOS}")
    recipe_path = zoo_dir() / "hyperparams" / f"{algo}.yml"
    recipe = load_recipe(f"hyperparams/{algo}.yml")
    if env_id not in recipe:
        raise ValueError(f"{recipe_path} has no entry for {env_id!r}")
    hyper = recipe[env_id]
    steps = int(n_timesteps or hyper["n_timesteps"])
    key = Cache.key("online", algo, hyper, steps, seed, crowdsim.__version__, FORMAT_VERSION)
    root = cache.root / f"online-{algo}-{key}"
    model_path, report_path = root / "model.safetensors", root / "report.json"
    if model_path.is_file() and report_path.is_file():
        return Agent(load_online_model(model_path), key, json.loads(report_path.read_text()))
    shutil.rmtree(root, ignore_errors=True)  # an interrupted run: start it again from scratch
    args = ["train", "--algo", algo, "--env", env_id, "-conf", str(recipe_path), "-f", str(root / "logs")]
    args += ["--seed", str(seed), "-n", str(steps), "--num-threads", "1", "--eval-freq", "-1"]
    args += ["-tb", str(root / "tensorboard"), "--verbose", "0"] + (["--progress"] if progress else [])
    threads = torch.get_num_threads()
    start = time.perf_counter()
    try:
        zoo.main(args)
    finally:
        torch.set_num_threads(threads)
    wall = time.perf_counter() - start
    run_dir = next((root / "logs" / algo).glob("*_1"))
    saved = next(run_dir.glob("*.safetensors"))
    shutil.copyfile(saved, model_path)
    trace = monitor_trace(run_dir)
    last = trace["success"][-MONITOR_WINDOW:]
    report = {
        "algo": algo,
        "env_id": env_id,
        "seed": seed,
        "n_timesteps": steps,
        "wall_s": wall,
        "threads": 1,
        "episodes": len(trace["success"]),
        "final_training_success": float(np.mean(last)) if last else float("nan"),
        "run_dir": str(run_dir),
        "trace": trace,
    }
    report_path.write_text(json.dumps(report))
    return Agent(load_online_model(model_path), key, report)


# --------------------------------------------------------------------------------------- administrators
def fitted_administrators(settings: dict, names: Sequence[str], cache: Cache, progress: bool) -> dict:
    """Each named setting of ``zoo/hyperparams/flow.yml`` fitted once on the square-crossing dataset (the
    reproduction's cache entry when it has one): name -> (administrator, key)."""
    env_id = settings["train_env"]
    entry = load_recipe("hyperparams/flow.yml").get(env_id)
    if entry is None:
        raise ValueError(f"zoo/hyperparams/flow.yml has no entry for {env_id!r}")
    unknown = sorted(set(names) - set(entry["settings"]))
    if unknown:
        raise ValueError(f"shield setting(s) {unknown} are not in zoo/hyperparams/flow.yml")
    dataset = recipe_dataset(env_id, entry["dataset"])
    flows = {}
    for name in names:
        hparams = {
            **entry.get("network", {}),
            **settings.get("flow_overrides", {}),
            **entry["settings"][name],
        }
        # the reproduction's cache key, so that one fit serves both
        versions = (FLOW_FILE_VERSION,) + ((ENSEMBLE_FILE_VERSION,) if hparams.get("members", 1) > 1 else ())
        key = Cache.key("flow", hparams, dataset.spec.dataset_id, crowdsim.__version__, *versions)
        path = cache.path(f"flow-{name}", key, ".pt")
        if path.is_file():
            admin = load_administrator(path)
        else:
            admin = make_administrator(**hparams).fit(dataset, progress_bar=progress)
            admin.save(path)
        flows[name] = (admin, key)
    return flows


# ------------------------------------------------------------------------------------------- evaluation
def evaluate(settings: dict, agents: dict[str, Agent], flows: dict, cache: Cache, progress: bool) -> dict:
    """scenario -> agent -> method (``raw`` or ``shield (<setting>)``) -> metrics."""
    seeds = case_seeds(settings["n_cases"])
    results: dict[str, dict[str, dict[str, dict]]] = {}
    for scenario, options in settings["scenario_options"].items():
        results[scenario] = {}
        for name, agent in agents.items():
            methods = {"raw": (SpaceFitted(agent.model), agent.key)}
            for setting, (admin, flow_key) in flows.items():
                methods[f"shield ({setting})"] = (
                    SwitchingPolicy(agent.model, admin),
                    f"{agent.key}+{flow_key}",
                )
            rows = {}
            for method, (policy, key) in methods.items():
                start = time.perf_counter()
                episodes = cache.episodes(
                    "online-eval",
                    Cache.key(scenario, options, settings["n_cases"], name, method, key),
                    lambda policy=policy, options=options: run_method(
                        policy, seeds, options, settings["batch_size"], progress=progress
                    ),
                )
                rows[method] = metrics(episodes)
                m = rows[method]
                print(
                    f"  {scenario:>22} {name:>4} {method:<24} success {m['success']:.3f} "
                    f"collision {m['collision']:.3f} switching {m['switching_rate']:.3f} "
                    f"({time.perf_counter() - start:.1f} s)",
                    flush=True,
                )
            results[scenario][name] = rows
    return results


def shield_check(results: dict, tolerance: float = TOLERANCE) -> dict:
    """Per agent and setting: the lowest success change over the scenarios, its scenario, the change in
    circle crossing, and whether both requirements hold (never lower by more than ``tolerance``, higher in
    circle crossing)."""
    check: dict[str, dict[str, dict]] = {}
    first = next(iter(results.values()))
    for agent, methods in first.items():
        check[agent] = {}
        for method in methods:
            if method == "raw":
                continue
            deltas = {
                scenario: rows[agent][method]["success"] - rows[agent]["raw"]["success"]
                for scenario, rows in results.items()
            }
            worst = min(deltas, key=deltas.get)
            circle = deltas.get(CHECK_SCENARIO, float("nan"))
            check[agent][method] = {
                "deltas": deltas,
                "worst_scenario": worst,
                "worst_delta": deltas[worst],
                "circle_delta": circle,
                "never_lower": deltas[worst] >= -tolerance - 1e-12,
                "raises_circle": bool(circle > 0),
            }
    return check


# ---------------------------------------------------------------------------------------- tables, figures
def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.3f}"
    return str(value)


def render_tables(results: dict, check: dict, reports: dict, meta: dict) -> str:
    """The study's Markdown: training budgets, one table per scenario, and the shield check."""
    lines = [
        f"{meta['n_cases']} test cases per scenario (seeds {meta['case_seeds']}); preset `{meta['preset']}`. "
        "Each agent raw and behind the shield (ORCA fallback) in each administrator setting; "
        "Δ success is against the same agent raw.",
        "",
        "### Training runs",
        "",
        "| agent | env steps | wall time (s) | training episodes | training success (last 100 episodes) |",
        "|---|---|---|---|---|",
    ]
    for name, report in reports.items():
        lines.append(
            f"| {name} | {report.get('n_timesteps', '-')} | {_fmt(float(report.get('wall_s', float('nan'))))} | "
            f"{report.get('episodes', '-')} | {_fmt(float(report.get('final_training_success', float('nan'))))} |"
        )
    for scenario, agents in results.items():
        lines += ["", f"### {scenario}", "", "| agent | method | Δ success | " + " | ".join(COLUMNS) + " |"]
        lines.append("|---|---|---|" + "---|" * len(COLUMNS))
        for agent, methods in agents.items():
            raw = methods["raw"]["success"]
            for method, m in methods.items():
                delta = "" if method == "raw" else f"{m['success'] - raw:+.3f}"
                cells = " | ".join(_fmt(float(m[c])) for c in COLUMNS)
                lines.append(f"| {agent} | {method} | {delta} | {cells} |")
    lines += [
        "",
        "### Shield check",
        "",
        f"Requirement: success never lower by more than {100 * TOLERANCE:.1f} points in any scenario, and "
        f"higher in {CHECK_SCENARIO}.",
        "",
        "| agent | method | worst Δ success (scenario) | Δ success in circle crossing | never lower | raises circle |",
        "|---|---|---|---|---|---|",
    ]
    for agent, methods in check.items():
        for method, c in methods.items():
            lines.append(
                f"| {agent} | {method} | {c['worst_delta']:+.3f} ({c['worst_scenario']}) | "
                f"{c['circle_delta']:+.3f} | {'yes' if c['never_lower'] else 'no'} | "
                f"{'yes' if c['raises_circle'] else 'no'} |"
            )
    return "\n".join(lines) + "\n"


def figure_success(results: dict, path: Path) -> Path:
    """Success of every agent raw and shielded, one panel per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(results)
    agents = list(results[scenarios[0]])
    methods = list(results[scenarios[0]][agents[0]])
    fig, axes = plt.subplots(
        1, len(scenarios), figsize=(3.2 * len(scenarios), 3.4), sharey=True, squeeze=False
    )
    width = 0.8 / len(methods)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        for j, method in enumerate(methods):
            values = [results[scenario][a][method]["success"] for a in agents]
            ax.bar(np.arange(len(agents)) + (j - (len(methods) - 1) / 2) * width, values, width, label=method)
        ax.set_xticks(np.arange(len(agents)), agents)
        ax.set_title(scenario.replace("_", " "), fontsize=9)
        ax.set_ylim(0, 1.02)
    axes[0][0].set_ylabel("success")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _moving_average(values: Sequence[float], window: int) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    if len(values) == 0:
        return values
    kernel = np.ones(min(window, len(values)))
    return np.convolve(values, kernel, "valid") / len(kernel)


def figure_training(reports: dict, path: Path) -> Path:
    """Training curves of the online runs: episode reward and success (moving averages) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (reward_ax, success_ax) = plt.subplots(1, 2, figsize=(9, 3.4))
    for name, report in reports.items():
        trace = report.get("trace")
        if not trace or not trace["steps"]:
            continue
        window = min(MONITOR_WINDOW, len(trace["steps"]))
        steps = np.asarray(trace["steps"])[window - 1 :]
        reward_ax.plot(steps, _moving_average(trace["reward"], window), label=name)
        success_ax.plot(steps, _moving_average(trace["success"], window), label=name)
    reward_ax.set(xlabel="env steps", ylabel=f"episode reward (mean of {MONITOR_WINDOW})")
    success_ax.set(xlabel="env steps", ylabel=f"success (mean of {MONITOR_WINDOW})", ylim=(0, 1.02))
    success_ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _keep_traces(reports: dict, out: Path) -> dict[str, str]:
    """Copy each online run's monitor files and TensorBoard events to ``out/online_agents/<algo>/``."""
    kept = {}
    for name, report in reports.items():
        run_dir = report.get("run_dir")
        if not run_dir or not Path(run_dir).is_dir():
            continue
        target = out / "online_agents" / name
        target.mkdir(parents=True, exist_ok=True)
        for monitor in Path(run_dir).glob("*.monitor.csv"):
            shutil.copyfile(monitor, target / monitor.name)
        tensorboard = Path(run_dir).parents[2] / "tensorboard"
        if tensorboard.is_dir():
            shutil.copytree(tensorboard, target / "tensorboard", dirs_exist_ok=True)
        kept[name] = str(target)
    return kept


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


# ------------------------------------------------------------------------------------------------ run
def run_online_agents(
    out_dir: str | os.PathLike,
    preset: str = "paper",
    cache_dir: str | os.PathLike | None = None,
    algos: Sequence[str] | None = None,
    include_awac: bool = True,
    progress: bool = True,
) -> dict:
    """
    Run the study and write its outputs under ``out_dir``; returns ``online_agents.json``'s dict.

    :param out_dir: output folder (``online_agents.json``, ``online_agents.md``, ``figures/``, traces)
    :param preset: ``quick`` or ``paper`` (``zoo/experiments/reproduce.yml`` and ``online_agents.yml``)
    :param cache_dir: cache folder; default ``out_dir/cache`` (the reproduction's, so its AWAC and flows are
        reused when the study runs in the same folder)
    :param algos: online algorithms to train (default: the preset's, ``ppo``, ``sac``, ``tqc``)
    :param include_awac: also shield the reproduction's AWAC
    :param progress: progress bars
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MINARI_DATASETS_PATH", str((out / "datasets").resolve()))
    settings = study_preset(preset)
    study = settings["online"]
    algos = list(study["algos"] if algos is None else algos)
    cache = Cache(Path(cache_dir) if cache_dir is not None else out / "cache")
    stages = Stages()
    agents: dict[str, Agent] = {}
    for algo in algos:  # one training at a time: each run is timed on its own
        agents[algo] = stages.run(
            f"train {algo}",
            lambda algo=algo: train_online_agent(
                algo,
                settings["train_env"],
                int(study["seed"]),
                (study.get("n_timesteps") or {}).get(algo),
                cache,
                progress,
            ),
        )
    if include_awac:
        model, key, report = stages.run("train awac", lambda: trained_model(settings, cache, progress))
        agents["awac"] = Agent(model, key, report)
    flows = stages.run(
        "flow", lambda: fitted_administrators(settings, study["shield_settings"], cache, progress)
    )
    results = stages.run("evaluate", lambda: evaluate(settings, agents, flows, cache, progress))
    check = shield_check(results)
    online_reports = {name: agents[name].report for name in algos}
    figures = stages.run(
        "figures",
        lambda: [
            str(figure_success(results, out / "figures" / "online_agents_success.png")),
            str(figure_training(online_reports, out / "figures" / "online_agents_training.png")),
        ],
    )
    traces = _keep_traces(online_reports, out)
    meta = {
        "preset": preset,
        "n_cases": settings["n_cases"],
        "case_seeds": f"1000..{999 + settings['n_cases']}",
        "training": {
            name: {k: v for k, v in agent.report.items() if k not in ("trace", "hyperparams")}
            for name, agent in agents.items()
        },
        "administrators": {name: float(admin.threshold) for name, (admin, _) in flows.items()},
        "figures": figures,
        "traces": traces,
        "timings_s": stages.timings,
        "version": crowdsim.__version__,
    }
    document = {"results": results, "shield_check": check, "meta": meta}
    (out / "online_agents.json").write_text(json.dumps(_jsonable(document), indent=2))
    table_reports = {name: agents[name].report for name in agents}
    (out / "online_agents.md").write_text(render_tables(results, check, table_reports, meta))
    print(
        f"[online agents] wrote {out / 'online_agents.json'}, {out / 'online_agents.md'}, {out / 'figures'}/"
    )
    return document


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_crowdswitch.online_agents",
        description="Train PPO/SAC/TQC from the zoo recipes and evaluate them (and AWAC) raw and shielded.",
    )
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--preset", default="paper", choices=["paper", "quick"])
    parser.add_argument("--cache", help="cache directory (default OUT/cache)")
    parser.add_argument(
        "--algos", nargs="+", choices=ONLINE_ALGOS, help="online agents (default: the preset's)"
    )
    parser.add_argument("--no-awac", action="store_true", help="leave the reproduction's AWAC out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    run_online_agents(
        args.out,
        args.preset,
        cache_dir=args.cache,
        algos=args.algos,
        include_awac=not args.no_awac,
        progress=not args.no_progress,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
