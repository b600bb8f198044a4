"""What perception did in a step, as ``info["perception"]`` reports it: :class:`PerceptionInfo`."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from crowdsim.compiled import compiled
from crowdsim.perception.detections import Detections
from crowdsim.perception.tracker import Tracks


@dataclass(frozen=True, eq=False)
class PerceptionInfo:
    """What perception did this step (world frame), in ``info["perception"]``.

    ``missed`` counts true pedestrians no confirmed track follows; ``false_tracks`` counts confirmed tracks
    whose last detection was clutter.
    """

    detections: np.ndarray  # (K, 2)
    detection_sources: np.ndarray  # (K,) pedestrian index, -1 for clutter
    track_ids: np.ndarray  # (N,)
    track_positions: np.ndarray  # (N, 2)
    track_velocities: np.ndarray  # (N, 2)
    track_sources: np.ndarray  # (N,)
    missed: int
    false_tracks: int

    def __eq__(self, other: object) -> bool:
        # value equality over the arrays (gymnasium's checker compares infos of identical resets)
        if not isinstance(other, PerceptionInfo):
            return NotImplemented
        return all(np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))

    __hash__ = None

    @classmethod
    def _packed(cls, packed, k, missed, false_tracks) -> PerceptionInfo:
        """An instance whose arrays are unpacked on first read from the fused kernel's one int64 array
        (see :func:`~crowdsim.perception.fused._pack`: the K detections then the confirmed tracks' [px, py,
        vx, vy] as float64 bits, then the detections' sources, the tracks' ids and their sources): a step
        pays for one array, not six, and reading any field gives every field as fresh arrays, as a built
        instance holds them.  Made without the frozen dataclass's ``__init__`` (a ``object.__setattr__``
        per field, a noticeable share of a perceived step)."""
        info = object.__new__(cls)
        fields = info.__dict__
        fields["_arrays"], fields["missed"], fields["false_tracks"] = (packed, k), missed, false_tracks
        return info

    @classmethod
    def _of(cls, detections, detection_sources, track_ids, track_positions, track_velocities, track_sources,
            missed, false_tracks) -> PerceptionInfo:  # fmt: skip
        """An instance from the field values, without the frozen dataclass's ``__init__``."""
        info = object.__new__(cls)
        info.__dict__.update(
            detections=detections,
            detection_sources=detection_sources,
            track_ids=track_ids,
            track_positions=track_positions,
            track_velocities=track_velocities,
            track_sources=track_sources,
            missed=missed,
            false_tracks=false_tracks,
        )
        return info

    def __getattr__(self, name: str):
        # called only for attributes not set: the array fields of a packed instance, on first read
        arrays = self.__dict__.get("_arrays") if name in _ARRAY_FIELDS else None
        if arrays is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        packed, k = arrays
        c = (len(packed) - 3 * k) // 6
        floats, ints = packed[: 2 * k + 4 * c].view(np.float64), packed[2 * k + 4 * c :]
        motion = floats[2 * k :].reshape(c, 4)
        self.__dict__.update(
            detections=floats[: 2 * k].reshape(k, 2).copy(),
            detection_sources=ints[:k].copy(),
            track_ids=ints[k : k + c].copy(),
            track_positions=motion[:, :2].copy(),
            track_velocities=motion[:, 2:].copy(),
            track_sources=ints[k + c :].copy(),
        )
        del self.__dict__["_arrays"]
        return self.__dict__[name]

    @property
    def n_detections(self) -> int:
        return len(self.detections)

    @property
    def n_tracks(self) -> int:
        return len(self.track_ids)


_ARRAY_FIELDS = frozenset(
    ("detections", "detection_sources", "track_ids", "track_positions", "track_velocities", "track_sources")
)


def _truth_tracks(state: dict) -> tuple[Detections, Tracks]:
    n = len(state["human_positions"])
    index = np.arange(n)
    detections = Detections(state["human_positions"].copy(), index)
    tracks = Tracks(
        index, state["human_positions"].copy(), state["human_velocities"].copy(), np.zeros(n, np.int64), index
    )
    return detections, tracks


def _info(detections: Detections, tracks: Tracks, n_humans: int) -> PerceptionInfo:
    missed, false_tracks = _track_counts(tracks.sources, n_humans)
    return PerceptionInfo(
        detections=detections.positions,
        detection_sources=detections.sources,
        track_ids=tracks.ids,
        track_positions=tracks.positions,
        track_velocities=tracks.velocities,
        track_sources=tracks.sources,
        missed=missed,
        false_tracks=false_tracks,
    )


@compiled
def _track_counts(sources, n_humans) -> tuple[int, int]:
    """(pedestrians no track follows, tracks whose last detection was clutter) from the tracks' sources."""
    followed = np.zeros(n_humans, dtype=np.bool_)
    false_tracks = 0
    for source in sources:
        if source < 0:
            false_tracks += 1
        elif source < n_humans:
            followed[source] = True
    return n_humans - followed.sum(), false_tracks
