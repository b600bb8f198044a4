"""Administrator files: a ``torch.save`` dict read back with ``weights_only=True`` (tensors, lists, numbers and
strings only, so loading runs no code), sealed with a SHA-256 checksum of its content, and the schema checks
that refuse a damaged file by name before anything is built from it.

The checksum covers every value the file holds (tensors by dtype, shape and bytes; numbers by their exact
``repr``), so a flipped byte anywhere in the stored content is refused instead of loading as other weights or
other thresholds; the schema checks catch files that are intact but wrong (written by hand or by other code).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_crowdswitch.flows.config import NetworkConfig
from sb3_crowdswitch.flows.scores import SCORE_MODES, NodeStats, calibration_keys

CHECKSUM_KEY = "checksum"


class DamagedFileError(ValueError):
    """An administrator file that is intact as a file but whose content is wrong; the message names the file
    (so a caller reading several files, e.g. an ensemble's members, passes it on unchanged)."""


def content_digest(value: Any) -> str:
    """SHA-256 of a nested structure of dicts, lists, tensors, numbers, strings and None (dict keys sorted)."""
    digest = hashlib.sha256()
    _feed(digest, value)
    return digest.hexdigest()


def _feed(digest: Any, value: Any) -> None:
    if isinstance(value, dict):
        digest.update(b"{%d" % len(value))
        for key in sorted(value, key=repr):
            _feed(digest, key)
            _feed(digest, value[key])
    elif isinstance(value, (list, tuple)):
        digest.update(b"[%d" % len(value))
        for item in value:
            _feed(digest, item)
    elif isinstance(value, torch.Tensor):
        flat = value.detach().cpu().contiguous().reshape(-1)
        digest.update(f"T{flat.dtype}{tuple(value.shape)}".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    elif value is None or isinstance(value, (bool, int, float, str)):
        digest.update(repr((type(value).__name__, value)).encode())
    else:
        raise TypeError(f"cannot checksum a {type(value).__name__}")


def write_blob(blob: dict[str, Any], path: str | Path) -> None:
    """``torch.save`` ``blob`` with its content checksum (read back with :func:`read_blob`)."""
    torch.save({**blob, CHECKSUM_KEY: content_digest(blob)}, Path(path))


def read_blob(
    path: str | Path, versions: Mapping[str, int], device: str = "cpu", kind: str | None = None
) -> dict[str, Any]:
    """The dict in a file written by :func:`write_blob` whose ``format`` entry is a key of ``versions`` and
    whose ``version`` entry is that format's, read with ``weights_only=True`` and checked against its checksum
    (the checksum entry is removed). The ``format`` entry is what tells file kinds apart.

    :param versions: file format -> the version this code reads.
    :param kind: what to call the file in errors (default: the formats' last dotted parts, joined by "or").
    :raises FileNotFoundError: no file at ``path``.
    :raises ValueError: the file is unreadable, of another format or version, or its content does not match
        its checksum (:class:`DamagedFileError`).
    """
    path = Path(path)
    kind = kind or " or ".join(name.rsplit(".", 1)[-1] for name in versions)
    if not path.is_file():
        raise FileNotFoundError(f"no {kind} file at {str(path)!r}")
    try:
        blob = torch.load(path, map_location=device, weights_only=True)
    except Exception as err:  # torch raises several types for truncated or foreign files
        raise ValueError(f"{str(path)!r} is not a readable {kind} file: {err}") from err
    file_format = blob.get("format") if isinstance(blob, dict) else None
    if not isinstance(file_format, str) or file_format not in versions:
        raise ValueError(f"{str(path)!r} is not a {kind} file")
    kind = file_format.rsplit(".", 1)[-1]
    if blob.get("version") != versions[file_format]:
        raise ValueError(
            f"{str(path)!r} has file version {blob.get('version')!r}, this code reads {versions[file_format]}"
        )
    stored = blob.pop(CHECKSUM_KEY, None)
    try:
        actual = content_digest(blob)
    except TypeError as err:
        raise DamagedFileError(f"{str(path)!r} is a damaged {kind} file: {err}") from err
    if stored != actual:
        raise DamagedFileError(
            f"{str(path)!r} is a damaged {kind} file: its content does not match its checksum"
        )
    return blob


def damaged(source: str, kind: str, err: Exception) -> DamagedFileError:
    """The error for a schema error ``err`` (a ``KeyError`` is a missing entry) found in ``source``."""
    what = f"missing entry {err}" if isinstance(err, KeyError) else str(err)
    return DamagedFileError(f"{source!r} is a damaged {kind} file: {what}")


# --------------------------------------------------------------------------------------------- schema
def require(condition: bool, what: str) -> None:
    """Raise ``ValueError(what)`` unless ``condition`` (the caller names the file)."""
    if not condition:
        raise ValueError(what)


def finite_number(value: Any, name: str) -> float:
    """A finite int or float (not a bool), as float."""
    require(
        isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value),
        f"{name} must be a finite number, got {value!r}",
    )
    return float(value)


def float_vector(value: Any, name: str, length: int) -> np.ndarray:
    """A list of ``length`` finite numbers, as float32."""
    require(isinstance(value, (list, tuple)) and len(value) == length, f"{name} must be {length} numbers")
    return np.asarray([finite_number(v, f"{name}[{k}]") for k, v in enumerate(value)], dtype=np.float32)


def calibration_sums(value: Any, name: str) -> dict[str, np.ndarray]:
    """One split's per-graph sums: 1-D float64 tensors of one length, counts whole and >= 0, the sums finite
    wherever a graph has nodes (maxima are -inf without nodes)."""
    keys = calibration_keys()
    require(isinstance(value, dict), f"{name} must be a dict of tensors")
    require(set(value) == set(keys), f"{name} must hold {list(keys)}, got {sorted(value)}")
    arrays = {}
    for key in keys:
        tensor = value[key]
        require(
            isinstance(tensor, torch.Tensor) and tensor.dtype == torch.float64 and tensor.ndim == 1,
            f"{name}[{key!r}] must be a 1-D float64 tensor",
        )
        arrays[key] = tensor.numpy()
    lengths = {len(a) for a in arrays.values()}
    require(len(lengths) == 1 and lengths != {0}, f"{name} must hold sums of equal, non-zero length")
    count = arrays["count"]
    require(
        bool(np.all(np.isfinite(count) & (count >= 0) & (count == np.round(count)))),
        f"{name}['count'] must be whole numbers >= 0",
    )
    nodes = count > 0
    require(bool(nodes.any()), f"{name} holds no state with pedestrians")
    for key in keys[:-1]:
        require(bool(np.isfinite(arrays[key][nodes]).all()), f"{name}[{key!r}] is not finite")
    return arrays


def check_state_dict(loaded: Any, expected: dict[str, torch.Tensor], name: str) -> None:
    """``loaded`` has exactly ``expected``'s entries with their shapes and dtypes, finite floating values and
    equal non-floating buffers (index buffers are fixed by the architecture)."""
    require(isinstance(loaded, dict), f"{name} must be a dict of tensors")
    missing, extra = sorted(set(expected) - set(loaded)), sorted(set(loaded) - set(expected))
    require(
        not missing and not extra,
        f"{name} does not match the architecture (missing {missing}, extra {extra})",
    )
    for key, ref in expected.items():
        tensor = loaded[key]
        require(
            isinstance(tensor, torch.Tensor) and tensor.shape == ref.shape and tensor.dtype == ref.dtype,
            f"{name}[{key!r}] must be a {ref.dtype} tensor of shape {tuple(ref.shape)}",
        )
        if ref.is_floating_point():
            require(bool(torch.isfinite(tensor).all()), f"{name}[{key!r}] holds non-finite values")
        else:
            require(torch.equal(tensor.cpu(), ref.cpu()), f"{name}[{key!r}] differs from the architecture's")


def node_stats_entry(stats: Any) -> dict[str, NodeStats]:
    """A file's per-mode (mean, spread) of the training terms per pedestrian."""
    require(
        isinstance(stats, dict) and set(stats) == set(SCORE_MODES),
        f"node_stats must hold {tuple(SCORE_MODES)}",
    )
    out = {}
    for mode in SCORE_MODES:
        float_vector(stats[mode], f"node_stats[{mode!r}]", 2)
        mean, spread = float(stats[mode][0]), float(stats[mode][1])
        require(spread > 0, f"node_stats[{mode!r}] spread must be positive, got {spread}")
        out[mode] = (mean, spread)
    return out


def check_architecture(network: NetworkConfig, state_dict: Any) -> None:
    """The stored weights are those of the stored network options."""
    require(
        isinstance(state_dict, dict) and all(isinstance(k, str) for k in state_dict),
        "state_dict must be a dict",
    )
    couplings = {key.split(".")[1] for key in state_dict if key.startswith("couplings.")}
    depth = network.depth
    require(len(couplings) == 2 * depth, f"state_dict holds {len(couplings)} couplings for depth {depth!r}")
    widths = {
        tuple(v.shape) for k, v in state_dict.items() if k.endswith("mlp.1.weight") and hasattr(v, "shape")
    }
    hidden = network.hidden
    require(
        widths == {(hidden, hidden)},
        f"state_dict's conditioner widths {sorted(widths)} are not hidden={hidden!r}",
    )
    convs = {key.split(".")[4] for key in state_dict if key.startswith("couplings.0.") and ".convs." in key}
    layers = network.conv_layers
    require(len(convs) == layers, f"state_dict holds {len(convs)} GATv2 layers for conv_layers={layers!r}")


def fitted_state_blob(administrator: Any) -> dict[str, Any]:
    """What a fitted administrator's file holds beside its options and weights: the feature normalisation,
    the node statistics, the calibration sums, the thresholds and the fit's summary."""
    return {
        "mean": administrator.mean_.tolist(),
        "std": administrator.std_.tolist(),
        "node_stats": {k: list(v) for k, v in administrator.node_stats_.items()},
        "calibration": {
            split: {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in sums.items()}
            for split, sums in administrator.calibration_.items()
        },
        "threshold": administrator.threshold,
        "exit_threshold": administrator.exit_threshold,
        "fit_info": {k: v for k, v in administrator.fit_info_.items() if isinstance(v, (int, float, str))},
    }


def restore_fitted_state(administrator: Any, blob: Mapping[str, Any]) -> None:
    """Check :func:`fitted_state_blob`'s entries of ``blob`` and set them on ``administrator`` (built from
    the file's options, its weights loaded).

    :raises KeyError, TypeError, ValueError: a missing or malformed entry (the caller names the file).
    """
    width = len(administrator.feature_names)
    administrator.mean_ = float_vector(blob["mean"], "mean", width)
    administrator.std_ = float_vector(blob["std"], "std", width)
    require(bool((administrator.std_ > 0).all()), f"std must be positive, got {administrator.std_.tolist()}")
    administrator.node_stats_ = node_stats_entry(blob["node_stats"])
    calibration = blob["calibration"]
    require(
        isinstance(calibration, dict) and set(calibration) == {"train", "val"},
        "calibration must hold the 'train' and 'val' splits",
    )
    administrator.calibration_ = {
        split: calibration_sums(sums, f"calibration[{split!r}]") for split, sums in calibration.items()
    }
    administrator.threshold = finite_number(blob["threshold"], "threshold")
    administrator.exit_threshold = finite_number(blob["exit_threshold"], "exit_threshold")
    require(administrator.exit_threshold <= administrator.threshold, "exit_threshold must be <= threshold")
    fit_info = blob.get("fit_info", {})
    require(isinstance(fit_info, dict), "fit_info must be a dict")
    administrator.fit_info_ = dict(fit_info)
