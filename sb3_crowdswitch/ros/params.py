"""The node's parameters: one record with a default, a type and a check per ROS parameter.

The node declares every field of :class:`NodeParams` as a ROS parameter of the same name (so they come
from ``--ros-args --params-file FILE``, ``-p name:=value`` or a launch file) and builds this record from
them; a bad value is refused with a ``ValueError`` that names the parameter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

DRIVES = ("holonomic", "unicycle")
TRIGGERS = ("timer", "input")
#: the message type of ``cmd_vel``: ``twist_stamped`` for controllers that take only stamped commands
CMD_VEL_TYPES = ("twist", "twist_stamped")
#: QoS of the sensor subscriptions (``odom``, ``pedestrians``); best effort also hears best-effort drivers
SENSOR_QOS = ("reliable", "best_effort")
#: the string parameters with a fixed set of values, and those that name a frame (never empty)
_CHOICES = {"drive": DRIVES, "trigger": TRIGGERS, "cmd_vel_type": CMD_VEL_TYPES, "sensor_qos": SENSOR_QOS}
_FRAMES = ("frame_id", "base_frame_id")


@dataclass(frozen=True)
class NodeParams:
    """Parameters of :class:`~sb3_crowdswitch.ros.node.CrowdSwitchNode`."""

    #: the learned policy: an AWAC model file (``.safetensors``), or ``orca`` / ``linear``
    model: str = ""
    #: the path of a saved FlowAdministrator or FlowEnsemble file
    administrator: str = ""
    #: the frame of odometry poses, goals and pedestrians (e.g. ``odom`` or ``map``)
    frame_id: str = "odom"
    #: decisions per second (the paper's robot: 4 Hz)
    rate_hz: float = 4.0
    #: ``timer``: decide on each tick of ``rate_hz``; ``input``: as soon as fresh odometry and pedestrians arrived
    trigger: str = "timer"
    #: seconds after which odometry or pedestrians count as stale (the robot stops)
    input_timeout: float = 0.5
    #: robot radius, m
    robot_radius: float = 0.3
    #: radius given to every pedestrian (a PoseArray carries none), m
    human_radius: float = 0.3
    #: the robot's preferred (and maximum) speed, m/s
    v_pref: float = 1.0
    #: the robot stops once its centre is this close to the goal, m
    goal_tolerance: float = 0.3
    #: ``holonomic`` (cmd_vel linear x and y) or ``unicycle`` (linear x and angular z)
    drive: str = "holonomic"
    #: yaw-rate limit of the unicycle drive, rad/s
    max_angular_speed: float = 1.5
    #: largest distance between a pedestrian track's prediction and a detection to match them, m
    track_gate: float = 1.0
    #: seconds a pedestrian track survives without a detection
    track_max_age: float = 1.0
    #: ``reliable`` (depth 10) or ``best_effort`` (ROS 2's sensor-data profile) for ``odom`` and ``pedestrians``:
    #: a reliable subscription never connects to a best-effort publisher, as many sensor drivers are
    sensor_qos: str = "reliable"
    #: ``twist`` (geometry_msgs/Twist) or ``twist_stamped`` (geometry_msgs/TwistStamped, stamped when sent, in
    #: ``base_frame_id``): Jazzy's ros2_control diff_drive_controller, for one, takes only stamped commands
    cmd_vel_type: str = "twist"
    #: the robot's body frame, the header frame of a stamped ``cmd_vel``
    base_frame_id: str = "base_link"

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if field.type == "str" and not isinstance(value, str):
                raise TypeError(f"parameter {field.name!r} must be a string, got {value!r}")
            if field.type == "float":
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise TypeError(f"parameter {field.name!r} must be a number, got {value!r}")
                if not (math.isfinite(value) and value > 0):
                    raise ValueError(
                        f"parameter {field.name!r} must be a positive finite number, got {value}"
                    )
                object.__setattr__(self, field.name, float(value))
        for name in _FRAMES:
            if not getattr(self, name):
                raise ValueError(f"parameter {name!r} must not be empty")
        for name, choices in _CHOICES.items():
            if getattr(self, name) not in choices:
                raise ValueError(f"parameter {name!r} must be one of {choices}, got {getattr(self, name)!r}")
        if self.rate_hz > 1000:
            raise ValueError(f"parameter 'rate_hz' must be at most 1000, got {self.rate_hz}")

    def require_files(self) -> None:
        """Refuse empty ``model`` / ``administrator`` (needed unless a policy object is given)."""
        for name in ("model", "administrator"):
            if not getattr(self, name):
                raise ValueError(
                    f"parameter {name!r} is required (a file path{' or orca / linear' * (name == 'model')})"
                )

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        """Every parameter's name and default value."""
        return {field.name: field.default for field in fields(cls)}
