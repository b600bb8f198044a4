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
    text = json.dumps({"document": plain(document), "episodes": index})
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
