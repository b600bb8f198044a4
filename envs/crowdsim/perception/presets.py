"""Named perception levels: a detector model and the tracker's settings behind each.

* ``none`` -- the simulator's truth (positions and velocities), the setting of every published number;
* ``ideal`` -- a perfect detector (every pedestrian, exact positions, no clutter) through the tracker: what
  tracking alone costs (the first frames before a track is confirmed, velocities estimated);
* ``paper`` -- a deployed 2-D LiDAR person detector in the spirit of the paper's real robot (Section VI:
  DR-SPAAM on a 2-D LiDAR, up to 12 detections for 5 people): 10 cm noise, 10 % misses, 270 degrees of
  view to 8 m, one false positive per frame and four persistent clutter sites;
* ``harsh`` -- a poor detector: 25 cm noise, 30 % misses, 180 degrees to 6 m, three false positives per
  frame, six clutter sites;
* ``lidar`` -- the ray-cast LiDAR of :class:`~crowdsim.perception.detector.LidarDetector` (occlusion and
  clutter from the geometry) through the tracker.

The numbers of ``paper`` are our reading of the paper's description, not values it reports.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

from crowdsim.perception.detector import LidarDetector, ParametricDetector
from crowdsim.perception.tracker import TrackerConfig


@dataclass(frozen=True)
class PerceptionConfig:
    """A detector and the tracker behind it; ``detector=None`` means the simulator's truth.

    :param detector: :class:`ParametricDetector`, :class:`LidarDetector` or None (ground truth).
    :param tracker: the tracker's settings (its ``dt`` is set from the environment by the wrapper).
    :param track_radius: radius reported for every tracked pedestrian (m): a detector measures no radius.
    :param warmup_frames: frames perceived at reset, before the first observation, as a robot watching
        the scene before it sets off; None: ``birth_hits - 1``, so that pedestrians seen in every frame are
        confirmed tracks in the first observation (in the simulator everybody stands still at reset).
    """

    detector: ParametricDetector | LidarDetector | None = None
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    track_radius: float = 0.3
    warmup_frames: int | None = None

    def __post_init__(self) -> None:
        if not self.track_radius > 0:
            raise ValueError(f"track_radius must be > 0, got {self.track_radius}")
        if self.warmup_frames is not None and (
            int(self.warmup_frames) != self.warmup_frames or self.warmup_frames < 0
        ):
            raise ValueError(f"warmup_frames must be None or an integer >= 0, got {self.warmup_frames!r}")

    @property
    def warmup(self) -> int:
        """Frames perceived at reset before the first observation."""
        return self.tracker.birth_hits - 1 if self.warmup_frames is None else int(self.warmup_frames)

    @property
    def is_truth(self) -> bool:
        return self.detector is None

    def with_params(self, **params) -> PerceptionConfig:
        """A copy with detector, tracker or ``track_radius`` fields replaced by name."""
        if not params:
            return self
        if self.detector is None:
            raise ValueError(
                f"level 'none' is the simulator's truth and takes no parameters, got {sorted(params)}"
            )
        names = {
            "detector": {f.name for f in fields(self.detector)},
            "tracker": {f.name for f in fields(TrackerConfig)} - {"dt"},
        }
        own = {"track_radius", "warmup_frames"}
        unknown = set(params) - names["detector"] - names["tracker"] - own
        if unknown:
            raise ValueError(
                f"unknown perception parameter(s) {sorted(unknown)}; the {type(self.detector).__name__} takes "
                f"{sorted(names['detector'])}, the tracker {sorted(names['tracker'])}, and {sorted(own)}"
            )
        detector = replace(self.detector, **{k: v for k, v in params.items() if k in names["detector"]})
        tracker = replace(self.tracker, **{k: v for k, v in params.items() if k in names["tracker"]})
        return replace(self, detector=detector, tracker=tracker, **{k: params[k] for k in own & set(params)})


def _confirming(measurement_std: float) -> TrackerConfig:
    """The tracker of the detecting levels: three hits confirm a track, four misses drop it.

    :param measurement_std: the detector's position noise (m), as the tracker models it.
    """
    return TrackerConfig(measurement_std=measurement_std, birth_hits=3, death_misses=4)


def _parametric(std, miss_prob, clutter_rate, sites, site_prob, max_range, fov_deg) -> PerceptionConfig:
    """A :class:`ParametricDetector` level (its fields in order, ``std`` its ``position_std``), tracked by
    :func:`_confirming` with the detector's own noise."""
    detector = ParametricDetector(std, miss_prob, clutter_rate, sites, site_prob, max_range, fov_deg)
    return PerceptionConfig(detector, _confirming(std))


PRESETS: dict[str, PerceptionConfig] = {
    "none": PerceptionConfig(),
    "ideal": PerceptionConfig(ParametricDetector(), TrackerConfig(measurement_std=0.05)),
    # std, misses, clutter per frame, clutter sites, their firing probability, range, field of view
    "paper": _parametric(0.1, 0.1, 1.0, 4, 0.5, 8.0, 270.0),
    "harsh": _parametric(0.25, 0.3, 3.0, 6, 0.6, 6.0, 180.0),
    "lidar": PerceptionConfig(
        LidarDetector(n_rays=360, max_range=10.0, fov_deg=270.0, range_std=0.02), _confirming(0.1)
    ),
}


def perception_config(level: str | PerceptionConfig = "paper", **params) -> PerceptionConfig:
    """The named level (or a config) with ``params`` overriding its detector / tracker fields."""
    if isinstance(level, PerceptionConfig):
        return level.with_params(**params)
    if not isinstance(level, str):
        raise TypeError(f"level must be a preset name or a PerceptionConfig, got {type(level).__name__}")
    if level not in PRESETS:
        raise ValueError(f"unknown perception level {level!r}; known: {sorted(PRESETS)}")
    return PRESETS[level].with_params(**params)
