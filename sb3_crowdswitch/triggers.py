"""Action-conditioned switching triggers: is the action the learned policy proposes about to hit someone?

A trigger is a callable ``trigger(observation_batch, actions) -> (B,) bool`` (True: hand the row to the
fallback), computed only from the crowd observation (:mod:`crowdsim.observation`'s goal frame: the robot at
the origin, x towards the goal) and the proposed actions of any policy -- no simulator state, no policy
internals.  A shield ORs it with its administrator's decision.

:class:`ClearanceTrigger` holds the proposed velocity for a short horizon and lets every pedestrian walk on
at its observed velocity (the constant-velocity prediction CrowdNav's own value networks use): the row
triggers when the predicted minimum clearance (centre distance minus the radii) falls below a margin within
the horizon -- equivalently, when the predicted time to contact at that margin is shorter than the horizon.
Static obstacle edges, where the observation has them, are checked against the robot's straight path.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from crowdsim.actions import limit_norm
from crowdsim.observation import HumanColumn, RobotColumn
from sb3_crowdswitch.flows.data import obstacle_distances

__all__ = [
    "TRIGGER_KINDS",
    "ClearanceTrigger",
    "NeverSwitch",
    "ObstacleTrigger",
    "SwitchTrigger",
    "make_triggers",
    "predicted_clearance",
]


class SwitchTrigger(Protocol):
    """What a shield calls each step: True where the row must go to the fallback."""

    def __call__(self, observation: Mapping[str, np.ndarray], actions: np.ndarray) -> np.ndarray: ...


def _robot_velocity(robot: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(B, 2) goal-frame velocity the env executes for ``actions``: norm-limited, times ``v_pref``."""
    return limit_norm(actions) * robot[:, RobotColumn.V_PREF, None]


def _human_clearance(obs: Mapping[str, np.ndarray], velocity: np.ndarray, horizon: float) -> np.ndarray:
    """(B, n) minimum clearance to each pedestrian over ``[0, horizon]`` (exact for straight motion)."""
    humans = np.asarray(obs["humans"], dtype=np.float64)
    real = np.asarray(obs["mask"], dtype=np.float64) > 0.5
    position = humans[..., [HumanColumn.PX, HumanColumn.PY]]
    relative = humans[..., [HumanColumn.VX, HumanColumn.VY]] - velocity[:, None, :]
    speed2 = (relative**2).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        closest = np.clip(-(position * relative).sum(axis=-1) / np.where(speed2 > 0, speed2, 1.0), 0, horizon)
    gap = np.hypot(*np.moveaxis(position + closest[..., None] * relative, -1, 0))
    return np.where(real, gap - humans[..., HumanColumn.RADIUS_SUM], np.inf)


def _obstacle_clearance(
    obs: Mapping[str, np.ndarray], velocity: np.ndarray, horizon: float, samples: int
) -> np.ndarray:
    """(B,) smallest distance from the robot's disc to a real obstacle edge along its path (inf: none)."""
    if "obstacles" not in obs:
        return np.full(len(velocity), np.inf)
    edges = np.asarray(obs["obstacles"], dtype=np.float64)
    real = np.asarray(obs["obstacle_mask"], dtype=np.float64) > 0.5
    times = np.linspace(0.0, horizon, samples)
    points = times[None, :, None] * velocity[:, None, :]  # (B, K, 2)
    start = edges[:, None, :, :2]  # (B, 1, E, 2)
    direction = edges[:, None, :, 2:] - start
    length2 = (direction**2).sum(axis=-1)
    offset = points[:, :, None, :] - start  # (B, K, E, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        along = np.clip((offset * direction).sum(axis=-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    gap = np.hypot(*np.moveaxis(offset - along[..., None] * direction, -1, 0))  # (B, K, E)
    gap = np.where(real[:, None, :], gap, np.inf).min(axis=(1, 2), initial=np.inf)
    return gap - np.asarray(obs["robot"], dtype=np.float64)[:, RobotColumn.RADIUS]


def predicted_clearance(
    observation: Mapping[str, np.ndarray],
    actions: np.ndarray,
    horizon: float,
    sensing_radius: float | None = None,
    obstacle_samples: int = 9,
) -> np.ndarray:
    """(B,) smallest predicted clearance (m) of the robot executing ``actions`` for ``horizon`` seconds.

    Pedestrians keep their observed velocities; a negative value is a predicted contact (or a present one).
    Padded rows and pedestrians beyond ``sensing_radius`` (centre distance, m; None: all) are ignored; a row
    without anyone in range is ``inf``; a row with a non-finite entry is NaN.

    :param observation: a batched crowd observation (``robot`` (B, 6), ``humans`` (B, n, 7), ``mask`` (B, n),
        optionally ``obstacles`` / ``obstacle_mask``).
    :param actions: (B, 2) proposed actions (``(vx, vy) / v_pref`` in the goal frame).
    :param horizon: prediction horizon (s), >= 0.
    :param sensing_radius: only pedestrians within this distance count.
    :param obstacle_samples: points along the path checked against obstacle edges.
    """
    robot = np.asarray(observation["robot"], dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if robot.ndim != 2 or actions.shape != (len(robot), 2):
        raise ValueError(
            f"expected a batched observation and (B, 2) actions, got robot {robot.shape}, actions {actions.shape}"
        )
    velocity = _robot_velocity(robot, np.where(np.isfinite(actions), actions, 0.0))
    per_human = _human_clearance(observation, velocity, horizon)
    if sensing_radius is not None:
        distance = np.asarray(observation["humans"], dtype=np.float64)[..., HumanColumn.DISTANCE]
        per_human = np.where(distance <= sensing_radius, per_human, np.inf)
    clearance = np.minimum(
        per_human.min(axis=1, initial=np.inf),
        _obstacle_clearance(observation, velocity, horizon, obstacle_samples),
    )
    broken = ~np.isfinite(actions).all(axis=1) | ~np.isfinite(robot).all(axis=1)
    humans = np.asarray(observation["humans"], dtype=np.float64)
    broken |= ~np.where(np.asarray(observation["mask"])[..., None] > 0.5, np.isfinite(humans), True).all(
        axis=(1, 2)
    )
    return np.where(broken, np.nan, clearance)


class ClearanceTrigger:
    """
    Triggers where the proposed action, held for ``horizon`` seconds against constant-velocity pedestrians,
    leaves less than ``margin`` metres of clearance (a predicted time to contact below ``horizon``).  Fails
    safe: a row with a non-finite observation or action triggers.

    :param horizon: prediction horizon (s); 0 checks only the present overlap.
    :param margin: required clearance (m) between the robot's and a pedestrian's discs (or an obstacle edge).
    :param sensing_radius: only pedestrians within this centre distance (m) count (None: all observed).
    """

    def __init__(
        self, horizon: float = 1.0, margin: float = 0.05, sensing_radius: float | None = None
    ) -> None:
        for name, value in (("horizon", horizon), ("margin", margin)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if sensing_radius is not None and not (math.isfinite(sensing_radius) and sensing_radius > 0):
            raise ValueError(f"sensing_radius must be a positive distance or None, got {sensing_radius!r}")
        self.horizon = float(horizon)
        self.margin = float(margin)
        self.sensing_radius = None if sensing_radius is None else float(sensing_radius)

    def clearance(self, observation: Mapping[str, np.ndarray], actions: np.ndarray) -> np.ndarray:
        """(B,) predicted minimum clearance (m) over the horizon (:func:`predicted_clearance`)."""
        return predicted_clearance(observation, actions, self.horizon, self.sensing_radius)

    def __call__(self, observation: Mapping[str, np.ndarray], actions: np.ndarray) -> np.ndarray:
        clearance = self.clearance(observation, actions)
        with np.errstate(invalid="ignore"):
            return ~(clearance >= self.margin)  # NaN (broken row) triggers

    def __repr__(self) -> str:
        return (
            f"ClearanceTrigger(horizon={self.horizon}, margin={self.margin}, "
            f"sensing_radius={self.sensing_radius})"
        )


class ObstacleTrigger:
    """
    Triggers wherever a real static obstacle edge lies within ``radius`` of the robot, whatever the action:
    the crowds a learned policy was trained on had no walls or pillars, so near them the fallback drives (the
    flow administrators' ``obstacle_score`` rule, without the flow).  A non-finite edge triggers (fail safe).

    :param radius: distance (m) from the robot's centre to the nearest edge point.
    """

    def __init__(self, radius: float = 4.0) -> None:
        if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius must be a finite distance >= 0, got {radius!r}")
        self.radius = float(radius)

    def __call__(self, observation: Mapping[str, np.ndarray], actions: np.ndarray) -> np.ndarray:
        gap = obstacle_distances(observation, len(np.asarray(observation["robot"])))
        with np.errstate(invalid="ignore"):
            return ~(gap > self.radius)  # NaN (broken edge) triggers

    def __repr__(self) -> str:
        return f"ObstacleTrigger(radius={self.radius})"


#: trigger kinds a recipe may name (``zoo/hyperparams/flow.yml``), each with its keyword arguments
TRIGGER_KINDS = {"clearance": ClearanceTrigger, "obstacle": ObstacleTrigger}


def make_triggers(specs: list[Mapping[str, object]]) -> list[SwitchTrigger]:
    """Triggers from a recipe's plain list, e.g. ``[{kind: clearance, horizon: 1.0, margin: 0.15},
    {kind: obstacle, radius: 4.0}]``; only the kinds of :data:`TRIGGER_KINDS` (nothing is imported by name).

    :raises ValueError: an unknown kind, a missing kind or a bad argument.
    """
    if isinstance(specs, Mapping) or not isinstance(specs, (list, tuple)):
        raise TypeError(f"triggers must be a list of {{kind: ..., ...}} entries, got {type(specs).__name__}")
    triggers = []
    for spec in specs:
        if not isinstance(spec, Mapping) or "kind" not in spec:
            raise ValueError(f"a trigger entry needs a 'kind' (one of {sorted(TRIGGER_KINDS)}), got {spec!r}")
        options = {k: v for k, v in spec.items() if k != "kind"}
        kind = TRIGGER_KINDS.get(spec["kind"])
        if kind is None:
            raise ValueError(f"unknown trigger kind {spec['kind']!r}; known: {sorted(TRIGGER_KINDS)}")
        try:
            triggers.append(kind(**options))
        except TypeError as err:
            raise ValueError(f"trigger {spec['kind']!r}: {err}") from None
    return triggers


class NeverSwitch:
    """An administrator that finds every state familiar, for a shield whose triggers alone decide
    (``SwitchingPolicy(model, NeverSwitch(), triggers=...)``); ``min_dwell`` is how long a triggered row stays
    on the fallback."""

    threshold = 0.0
    exit_threshold = 0.0

    def __init__(self, min_dwell: int = 1) -> None:
        if int(min_dwell) < 1:
            raise ValueError(f"min_dwell must be >= 1, got {min_dwell}")
        self.min_dwell = int(min_dwell)

    def score(self, observation: Any):
        humans = np.asarray(observation["humans"])
        return np.float64(-np.inf) if humans.ndim == 2 else np.full(len(humans), -np.inf)
