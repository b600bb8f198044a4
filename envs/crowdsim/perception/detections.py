"""What a detector reports -- :class:`Detections` -- and what the detectors share: their settings'
checks and the normals their noise is drawn from.

A detection's ``source`` is the index of the pedestrian it came from, or -1 for clutter; it is bookkeeping
for ``info["perception"]`` and never reaches the tracker or the observation.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from crowdsim.compiled import compiled

#: the draws of a part that draws nothing (the kernels only read them)
_NO_DRAWS = np.zeros(0)


class Detections(NamedTuple):
    """One frame of detections in the world frame."""

    positions: np.ndarray  # (K, 2)
    sources: np.ndarray  # (K,) index of the true pedestrian, -1 for clutter

    @staticmethod
    def empty() -> Detections:
        return Detections(np.zeros((0, 2)), np.zeros(0, dtype=np.int64))


class Detector:
    """What :class:`~crowdsim.perception.wrapper.PerceivedCrowd` calls on a detector; a detector defines
    ``_frame`` (the arguments of :meth:`detect`, the heading a float) returning positions and sources."""

    def start(self, rng: np.random.Generator, robot_position: np.ndarray, heading: float) -> np.ndarray:
        """This episode's persistent clutter sites (world frame, (S, 2)); none unless the detector draws some."""
        return np.zeros((0, 2))

    def detect(
        self,
        rng: np.random.Generator,
        robot_position: np.ndarray,
        heading: float,
        human_positions: np.ndarray,
        sites: np.ndarray,
        world=None,
    ) -> Detections:
        """One frame of detections.

        :param rng: the perception's generator (all randomness is drawn from it).
        :param robot_position: (2,) sensor position (world frame).
        :param heading: sensor heading (rad).
        :param human_positions: (n, 2) true pedestrian positions.
        :param sites: (S, 2) this episode's persistent clutter sites (from :meth:`start`).
        :param world: the pymunk world, whose agent 0 is the robot (the LiDAR casts in it).
        """
        return Detections(*self._frame(rng, robot_position, float(heading), human_positions, sites, world))

    def _frame(self, rng, robot_position, heading, human_positions, sites, world) -> tuple:
        raise NotImplementedError


def _check_probability(name: str, value: float) -> float:
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
    return value


def _check_non_negative(name: str, value: float) -> float:
    value = float(value)
    if not value >= 0.0:  # also refuses NaN
        raise ValueError(f"{name} must be >= 0, got {value}")
    return value


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not value > 0.0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value


def _check_fov(fov_deg: float) -> float:
    fov_deg = float(fov_deg)
    if not 0.0 < fov_deg <= 360.0:
        raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg}")
    return fov_deg


@compiled
def _box_muller(u1, u2) -> tuple[float, float]:
    """Two independent standard normals from two uniforms in [0, 1) (1 - u1 lies in (0, 1]: no log(0))."""
    radius = math.sqrt(-2.0 * math.log1p(-u1))
    angle = 2.0 * np.pi * u2
    return radius * math.cos(angle), radius * math.sin(angle)
