"""Online SB3 agents (PPO, SAC, TQC) as model files that load without unpickling.

The same container as :mod:`sb3_crowdswitch.model_files` (one ``safetensors`` file: the policy's
``state_dict`` plus JSON metadata with a checksum), for the algorithms rl_zoo3 trains online. The metadata holds
the algorithm by name (:data:`ALGORITHMS`), the spaces in Minari's JSON serialisation and the policy's
``policy_kwargs`` with classes by name (the extractor and activation tables of ``model_files``). Loading builds
the policy from that description and reads the weights: the file names no class to import and runs no code.

A loaded model is for inference (``predict``, :class:`~sb3_crowdswitch.shield.SwitchingPolicy`, evaluation):
training hyperparameters and optimiser state are not stored, so continue training from rl_zoo3's zip instead.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from minari.serialization import deserialize_space, serialize_space
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_crowdswitch.model_files import ACTIVATIONS, EXTRACTORS, SUFFIX, _json_value, _name_of, content_digest

try:
    from sb3_contrib import TQC
except ImportError:  # pragma: no cover - sb3-contrib comes with the [zoo] extra
    TQC = None

FORMAT = "sb3-crowdswitch/online"
FORMAT_VERSION = 1
#: the algorithms an online model file may name, by rl_zoo3's ``--algo`` name
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {
    "ppo": PPO,
    "sac": SAC,
    **({"tqc": TQC} if TQC is not None else {}),
}
#: policy_kwargs entries that name a class, and the table they are looked up in
CLASS_KWARGS = {"features_extractor_class": EXTRACTORS, "activation_fn": ACTIVATIONS}


def algorithm_name(model: BaseAlgorithm) -> str:
    """rl_zoo3's name of ``model``'s algorithm (``sac`` for a SAC model), or a ValueError."""
    return _name_of(type(model), ALGORITHMS, "algorithm")


def policy_alias(model: BaseAlgorithm) -> str:
    """The alias (``MultiInputPolicy``, ``MlpPolicy``) under which ``model``'s algorithm knows its policy class."""
    for alias, cls in type(model).policy_aliases.items():
        if type(model.policy) is cls:
            return alias
    raise ValueError(f"policy class {type(model.policy).__qualname__} has no alias in {type(model).__name__}")


def describe_policy_kwargs(policy_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``policy_kwargs`` as JSON: classes by their name in :data:`CLASS_KWARGS`' tables, the rest as values."""
    described = {}
    for key, value in policy_kwargs.items():
        if key in CLASS_KWARGS:
            described[key] = _name_of(value, CLASS_KWARGS[key], key)
        elif key != "device":
            described[key] = _json_value(value, f"policy_kwargs[{key!r}]")
    return described


def resolve_policy_kwargs(described: dict[str, Any], where: str) -> dict[str, Any]:
    """The inverse of :func:`describe_policy_kwargs`: class names looked up in the fixed tables only."""
    if not isinstance(described, dict):
        raise ValueError(f"{where}: policy_kwargs must be a mapping, got {type(described).__name__}")
    kwargs = dict(described)
    for key, table in CLASS_KWARGS.items():
        if key in kwargs:
            if kwargs[key] not in table:
                raise ValueError(f"{where}: unknown {key} {kwargs[key]!r}; known: {sorted(table)}")
            kwargs[key] = table[kwargs[key]]
    return kwargs


def _representatives(state_dict: dict[str, th.Tensor]) -> dict[str, str]:
    """Each ``state_dict`` entry -> the first name (sorted) of the entries sharing its storage.

    PPO's policy shares one features extractor under three names (``features_extractor``,
    ``pi_features_extractor``, ``vf_features_extractor``); safetensors stores each storage once, so the file
    holds the representatives and loading fills the aliases from them.
    """
    first: dict[tuple[int, int, tuple[int, ...]], str] = {}
    names = {}
    for name in sorted(state_dict):
        tensor = state_dict[name]
        ident = (tensor.data_ptr(), tensor.storage_offset(), tuple(tensor.shape))
        names[name] = first.setdefault(ident, name)
    return names


def save_online_model(model: BaseAlgorithm, path: str | os.PathLike, env_id: str | None = None) -> Path:
    """
    Write ``model``'s policy weights and description (``.safetensors`` appended if missing).

    :param model: a PPO, SAC or TQC model (``MultiInputPolicy`` or ``MlpPolicy``)
    :param env_id: the env it was trained on, recorded for the reader
    :return: the path written
    :raises ValueError: an algorithm or policy option the format cannot name
    """
    path = Path(path)
    if path.suffix != SUFFIX:
        path = path.with_name(path.name + SUFFIX)
    config = {
        "format_version": FORMAT_VERSION,
        "algo": algorithm_name(model),
        "policy": policy_alias(model),
        "observation_space": serialize_space(model.observation_space),
        "action_space": serialize_space(model.action_space),
        "policy_kwargs": describe_policy_kwargs(model.policy_kwargs),
        "env_id": env_id,
        "num_timesteps": int(model.num_timesteps),
    }
    text = json.dumps(config, sort_keys=True)
    state = model.policy.state_dict()
    kept = sorted(set(_representatives(state).values()))
    tensors = {name: state[name].detach().cpu().contiguous() for name in kept}
    metadata = {"format": FORMAT, "config": text, "sha256": content_digest(text, tensors)}
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    tmp.replace(path)  # atomic: an interrupted save never leaves a half-written file
    return path


def _read(path: Path) -> tuple[dict[str, Any], dict[str, th.Tensor]]:
    where = f"online model file {str(path)!r}"
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (OSError, SafetensorError) as error:
        raise ValueError(f"{where} is unreadable ({error})") from None
    if metadata.get("format") != FORMAT:
        raise ValueError(f"{where}: format {metadata.get('format')!r}, expected {FORMAT!r}")
    text = metadata.get("config", "")
    if content_digest(text, tensors) != metadata.get("sha256"):
        raise ValueError(f"{where}: its checksum does not match its content")
    try:
        config = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{where}: configuration is not JSON ({error})") from None
    if not isinstance(config, dict) or config.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{where}: unsupported format version {config.get('format_version')!r}")
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
            raise ValueError(f"{where}: tensor {name!r} holds non-finite values")
    return config, tensors


def load_online_model(path: str | os.PathLike, env: Any = None, device: str = "cpu") -> BaseAlgorithm:
    """
    The model :func:`save_online_model` wrote, for inference; a damaged file is a ValueError naming it.

    :param env: optionally attached with ``set_env`` (its spaces must match the file's)
    """
    path = Path(path)
    where = f"online model file {str(path)!r}"
    config, tensors = _read(path)
    algo = config.get("algo")
    if algo not in ALGORITHMS:
        raise ValueError(f"{where}: unknown algorithm {algo!r}; known: {sorted(ALGORITHMS)}")
    cls = ALGORITHMS[algo]
    if config.get("policy") not in cls.policy_aliases:
        raise ValueError(
            f"{where}: unknown policy {config.get('policy')!r}; known: {sorted(cls.policy_aliases)}"
        )
    try:
        observation_space = deserialize_space(config["observation_space"])
        action_space = deserialize_space(config["action_space"])
    except (KeyError, ValueError, TypeError, NotImplementedError) as error:
        raise ValueError(f"{where}: unreadable spaces ({error})") from None
    policy_kwargs = resolve_policy_kwargs(config.get("policy_kwargs", {}), where)
    inference = {}
    if issubclass(cls, OffPolicyAlgorithm):
        # no env to read the entropy target from, and a one-slot replay buffer: nothing trains on this model
        inference = {"buffer_size": 1, "target_entropy": -float(np.prod(action_space.shape))}
    try:
        model = cls(
            policy=config["policy"],
            env=None,
            device=device,
            policy_kwargs=policy_kwargs,
            _init_setup_model=False,
            **inference,
        )
        model.observation_space, model.action_space, model.n_envs = observation_space, action_space, 1
        model._setup_model()
        aliases = _representatives(model.policy.state_dict())
        if set(tensors) != set(aliases.values()):
            raise ValueError(f"tensor names {sorted(set(tensors) ^ set(aliases.values()))} do not match")
        model.policy.load_state_dict({name: tensors[rep] for name, rep in aliases.items()}, strict=True)
    except (RuntimeError, ValueError, TypeError, KeyError) as error:
        raise ValueError(f"{where}: its tensors do not fit the architecture it describes ({error})") from None
    model.num_timesteps = int(config.get("num_timesteps", 0))
    if env is not None:
        model.set_env(env)
    return model


def is_online_model_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a readable safetensors file whose header says it is an online model file."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            return (handle.metadata() or {}).get("format") == FORMAT
    except (OSError, SafetensorError):
        return False
