"""Local Minari datasets: the one module that reads and writes them. Read as untrusted input: no code from a
dataset file ever runs.

A Minari dataset's ``metadata.json`` may name an environment to build: its ``env_spec`` holds a gymnasium
``entry_point`` (any ``module:callable``, ``"os:system"`` included) and wrappers to import. Minari runs it in
two places: ``MinariDataset.recover_environment()`` and, when the metadata stores no ``observation_space`` or
``action_space``, while merely *opening* the dataset (``MinariStorage.read`` makes the env to learn its spaces).

So every dataset is checked here before Minari opens it: the metadata must store both spaces (as Minari's JSON
serialisation). An environment is built only from *our* registry (:func:`make_dataset_env`): the stored id must
be one that ``import crowdsim`` registers, with that id's own entry point; the stored entry point and wrappers
are never imported. A dataset naming a foreign environment can still be used with the caller's ``env``.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_dataset import parse_dataset_id
from minari.storage.datasets_root_dir import get_dataset_path

import crowdsim

METADATA_FILE = "metadata.json"
#: storage formats Minari reads without running code (its own storage registry)
DATA_FORMATS = ("arrow", "hdf5", "parquet")
#: metadata entries that describe an environment Minari could build
ENV_SPEC_KEYS = ("env_spec", "eval_env_spec")


def trusted_env_ids() -> tuple[str, ...]:
    """The environment ids a dataset may name: those ``import crowdsim`` registers."""
    return tuple(crowdsim.ENV_SPECS)


def _stored_env_spec(metadata: dict[str, Any], key: str, where: str) -> dict[str, Any] | None:
    """The ``env_spec`` / ``eval_env_spec`` entry as a plain dict (JSON only, nothing imported)."""
    text = metadata.get(key)
    if text is None:
        return None
    try:
        spec = json.loads(text) if isinstance(text, str) else None
    except json.JSONDecodeError as error:
        raise ValueError(f"{where}: metadata {key!r} is not valid JSON ({error})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"{where}: metadata {key!r} must be a JSON object, got {type(text).__name__}")
    return spec


def check_env_spec(spec: dict[str, Any], where: str) -> str:
    """
    Check a stored env spec against our registry and return its env id.

    :raises ValueError: the id is not a crowdsim environment, or the entry point differs from the one our
        registry gives that id (whatever the dataset names would otherwise be imported and called).
    """
    env_id, entry_point = spec.get("id"), spec.get("entry_point")
    known = trusted_env_ids()
    if env_id not in known:
        raise ValueError(
            f"{where} names environment {env_id!r} (entry point {entry_point!r}), which is not one of ours "
            f"{list(known)}: refusing to build it. Pass env=... to use your own environment."
        )
    registered = gym.spec(env_id).entry_point
    if entry_point is not None and entry_point != registered:
        raise ValueError(
            f"{where} names environment {env_id!r} with entry point {entry_point!r}, but our registry builds "
            f"{env_id!r} with {registered!r}: refusing a dataset that points elsewhere"
        )
    return env_id


def check_metadata(data_dir: Path, where: str) -> dict[str, Any]:
    """
    Read ``data_dir/metadata.json`` (JSON only) and refuse what would make Minari run code on opening.

    :return: the metadata
    :raises ValueError: no or malformed metadata, spaces not stored, an unknown storage format, or an env spec
        that is not a JSON object
    """
    path = data_dir / METADATA_FILE
    if not path.is_file():
        raise ValueError(f"{where} is not a readable Minari dataset: no {METADATA_FILE} in {str(data_dir)!r}")
    try:
        metadata = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{where} is not a readable Minari dataset: {path} is not JSON ({error})") from None
    if not isinstance(metadata, dict):
        raise ValueError(f"{where}: {path} must hold a JSON object, got {type(metadata).__name__}")
    missing = [key for key in ("observation_space", "action_space") if not isinstance(metadata.get(key), str)]
    if missing:
        # without them Minari gym.makes the stored env spec just to learn the spaces
        raise ValueError(
            f"{where}: metadata lacks the serialised {missing}; refusing to build an env for them"
        )
    if metadata.get("data_format") not in DATA_FORMATS:
        raise ValueError(
            f"{where}: unknown data_format {metadata.get('data_format')!r}, expected one of {list(DATA_FORMATS)}"
        )
    for key in ENV_SPEC_KEYS:
        _stored_env_spec(metadata, key, where)
    return metadata


def _dataset_reference(dataset: minari.MinariDataset) -> str:
    """The id of a Minari dataset when it lives under the datasets root by that id, else its data path."""
    data_path = Path(dataset.storage.data_path).resolve()
    by_id = (get_dataset_path(dataset.id) / "data").resolve()
    return dataset.id if data_path == by_id else str(data_path)


def open_dataset(dataset: Any) -> tuple[minari.MinariDataset, str]:
    """
    Open a Minari dataset given as a ``minari.MinariDataset``, a local path (the dataset folder or its
    ``data`` folder) or a local dataset id (under ``$MINARI_DATASETS_PATH``, never downloaded), after
    :func:`check_metadata` has refused anything that would run code.

    :return: the dataset and the reference to store in a saved model (its id, or an absolute path)
    :raises FileNotFoundError: no such path or local id
    :raises ValueError: not a readable dataset, or metadata that names code to run
    :raises TypeError: any other kind of argument
    """
    if isinstance(dataset, minari.MinariDataset):
        reference = _dataset_reference(dataset)
        check_metadata(Path(dataset.storage.data_path), f"Dataset {reference!r}")
        return dataset, reference
    if isinstance(dataset, os.PathLike) or (isinstance(dataset, str) and os.path.exists(dataset)):
        path = Path(dataset)
        data_dir = path / "data" if (path / "data").is_dir() else path
        if not data_dir.exists():
            raise FileNotFoundError(f"No Minari dataset at {str(path)!r}: no such file or directory")
        reference = str(data_dir.resolve())
    elif isinstance(dataset, str):
        data_dir = get_dataset_path(dataset) / "data"
        if not data_dir.is_dir():
            raise FileNotFoundError(
                f"No local Minari dataset with id {dataset!r} under {str(get_dataset_path())!r} "
                "(MINARI_DATASETS_PATH), and no file or directory of that name"
            )
        reference = dataset
    else:
        raise TypeError(
            f"dataset must be a minari.MinariDataset, a dataset id or a path, got {type(dataset).__name__}"
        )
    where = f"Dataset {reference!r}"
    check_metadata(data_dir, where)
    try:
        return minari.MinariDataset(data_dir), reference
    except Exception as error:  # minari raises ValueError/KeyError/AssertionError/OSError for a bad folder
        raise ValueError(f"{str(dataset)!r} is not a readable Minari dataset: {error!r}") from error


def dataset_env_id(dataset: minari.MinariDataset) -> str | None:
    """The env id the dataset says it was collected in (any string; nothing is built), or None."""
    spec = _stored_env_spec(dataset.storage.metadata, "env_spec", f"Dataset {dataset.id!r}")
    env_id = None if spec is None else spec.get("id")
    return env_id if isinstance(env_id, str) else None


def make_dataset_env(dataset: minari.MinariDataset) -> gym.Env:
    """
    The dataset's environment, built from our registry: ``gym.make(env_id, **kwargs)`` with the id and the
    (JSON) constructor options the dataset stores. Its stored entry point, wrappers and vector entry point are
    never used.

    :raises ValueError: the dataset names no environment, or one that is not ours
    """
    spec = _stored_env_spec(dataset.storage.metadata, "env_spec", f"Dataset {dataset.id!r}")
    if spec is None:
        raise ValueError(
            f"Dataset {dataset.id!r} names no environment: pass env=... (needed for the spaces, evaluation "
            "and callbacks)"
        )
    env_id = check_env_spec(spec, f"Dataset {dataset.id!r}")
    kwargs = spec.get("kwargs") or {}
    if not isinstance(kwargs, dict):
        raise ValueError(f"Dataset {dataset.id!r}: env_spec kwargs must be a JSON object, got {kwargs!r}")
    try:
        return gym.make(env_id, **kwargs)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"Dataset {dataset.id!r}: {env_id!r} cannot be built with the stored options {kwargs}: {error}"
        ) from error


def env_id_of(env: Any) -> str | None:
    """The registered id of a gymnasium env or of the first env of an SB3 VecEnv (None if unregistered)."""
    if env is None:
        return None
    if hasattr(env, "get_attr") and hasattr(env, "num_envs"):  # an SB3 VecEnv
        spec = env.get_attr("spec", indices=[0])[0]
    else:
        spec = getattr(env, "spec", None)
    return getattr(spec, "id", None)


def check_env_id(dataset: minari.MinariDataset, reference: str, env_id: str | None, allow: bool) -> None:
    """
    Refuse a dataset collected in another environment than the model's (both ids known and different).

    :param allow: accept a different id anyway (the spaces are still compared)
    :raises ValueError: the ids differ and ``allow`` is False
    """
    data_id = dataset_env_id(dataset)
    if allow or data_id is None or env_id is None or data_id == env_id:
        return
    raise ValueError(
        f"Dataset {reference!r} was collected in {data_id!r} but the model's environment is {env_id!r}; "
        "pass allow_env_mismatch=True to train on it anyway"
    )


def space_differences(expected: spaces.Space, got: spaces.Space, where: str) -> list[str]:
    """Human-readable differences between two spaces (recursing into Dict spaces)."""
    if isinstance(expected, spaces.Dict) and isinstance(got, spaces.Dict):
        diffs: list[str] = []
        missing, extra = (
            sorted(set(expected.spaces) - set(got.spaces)),
            sorted(set(got.spaces) - set(expected.spaces)),
        )
        if missing:
            diffs.append(f"{where}: keys {missing} missing from the dataset")
        if extra:
            diffs.append(f"{where}: unexpected keys {extra} in the dataset")
        for key in sorted(set(expected.spaces) & set(got.spaces)):
            diffs += space_differences(expected.spaces[key], got.spaces[key], f"{where}[{key!r}]")
        return diffs
    if type(expected) is not type(got):
        return [f"{where}: env has {type(expected).__name__}, dataset has {type(got).__name__}"]
    if isinstance(expected, spaces.Box):
        if expected.shape != got.shape:
            return [f"{where}: env shape {expected.shape}, dataset shape {got.shape}"]
        diffs = []
        if expected.dtype != got.dtype:
            diffs.append(f"{where}: env dtype {expected.dtype}, dataset dtype {got.dtype}")
        if not (np.allclose(expected.low, got.low) and np.allclose(expected.high, got.high)):
            diffs.append(
                f"{where}: env bounds [{expected.low}, {expected.high}], dataset [{got.low}, {got.high}]"
            )
        return diffs
    return [] if expected == got else [f"{where}: env {expected}, dataset {got}"]


def transition_arrays(dataset: Any, observation_space: spaces.Space) -> tuple[dict[str, Any], np.ndarray]:
    """Concatenate all episodes into transition arrays; returns them and each transition's episode id."""
    is_dict = isinstance(observation_space, spaces.Dict)
    keys = list(observation_space.spaces) if is_dict else [None]
    obs: dict[Any, list[np.ndarray]] = {k: [] for k in keys}
    next_obs: dict[Any, list[np.ndarray]] = {k: [] for k in keys}
    columns: dict[str, list[np.ndarray]] = {"actions": [], "rewards": [], "terminations": []}
    episode_ids = []
    for episode in dataset.iterate_episodes():
        n_steps = len(episode.actions)
        episode_obs = episode.observations if is_dict else {None: episode.observations}
        for key in keys:
            values = np.asarray(episode_obs[key])
            # Minari stores T+1 observations (the last one included) for T actions
            if len(values) != n_steps + 1:
                raise ValueError(
                    f"Episode {episode.id}: {len(values)} observations for {n_steps} actions "
                    f"(key {key!r}); Minari episodes have one more observation than actions"
                )
            obs[key].append(values[:-1])
            next_obs[key].append(values[1:])
        columns["actions"].append(np.asarray(episode.actions))
        columns["rewards"].append(np.asarray(episode.rewards, dtype=np.float64))
        columns["terminations"].append(np.asarray(episode.terminations, dtype=bool))
        episode_ids.append(np.full(n_steps, episode.id))
    if not episode_ids or sum(len(ids) for ids in episode_ids) == 0:
        raise ValueError("The dataset holds no transitions")
    data: dict[str, Any] = {name: np.concatenate(parts) for name, parts in columns.items()}
    data["observations"] = {k: np.concatenate(v) for k, v in obs.items()}
    data["next_observations"] = {k: np.concatenate(v) for k, v in next_obs.items()}
    return data, np.concatenate(episode_ids)


def check_arrays(
    data: dict[str, Any], observation_space: spaces.Space, action_space: spaces.Box, episode_ids
) -> None:
    """Shapes as the spaces say and finite values, or a ValueError naming the field and the episode."""
    subspaces = (
        observation_space.spaces if isinstance(observation_space, spaces.Dict) else {None: observation_space}
    )
    fields: list[tuple[str, np.ndarray, tuple[int, ...]]] = [
        ("actions", data["actions"], action_space.shape),
        ("rewards", data["rewards"], ()),
    ]
    for part in ("observations", "next_observations"):
        for key, values in data[part].items():
            name = part if key is None else f"{part}[{key!r}]"
            fields.append((name, values, subspaces[key].shape))
    for name, values, shape in fields:
        if values.shape[1:] != shape:
            raise ValueError(f"Dataset {name} have per-step shape {values.shape[1:]}, the space says {shape}")
        if np.issubdtype(values.dtype, np.floating) or np.issubdtype(values.dtype, np.complexfloating):
            bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
            if bad.any():
                first = int(np.argmax(bad))
                raise ValueError(
                    f"Dataset {name} contain {int(bad.sum())} transitions with NaN or inf values "
                    f"(first in episode {int(episode_ids[first])})"
                )


def load_transitions(
    dataset: minari.MinariDataset,
    reference: str,
    observation_space: spaces.Space,
    action_space: spaces.Box,
    env_id: str | None,
    allow_env_mismatch: bool,
) -> dict[str, Any]:
    """
    The transitions of an opened dataset as checked arrays (:func:`transition_arrays`), for a model whose env
    has ``env_id`` and these spaces.

    :raises ValueError: the dataset's spaces differ (naming what differs), it was collected in an env with
        another id (unless ``allow_env_mismatch``, see :func:`check_env_id`), or its arrays have wrong shapes
        or hold NaN/inf (:func:`check_arrays`)
    """
    check_env_id(dataset, reference, env_id, allow_env_mismatch)
    diffs = space_differences(observation_space, dataset.observation_space, "observation_space")
    diffs += space_differences(action_space, dataset.action_space, "action_space")
    if diffs:
        raise ValueError(f"Dataset {reference!r} does not match the env: " + "; ".join(diffs))
    data, episode_ids = transition_arrays(dataset, observation_space)
    check_arrays(data, observation_space, action_space, episode_ids)
    return data


def episode_observations(
    dataset: minari.MinariDataset, keys: Sequence[str]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """
    Every observation the dataset stores (Minari keeps T + 1 per episode, the last included) for the Dict
    observation ``keys``, concatenated over episodes, and each one's episode index (0, 1, ... in reading order).

    :raises TypeError: the observations are not a Dict holding ``keys``
    :raises ValueError: the dataset has no episodes
    """
    parts: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    groups = []
    for k, episode in enumerate(dataset.iterate_episodes()):
        obs = episode.observations
        if not isinstance(obs, dict) or any(key not in obs for key in keys):
            raise TypeError(f"the dataset's observations are not a Dict with keys {list(keys)}")
        for key in keys:
            parts[key].append(np.asarray(obs[key]))
        groups.append(np.full(len(parts[keys[0]][-1]), k))
    if not groups:
        raise ValueError("the dataset has no episodes")
    return {key: np.concatenate(values) for key, values in parts.items()}, np.concatenate(groups)


def recorded_episodes(dataset: minari.MinariDataset) -> Iterator[tuple[int, np.ndarray, Any]]:
    """
    Each episode of a dataset written by :func:`sb3_crowdswitch.datasets.collect` as ``(case seed, actions,
    observations)``: episode ``k`` was case ``crowdswitch_seed + k``, so resetting the env with that seed and
    stepping the actions replays it.

    :raises ValueError: the dataset's metadata has no integer ``crowdswitch_seed`` (not written by ``collect``)
    """
    first = dataset.storage.metadata.get("crowdswitch_seed")
    if isinstance(first, np.integer):
        first = int(first)
    if not isinstance(first, int) or isinstance(first, bool):
        raise ValueError(
            f"dataset {_dataset_reference(dataset)!r} has no integer 'crowdswitch_seed' in its metadata "
            f"(got {first!r}): its episodes cannot be replayed case by case"
        )
    for k, episode in enumerate(dataset.iterate_episodes()):
        yield first + k, np.asarray(episode.actions), episode.observations


def prepare_new_dataset(dataset_id: str, overwrite: bool) -> None:
    """
    Check the id of a dataset about to be written, before anything is collected or touches the disk (a
    malformed id would leave a folder Minari cannot list); with ``overwrite``, delete the local dataset of
    that id.

    :raises ValueError: not ``(namespace/)name-v<version>``
    :raises FileExistsError: a local dataset has that id and ``overwrite`` is False
    """
    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError):  # minari raises TypeError when the version is missing
        raise ValueError(
            f"bad dataset_id {dataset_id!r}: use (namespace/)name-v<version>, e.g. 'crowdswitch/square/mix-v0'"
        ) from None
    if dataset_id in minari.list_local_datasets():
        if not overwrite:
            raise FileExistsError(f"local dataset {dataset_id!r} exists; pass overwrite=True to replace it")
        minari.delete_dataset(dataset_id)


def write_dataset(
    dataset_id: str,
    episodes: Sequence[Mapping[str, Any]],
    env: gym.Env,
    *,
    algorithm_name: str,
    description: str,
    metadata: Mapping[str, Any],
) -> minari.MinariDataset:
    """
    Write a local Minari dataset (after :func:`prepare_new_dataset`) and open it again with
    :func:`open_dataset`.

    :param episodes: each the fields of a Minari ``EpisodeBuffer`` but its id (``seed``, ``observations``
        with T + 1 rows, ``actions``, ``rewards``, ``terminations``, ``truncations``, ``infos``); the i-th gets id i
    :param env: the env the episodes come from (its spec and spaces go into the metadata)
    :param metadata: extra metadata entries (strings or numbers)
    """
    with warnings.catch_warnings():
        # no public code URL or contact address to link; the metadata records the package version
        warnings.filterwarnings("ignore", message=".*(code_permalink|author_email).*")
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=[EpisodeBuffer(id=i, **episode) for i, episode in enumerate(episodes)],
            env=env,
            eval_env=env,
            algorithm_name=algorithm_name,
            author="sb3-crowdswitch",
            description=description,
        )
    dataset.storage.update_metadata(dict(metadata))
    return open_dataset(dataset_id)[0]
