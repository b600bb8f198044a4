"""Training from the rl-zoo style recipes in ``zoo/hyperparams``.

``train(env_id)`` reads ``zoo/hyperparams/<algo>.yml``, builds (or reuses) the recipe's Minari dataset,
trains offline for ``n_timesteps`` gradient steps and returns the model.  ``crowdswitch train`` is the
command-line face of it; ``python -m sb3_crowdswitch.zoo`` runs the same recipe through rl_zoo3 itself.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import torch

import crowdsim  # noqa: F401  (registers the environments)
from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.dataset_files import open_dataset
from sb3_crowdswitch.datasets import collect, default_dataset_id
from sb3_crowdswitch.model_files import save_model
from sb3_crowdswitch.recipes import load_recipe

ALGOS = {"awac": AWAC}
#: recipe keys that are not constructor arguments
RECIPE_ONLY = ("n_timesteps", "dataset", "policy", "n_envs", "normalize", "env_wrapper")


def hyperparams_entry(algo: str, env_id: str, known: Iterable[str], what: str = "algorithm") -> Any:
    """The entry of ``env_id`` in ``zoo/hyperparams/<algo>.yml``, for an ``algo`` among ``known``.

    :param what: how the error calls an unknown ``algo``.
    :raises ValueError: for an ``algo`` not in ``known``, or a file without an entry for ``env_id``.
    """
    if algo not in known:
        raise ValueError(f"unknown {what} {algo!r}; known: {sorted(known)}")
    recipe = load_recipe(f"hyperparams/{algo}.yml")
    if env_id not in recipe:
        raise ValueError(f"zoo/hyperparams/{algo}.yml has no entry for {env_id!r}; entries: {sorted(recipe)}")
    return recipe[env_id]


def algo_recipe(algo: str, env_id: str) -> dict:
    """The hyperparameters of ``algo`` for ``env_id`` from ``zoo/hyperparams/<algo>.yml``."""
    return dict(hyperparams_entry(algo, env_id, ALGOS))


def recipe_dataset(env_id: str, spec: dict, progress: bool = False) -> minari.MinariDataset:
    """Load the recipe's dataset if it is already local, else collect it (same arguments, same data)."""
    n_episodes, behavior, seed = (
        int(spec["n_episodes"]),
        spec.get("behavior", "default"),
        int(spec.get("seed", 2000)),
    )
    dataset_id = spec.get("dataset_id") or default_dataset_id(env_id, behavior, n_episodes, seed)
    try:  # collect() checks for an existing local dataset before doing any work
        return collect(
            env_id, n_episodes, behavior=behavior, seed=seed, dataset_id=dataset_id, progress=progress
        )
    except FileExistsError:
        return open_dataset(dataset_id)[0]


def train(
    env_id: str = "crowdsim/SquareCrossing-v0",
    algo: str = "awac",
    *,
    seed: int = 0,
    n_timesteps: int | None = None,
    overrides: dict | None = None,
    save_path: str | Path | None = None,
    callback=None,
    progress_bar: bool = False,
    verbose: int = 0,
) -> tuple[AWAC, dict]:
    """Train ``algo`` on ``env_id`` with its recipe; returns the model and a report (timings, sizes).

    :param seed: seed of the model (the dataset's own seed comes from the recipe).
    :param n_timesteps: override the recipe's number of gradient steps.
    :param overrides: override constructor hyperparameters of the recipe.
    :param save_path: where to save the model (optional): a ``.zip`` is SB3's format (trusted input only:
        loading it unpickles), any other name a :mod:`~sb3_crowdswitch.model_files` file (``.safetensors``
        appended if missing).
    """
    hyperparams = {**algo_recipe(algo, env_id), **(overrides or {})}
    steps = int(n_timesteps if n_timesteps is not None else hyperparams["n_timesteps"])
    start = time.perf_counter()
    dataset = recipe_dataset(env_id, hyperparams["dataset"], progress=progress_bar)
    dataset_time = time.perf_counter() - start
    kwargs = {k: v for k, v in hyperparams.items() if k not in RECIPE_ONLY}
    torch.manual_seed(seed)
    model = ALGOS[algo](
        hyperparams.get("policy", "MultiInputPolicy"),
        gym.make(env_id),
        dataset=dataset,
        seed=seed,
        verbose=verbose,
        **kwargs,
    )
    start = time.perf_counter()
    model.learn(steps, callback=callback, progress_bar=progress_bar)
    train_time = time.perf_counter() - start
    saved = None
    if save_path is not None:
        saved = str(_save(model, Path(save_path)))
    report = {
        "env_id": env_id,
        "algo": algo,
        "dataset_id": dataset.spec.dataset_id,
        "dataset_episodes": dataset.total_episodes,
        "dataset_steps": dataset.total_steps,
        "gradient_steps": steps,
        "dataset_time_s": dataset_time,
        "train_time_s": train_time,
        "gradient_steps_per_s": steps / train_time,
        "hyperparams": {k: v for k, v in hyperparams.items() if k != "dataset"},
        "saved": saved,
    }
    return model, report


def _save(model: AWAC, path: Path) -> Path:
    if path.suffix == ".zip":
        model.save(path)
        return path
    return save_model(model, path)
