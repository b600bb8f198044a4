"""Person detectors: what a robot's perception reports each step, from the world's true state.

Two models, both seeded and deterministic: all draws come from the numpy generator passed in, through its
public methods, in a fixed number of vectorised calls per frame; the kernels only read the arrays drawn.
This module gathers them under one import path; each lives in its own module:

* :mod:`~crowdsim.perception.parametric` -- :class:`ParametricDetector`, noise, misses and clutter
  around the true positions;
* :mod:`~crowdsim.perception.lidar` -- :class:`LidarDetector`, a planar laser scanner whose rays are cast
  in the world (:mod:`~crowdsim.perception.raycast`) and whose returns are clustered into people
  (:mod:`~crowdsim.perception.clustering`);
* :mod:`~crowdsim.perception.detections` -- :class:`Detections`, what both report.
"""

from crowdsim.perception.detections import _NO_DRAWS, Detections, Detector
from crowdsim.perception.lidar import _RAY_START_MARGIN, LidarDetector, lidar_draws, lidar_frame
from crowdsim.perception.parametric import ParametricDetector, in_view, parametric_draws, parametric_frame
from crowdsim.perception.raycast import (
    _SENSOR_FILTER,
    NO_OBSTACLES,
    ObstacleGeometry,
    _cast,
    obstacle_geometry,
)

__all__ = [
    "NO_OBSTACLES",
    "_NO_DRAWS",
    "_RAY_START_MARGIN",
    "_SENSOR_FILTER",
    "Detections",
    "Detector",
    "LidarDetector",
    "ObstacleGeometry",
    "ParametricDetector",
    "_cast",
    "in_view",
    "lidar_draws",
    "lidar_frame",
    "obstacle_geometry",
    "parametric_draws",
    "parametric_frame",
]
