"""Online agents of the shielded-agents study trained from their recipes through rl_zoo3, with their traces.

:func:`train_online_agent` runs ``python -m sb3_crowdswitch.zoo train`` (rl_zoo3's own entry point) with
``zoo/hyperparams/<algo>.yml`` on one torch thread, times it (wall and the process's CPU time) and keeps the
run's monitor files and TensorBoard events; the model is stored as an
:mod:`~sb3_crowdswitch.online_models` file (no unpickling), cached by a hash of the recipe entry, the step
budget, the seed and the versions.
"""

from __future__ import annotations

import csv
import json
import resource
import shutil
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

import crowdsim
from sb3_crowdswitch.online_models import FORMAT_VERSION, load_online_model
from sb3_crowdswitch.recipes import zoo_dir
from sb3_crowdswitch.sweep.storage import Cache
from sb3_crowdswitch.training import hyperparams_entry

ONLINE_ALGOS = ("ppo", "sac", "tqc")
MONITOR_WINDOW = 100  # episodes in the reported training success and the curves' moving average


class Agent(NamedTuple):
    """A trained agent of the study and what its training reported."""

    model: Any
    key: str
    report: dict
    path: Path  # the model file (workers load it from there)


def online_recipe(algo: str, env_id: str) -> dict:
    """The recipe entry of ``algo`` for ``env_id`` (``zoo/hyperparams/<algo>.yml``), checked."""
    hyper = hyperparams_entry(algo, env_id, ONLINE_ALGOS, what="online algorithm")
    if not isinstance(hyper, dict) or hyper.get("policy") != "MultiInputPolicy":
        raise ValueError(f"zoo/hyperparams/{algo}.yml: {env_id!r} needs policy: MultiInputPolicy (Dict obs)")
    steps = hyper.get("n_timesteps")
    if not isinstance(steps, int | float) or steps < 1:
        raise ValueError(f"zoo/hyperparams/{algo}.yml: n_timesteps must be a positive number, got {steps!r}")
    return hyper


def online_key(algo: str, hyper: dict, steps: int, seed: int) -> str:
    """The cache key of one online training run."""
    return Cache.key("online", algo, hyper, steps, seed, crowdsim.__version__, FORMAT_VERSION)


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


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def train_online_agent(
    algo: str, env_id: str, seed: int, n_timesteps: int | None, cache: Cache, progress: bool
) -> Agent:
    """
    ``algo`` trained from its recipe through rl_zoo3 (``sb3_crowdswitch.zoo train``), or the cached run.

    :param algo: ``ppo``, ``sac`` or ``tqc``
    :param env_id: the recipe entry (the training env)
    :param seed: rl_zoo3's ``--seed``
    :param n_timesteps: env steps (None: the recipe's)
    :param cache: where the run is kept: ``<cache>/online-<algo>-<key>/`` holds rl_zoo3's layout, the monitor
        files, the TensorBoard events, ``model.safetensors`` and ``report.json`` (wall and CPU time, trace)
    :param progress: rl_zoo3's progress bar
    """
    from sb3_crowdswitch import zoo  # rl_zoo3 is the optional [zoo] extra: import it only to train

    hyper = online_recipe(algo, env_id)
    steps = int(n_timesteps or hyper["n_timesteps"])
    key = online_key(algo, hyper, steps, seed)
    root = cache.root / f"online-{algo}-{key}"
    model_path, report_path = root / "model.safetensors", root / "report.json"
    if model_path.is_file() and report_path.is_file():
        return Agent(load_online_model(model_path), key, json.loads(report_path.read_text()), model_path)
    shutil.rmtree(root, ignore_errors=True)  # an interrupted run: start it again from scratch
    recipe_path = zoo_dir() / "hyperparams" / f"{algo}.yml"
    args = ["train", "--algo", algo, "--env", env_id, "-conf", str(recipe_path), "-f", str(root / "logs")]
    args += ["--seed", str(seed), "-n", str(steps), "--num-threads", "1", "--eval-freq", "-1"]
    args += ["-tb", str(root / "tensorboard"), "--verbose", "0"] + (["--progress"] if progress else [])
    threads = torch.get_num_threads()
    start, cpu_start = time.perf_counter(), _cpu_seconds()
    try:
        zoo.main(args)
    finally:
        torch.set_num_threads(threads)
    wall, cpu = time.perf_counter() - start, _cpu_seconds() - cpu_start
    run_dir = next((root / "logs" / algo).glob("*_1"))
    shutil.copyfile(next(run_dir.glob("*.safetensors")), model_path)
    trace = monitor_trace(run_dir)
    last = trace["success"][-MONITOR_WINDOW:]
    report = {
        "algo": algo,
        "env_id": env_id,
        "seed": seed,
        "n_timesteps": steps,
        "wall_s": wall,
        "cpu_s": cpu,
        "steps_per_cpu_s": steps / cpu if cpu > 0 else float("nan"),
        "threads": 1,
        "episodes": len(trace["success"]),
        "final_training_success": float(np.mean(last)) if last else float("nan"),
        "run_dir": str(run_dir),
        "trace": trace,
    }
    report_path.write_text(json.dumps(report))
    return Agent(load_online_model(model_path), key, report, model_path)
