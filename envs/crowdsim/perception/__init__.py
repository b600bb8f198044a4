"""Perceived crowds: person detection (noise, misses, clutter, occlusion) and multi-object tracking.

Everything the published numbers assume -- exact positions and velocities of every pedestrian -- replaced by
what a robot's perception would report: :class:`PerceivedCrowd` wraps a crowdsim environment and turns its
true crowd into the tracked crowd, in the same observation space. numpy, scipy and pymunk only (no torch).

* :mod:`~crowdsim.perception.detector` -- :class:`ParametricDetector` (:mod:`~crowdsim.perception.parametric`)
  and the ray-cast :class:`LidarDetector` (:mod:`~crowdsim.perception.lidar`, casting with
  :mod:`~crowdsim.perception.raycast`, clustering with :mod:`~crowdsim.perception.clustering`);
* :mod:`~crowdsim.perception.tracker` -- :class:`MultiObjectTracker` (Kalman + Hungarian);
* :mod:`~crowdsim.perception.presets` -- the named levels (``none``, ``ideal``, ``paper``, ``harsh``, ``lidar``);
* :mod:`~crowdsim.perception.wrapper` -- the gymnasium wrapper, its steps fused into one kernel call by
  :mod:`~crowdsim.perception.fused`; what it reports, :class:`PerceptionInfo`, in
  :mod:`~crowdsim.perception.info`;
* :mod:`~crowdsim.perception.rollout` -- batched evaluation of a policy under perception.
"""

from crowdsim.perception.detector import Detections, LidarDetector, ParametricDetector
from crowdsim.perception.presets import PRESETS, PerceptionConfig, perception_config
from crowdsim.perception.rollout import perceived_rollout
from crowdsim.perception.tracker import MultiObjectTracker, TrackerConfig, Tracks
from crowdsim.perception.wrapper import PerceivedCrowd, PerceptionInfo

__all__ = [
    "PRESETS",
    "Detections",
    "LidarDetector",
    "MultiObjectTracker",
    "ParametricDetector",
    "PerceivedCrowd",
    "PerceptionConfig",
    "PerceptionInfo",
    "TrackerConfig",
    "Tracks",
    "perceived_rollout",
    "perception_config",
]
