"""AWAC model files that load without unpickling: weights as safetensors, configuration as JSON.

SB3's ``.zip`` format unpickles entries of the archive (the learning-rate schedule, spaces, policy classes), so
loading one runs whatever code the file holds: it is for files you made yourself (trusted input only). The
format here is a single `safetensors <https://github.com/huggingface/safetensors>`_ file:

- the tensors are the policy's ``state_dict`` (actor, critics, target critics);
- the header's metadata holds ``format``, ``config`` (JSON: the spaces in Minari's JSON serialisation, the
  policy's architecture by *name* from the fixed tables below, a few AWAC hyperparameters, the env id) and
  ``sha256``, a checksum over the configuration and every tensor's name, dtype, shape and bytes.

Loading parses JSON and raw tensors only; nothing names a class to import (activation, extractor and policy
are looked up in :data:`ACTIVATIONS`, :data:`EXTRACTORS`, :data:`POLICIES`). A damaged file is refused with a
``ValueError`` naming the file and what is wrong: unreadable header, unknown format or version, checksum
mismatch, a configuration outside the schema, non-finite weights, or tensors that do not fit the architecture.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from minari.serialization import deserialize_space, serialize_space
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from stable_baselines3.common.torch_layers import CombinedExtractor, FlattenExtractor
from torch import nn

from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.awac.policies import AWACPolicy, MlpPolicy, MultiInputPolicy
from sb3_crowdswitch.extractors import RelationalGraphExtractor

FORMAT = "sb3-crowdswitch/awac"
FORMAT_VERSION = 1
SUFFIX = ".safetensors"
#: the only classes a model file may name, by name
ACTIVATIONS: dict[str, type[nn.Module]] = {
    cls.__name__: cls for cls in (nn.ReLU, nn.Tanh, nn.ELU, nn.LeakyReLU, nn.GELU, nn.SiLU)
}
EXTRACTORS: dict[str, type[nn.Module]] = {
    cls.__name__: cls for cls in (RelationalGraphExtractor, FlattenExtractor, CombinedExtractor)
}
POLICIES: dict[str, type[AWACPolicy]] = {"MlpPolicy": MlpPolicy, "MultiInputPolicy": MultiInputPolicy}
#: AWAC constructor arguments a model file records (numbers and names only)
HYPERPARAMETERS: dict[str, tuple[type, ...]] = {
    "gamma": (float,),
    "tau": (float,),
    "batch_size": (int,),
    "awac_lambda": (float,),
    "advantage": (str,),
    "weighting": (str,),
    "max_weight": (float, type(None)),
    "learning_rate": (float,),
}
JSON_SCALARS = (bool, int, float, str, type(None))
ZIP_WARNING = (
    "{path} is an SB3 zip: loading it unpickles parts of the file, which can run any code the file holds. "
    "Load only zips you made yourself; save_model() / `crowdswitch train` write a .safetensors model file "
    "that loads without unpickling."
)


def _name_of(cls: type, table: dict[str, type], what: str) -> str:
    for name, known in table.items():
        if cls is known:
            return name
    raise ValueError(
        f"{what} {cls.__qualname__} has no name in the model file format; known: {sorted(table)}"
    )


def _json_value(value: Any, where: str) -> Any:
    """``value`` as plain JSON (tuples become lists), or a ValueError naming what cannot be stored."""
    if isinstance(value, JSON_SCALARS):
        return value
    if isinstance(value, list | tuple):
        return [_json_value(v, where) for v in value]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: _json_value(v, f"{where}[{k!r}]") for k, v in value.items()}
    raise ValueError(f"{where} = {value!r} cannot be stored in a model file (JSON values only)")


def _config(model: AWAC) -> dict[str, Any]:
    policy = model.policy
    policy_name = "MultiInputPolicy" if isinstance(policy, MultiInputPolicy) else "MlpPolicy"
    if type(policy) not in (AWACPolicy, MultiInputPolicy):
        raise ValueError(
            f"policy class {type(policy).__qualname__} cannot be stored; known: {sorted(POLICIES)}"
        )
    actor_kwargs, critic_kwargs = policy.actor_kwargs, policy.critic_kwargs
    hyper = {name: getattr(model, name) for name in HYPERPARAMETERS}
    if callable(hyper["learning_rate"]):
        hyper["learning_rate"] = float(model.lr_schedule(1.0))
    return {
        "format_version": FORMAT_VERSION,
        "policy": policy_name,
        "observation_space": serialize_space(model.observation_space),
        "action_space": serialize_space(model.action_space),
        "policy_kwargs": {
            "net_arch": _json_value(policy.net_arch, "net_arch"),
            "activation_fn": _name_of(policy.activation_fn, ACTIVATIONS, "activation_fn"),
            "log_std_min": float(actor_kwargs["log_std_min"]),
            "log_std_max": float(actor_kwargs["log_std_max"]),
            "features_extractor_class": _name_of(
                policy.features_extractor_class, EXTRACTORS, "features_extractor_class"
            ),
            "features_extractor_kwargs": _json_value(
                policy.features_extractor_kwargs or {}, "features_extractor_kwargs"
            ),
            "normalize_images": bool(critic_kwargs["normalize_images"]),
            "n_critics": int(critic_kwargs["n_critics"]),
        },
        "hyperparameters": {k: (float(v) if isinstance(v, float) else v) for k, v in hyper.items()},
        "env_id": model.env_id,
        "dataset_ref": model.dataset_ref,
        "num_timesteps": int(model.num_timesteps),
    }


def content_digest(text: str, arrays: dict[str, Any]) -> str:
    """SHA-256 over ``text`` and every array's name, dtype, shape and bytes (numpy arrays or CPU tensors)."""
    digest = hashlib.sha256(text.encode())
    for name in sorted(arrays):
        value = arrays[name]
        array = np.ascontiguousarray(value.numpy() if isinstance(value, th.Tensor) else value)
        digest.update(f"\n{name}:{array.dtype.str}:{array.shape}\n".encode())
        digest.update(array.view(np.uint8).tobytes() if array.size else b"")
    return digest.hexdigest()


def save_model(model: AWAC, path: str | os.PathLike) -> Path:
    """
    Write ``model``'s policy and configuration as a model file (``.safetensors`` appended if missing).

    :return: the path written
    :raises ValueError: an architecture or option the format cannot name (e.g. a custom extractor class)
    """
    path = Path(path)
    if path.suffix != SUFFIX:
        path = path.with_name(path.name + SUFFIX)
    config_text = json.dumps(_config(model), sort_keys=True)
    tensors = {name: t.detach().cpu().contiguous() for name, t in model.policy.state_dict().items()}
    metadata = {"format": FORMAT, "config": config_text, "sha256": content_digest(config_text, tensors)}
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    tmp.replace(path)  # atomic: an interrupted save never leaves a half-written model file
    return path


def _read(path: Path) -> tuple[dict[str, Any], dict[str, th.Tensor]]:
    """The verified configuration and tensors of a model file."""
    where = f"model file {str(path)!r}"
    if not path.is_file():
        raise FileNotFoundError(f"no {where}")
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise ValueError(f"{where} is not a readable safetensors file: {error}") from None
    if metadata.get("format") != FORMAT:
        raise ValueError(
            f"{where} is not an AWAC model file (format {metadata.get('format')!r}, expected {FORMAT!r})"
        )
    config_text, checksum = metadata.get("config"), metadata.get("sha256")
    if not isinstance(config_text, str) or not isinstance(checksum, str):
        raise ValueError(f"{where} lacks its configuration or checksum")
    if content_digest(config_text, tensors) != checksum:
        raise ValueError(f"{where} is damaged: its checksum does not match its content")
    try:
        config = json.loads(config_text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{where}: configuration is not JSON ({error})") from None
    _check_schema(config, where)
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
            raise ValueError(f"{where}: tensor {name!r} holds NaN or inf values")
    return config, tensors


def _check_schema(config: Any, where: str) -> None:
    if not isinstance(config, dict):
        raise ValueError(f"{where}: configuration must be a JSON object")
    if config.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{where}: format version {config.get('format_version')!r} is not supported (expected {FORMAT_VERSION})"
        )
    if config.get("policy") not in POLICIES:
        raise ValueError(f"{where}: unknown policy {config.get('policy')!r}; known: {sorted(POLICIES)}")
    kwargs = config.get("policy_kwargs")
    if not isinstance(kwargs, dict):
        raise ValueError(f"{where}: policy_kwargs must be a JSON object")
    expected = {
        "net_arch",
        "activation_fn",
        "log_std_min",
        "log_std_max",
        "features_extractor_class",
        "features_extractor_kwargs",
        "normalize_images",
        "n_critics",
    }
    if set(kwargs) != expected:
        raise ValueError(f"{where}: policy_kwargs keys {sorted(kwargs)}, expected {sorted(expected)}")
    if kwargs["activation_fn"] not in ACTIVATIONS:
        raise ValueError(
            f"{where}: unknown activation_fn {kwargs['activation_fn']!r}; known: {sorted(ACTIVATIONS)}"
        )
    if kwargs["features_extractor_class"] not in EXTRACTORS:
        raise ValueError(
            f"{where}: unknown features_extractor_class {kwargs['features_extractor_class']!r}; "
            f"known: {sorted(EXTRACTORS)}"
        )
    arch = kwargs["net_arch"]
    layers = [arch] if isinstance(arch, list) else list(arch.values()) if isinstance(arch, dict) else None
    if (
        layers is None
        or (isinstance(arch, dict) and set(arch) - {"pi", "qf"})
        or not all(isinstance(layer, list) and all(_positive_int(n) for n in layer) for layer in layers)
    ):
        raise ValueError(
            f"{where}: net_arch must be a list of positive sizes or dict(pi=..., qf=...), got {arch!r}"
        )
    low, high = kwargs["log_std_min"], kwargs["log_std_max"]
    if not (_finite(low) and _finite(high) and low < high):
        raise ValueError(
            f"{where}: log_std bounds must be finite numbers with min < max, got {low!r}, {high!r}"
        )
    if not _positive_int(kwargs["n_critics"]) or not isinstance(kwargs["normalize_images"], bool):
        raise ValueError(f"{where}: n_critics must be a positive integer and normalize_images a bool")
    if not isinstance(kwargs["features_extractor_kwargs"], dict):
        raise ValueError(f"{where}: features_extractor_kwargs must be a JSON object")
    hyper = config.get("hyperparameters")
    if not isinstance(hyper, dict) or set(hyper) != set(HYPERPARAMETERS):
        raise ValueError(f"{where}: hyperparameters must hold exactly {sorted(HYPERPARAMETERS)}")
    for name, types in HYPERPARAMETERS.items():
        value = hyper[name]
        ok = isinstance(value, types) and not isinstance(value, bool)
        if not ok and float in types and isinstance(value, int) and not isinstance(value, bool):
            ok = True
        if not ok or (isinstance(value, float) and not math.isfinite(value)):
            raise ValueError(f"{where}: hyperparameter {name} = {value!r} is not a valid {types[0].__name__}")
    for key in ("env_id", "dataset_ref"):
        if not isinstance(config.get(key), str | type(None)):
            raise ValueError(f"{where}: {key} must be a string or null")
    steps = config.get("num_timesteps")
    if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0):
        raise ValueError(f"{where}: num_timesteps must be a non-negative integer")


def _positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _space(text: Any, name: str, where: str) -> spaces.Space:
    try:
        return deserialize_space(text)
    except Exception as error:  # minari's deserialiser raises KeyError/TypeError/ValueError/JSONDecodeError
        raise ValueError(f"{where}: {name} is not a serialised gymnasium space ({error!r})") from None


def load_model(path: str | os.PathLike, env: Any = None, device: th.device | str = "cpu") -> AWAC:
    """
    Rebuild the AWAC model a model file describes, for ``predict`` (or further training: the optimisers
    start afresh; the replay buffer is empty until ``load_dataset``).

    :param env: an env to attach (its spaces must equal the file's), or None
    :raises FileNotFoundError: no such file
    :raises ValueError: a damaged or foreign file (see the module docstring)
    """
    path = Path(path)
    where = f"model file {str(path)!r}"
    config, tensors = _read(path)
    kwargs = dict(config["policy_kwargs"])
    kwargs["activation_fn"] = ACTIVATIONS[kwargs["activation_fn"]]
    kwargs["features_extractor_class"] = EXTRACTORS[kwargs["features_extractor_class"]]
    observation_space = _space(config["observation_space"], "observation_space", where)
    action_space = _space(config["action_space"], "action_space", where)
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"{where}: action_space must be a Box, got {type(action_space).__name__}")
    try:
        model = AWAC(
            POLICIES[config["policy"]],
            None,
            buffer_size=1,
            device=device,
            policy_kwargs=kwargs,
            _init_setup_model=False,
            **config["hyperparameters"],
        )
        model.observation_space, model.action_space, model.n_envs = observation_space, action_space, 1
        model._setup_model()
        model.policy.load_state_dict(tensors, strict=True)
    except (RuntimeError, ValueError, TypeError) as error:
        raise ValueError(f"{where}: its tensors do not fit the architecture it describes ({error})") from None
    model.env_id, model.dataset_ref, model.num_timesteps = (
        config["env_id"],
        config["dataset_ref"],
        config["num_timesteps"],
    )
    if env is not None:
        model.set_env(env)
    return model


def load_sb3_zip(path: str | os.PathLike, trust: bool = False, **kwargs: Any) -> AWAC:
    """
    ``AWAC.load(path, **kwargs)`` (SB3's format: trusted input only), with a :data:`ZIP_WARNING`.

    :param trust: the caller vouches for the file; without it the zip is refused before it is opened
    :raises ValueError: ``trust`` is False
    """
    if not trust:
        raise ValueError(
            ZIP_WARNING.format(path=path)
            + " Refusing to load it without an explicit trust option (--trust-zip)."
        )
    warnings.warn(ZIP_WARNING.format(path=path), UserWarning, stacklevel=2)
    return AWAC.load(path, **kwargs)
