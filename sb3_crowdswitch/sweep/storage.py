"""The sweep's storage: files keyed by a hash of the inputs that produced them, loaded without unpickling.

An entry is a JSON document and a list of episodes in one checksummed ``.npz`` of plain arrays (read with
``allow_pickle=False``); models are :mod:`~sb3_crowdswitch.model_files` files and administrators their own
checksummed files.  Writes are atomic (a temporary file renamed into place), so workers on several
machines can share one storage directory and an interrupted sweep never leaves half an entry behind.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from crowdsim.rollout import Episode
from sb3_crowdswitch.model_files import content_digest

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


class Cache:
    """Files keyed by a hash of the inputs that produced them."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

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


#: the layout of entries written now: each episode field packed into one array across episodes (see
#: :func:`save_entry`); entries without a layout (one array per episode and field) are still read
ENTRY_LAYOUT = 2


def _episode_fields(episode: Episode) -> list[tuple[str, np.ndarray]]:
    """The arrays of one episode by their field names (``extras/...`` and ``observations/...`` for dicts)."""
    fields = [(name, np.asarray(getattr(episode, name))) for name in EPISODE_ARRAYS]
    if episode.actions is not None:
        fields.append(("actions", np.asarray(episode.actions)))
    for group in ("extras", "observations"):
        fields += [
            (f"{group}/{name}", np.asarray(value)) for name, value in (getattr(episode, group) or {}).items()
        ]
    return fields


def _pack(episodes: list[Episode]) -> tuple[dict[str, np.ndarray], list[str]]:
    """Each field's arrays of every episode as one flat array per (field, dtype, ndim) group, with their
    shapes and episode numbers beside it: a few dozen arrays whatever the number of episodes (a zip member
    per episode and field made reading an entry cost ~0.1 ms per array)."""
    groups: dict[str, list[tuple[int, np.ndarray]]] = {}
    for i, episode in enumerate(episodes):
        for name, value in _episode_fields(episode):
            groups.setdefault(f"{name}|{value.dtype.str}|{value.ndim}", []).append((i, value))
    arrays: dict[str, np.ndarray] = {}
    for group, items in groups.items():
        arrays[group] = np.concatenate([value.ravel() for _, value in items])
        ndim = items[0][1].ndim
        arrays[group + "#shapes"] = np.array([value.shape for _, value in items], np.int64).reshape(-1, ndim)
        arrays[group + "#episodes"] = np.array([i for i, _ in items], np.int64)
    return arrays, sorted(groups)


def _unpack(arrays: dict[str, np.ndarray], groups: list[str], n_episodes: int) -> list[dict[str, np.ndarray]]:
    """Per episode, its arrays by field name (the inverse of :func:`_pack`)."""
    fields: list[dict[str, np.ndarray]] = [{} for _ in range(n_episodes)]
    for group in groups:
        name = group.split("|", 1)[0]
        flat, shapes, owners = arrays[group], arrays[group + "#shapes"], arrays[group + "#episodes"]
        ends = np.cumsum(shapes.prod(axis=1), dtype=np.int64)  # a scalar's empty shape has 1 element
        total = int(ends[-1]) if len(ends) else 0
        if (
            total != flat.size
            or len(owners) != len(shapes)
            or not ((owners >= 0) & (owners < n_episodes)).all()
        ):
            raise ValueError(f"packed field {group!r} does not match its shapes and episodes")
        for owner, shape, end, start in zip(owners, shapes, ends, np.r_[0, ends[:-1]], strict=True):
            fields[int(owner)][name] = flat[start:end].reshape(tuple(shape))
    return fields


def save_entry(path: Path, document: Any, episodes: list[Episode]) -> None:
    """A JSON document and episodes as one ``.npz`` of plain arrays (no object arrays, so no pickle), with a
    checksum of its content."""
    arrays, groups = _pack(episodes)
    index = [
        {
            "case_seed": int(episode.case_seed),
            "outcome": str(episode.outcome),
            "time": float(episode.time),
            "dt": float(episode.dt),
            "extras": sorted(episode.extras),
            "observations": None if episode.observations is None else sorted(episode.observations),
            "actions": episode.actions is not None,
        }
        for episode in episodes
    ]
    entry = {"layout": ENTRY_LAYOUT, "groups": groups, "document": plain(document), "episodes": index}
    text = json.dumps(entry)
    arrays["entry"] = np.array(text)
    arrays["sha256"] = np.array(content_digest(text, arrays))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)  # atomic: an interrupted run never leaves a half-written cache entry


def load_entry(path: Path) -> tuple[Any, list[Episode]]:
    """What :func:`save_entry` wrote (either layout); a damaged or foreign file is a ValueError naming it."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        checksum = str(arrays.pop("sha256"))
        text = str(arrays["entry"])
        if content_digest(text, arrays) != checksum:
            raise ValueError("its checksum does not match its content")
        entry = json.loads(text)
        metas = entry["episodes"]
        if entry.get("layout") == ENTRY_LAYOUT:
            fields = _unpack(arrays, entry["groups"], len(metas))
        else:  # the first layout: one array per episode and field, named "<episode>/<field>"
            fields = [{} for _ in metas]
            for key, value in arrays.items():
                if "/" in key:
                    episode, name = key.split("/", 1)
                    fields[int(episode)][name] = value
        episodes = []
        for meta, arrays_of in zip(metas, fields, strict=True):
            observations = meta["observations"]
            episodes.append(
                Episode(
                    case_seed=int(meta["case_seed"]),
                    outcome=str(meta["outcome"]),
                    time=float(meta["time"]),
                    dt=float(meta["dt"]),
                    **{name: arrays_of[name] for name in EPISODE_ARRAYS},
                    extras={name: arrays_of[f"extras/{name}"] for name in meta["extras"]},
                    actions=arrays_of["actions"] if meta["actions"] else None,
                    observations=None
                    if observations is None
                    else {name: arrays_of[f"observations/{name}"] for name in observations},
                )
            )
    except (OSError, ValueError, KeyError, IndexError, TypeError, zipfile.BadZipFile, EOFError) as error:
        raise ValueError(
            f"cache file {str(path)!r} is damaged or foreign ({error}); delete it to recompute"
        ) from None
    return entry["document"], episodes


def file_sha256(path: str | Path) -> str:
    """The SHA-256 hex digest of a file's bytes: what names a model or administrator file in a cache key."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_json(path: Path) -> Any:
    """A JSON cache file; a damaged one is a ValueError naming it."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"cache file {str(path)!r} is damaged ({error}); delete it to recompute") from None


def write_json(path: Path, document: Any) -> None:
    """``document`` as JSON at ``path``, atomically (JSON-ready values; NaN and inf become null)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(jsonable(document), indent=2))
    tmp.replace(path)


def plain(value: Any) -> Any:
    """JSON-ready copy: numpy scalars as Python numbers, NaN kept (``json`` writes it as ``NaN``)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def jsonable(value: Any) -> Any:
    """Strict-JSON copy: NaN and infinities become ``null``."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, float | np.floating):
        value = float(value)
        return None if value != value or value in (float("inf"), float("-inf")) else value
    if isinstance(value, np.integer):
        return int(value)
    return value
