"""Standard ROS 2 messages to numpy arrays and back (``nav_msgs``, ``geometry_msgs``, ``std_msgs``)."""

from __future__ import annotations

import math

import numpy as np

try:
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Pose, PoseArray, PoseStamped, Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Header, String
except ImportError as err:  # pragma: no cover - depends on the installation
    raise ImportError(
        "sb3_crowdswitch.ros needs ROS 2 Jazzy's Python client (rclpy, geometry_msgs, nav_msgs, std_msgs): "
        "`pip install 'sb3-crowdswitch[ros]'` (scripts/setup.sh does) or `source /opt/ros/jazzy/setup.bash` "
        f"before starting Python ({err})"
    ) from err

__all__ = [
    "Odometry",
    "PoseArray",
    "PoseStamped",
    "String",
    "Twist",
    "TwistStamped",
    "odometry_msg",
    "pose_array_msg",
    "pose_stamped_msg",
    "read_odometry",
    "read_pose_array",
    "read_pose_stamped",
    "seconds",
    "time_msg",
    "twist_stamped_msg",
    "yaw_of",
]


def seconds(stamp: Time) -> float:
    """A ``builtin_interfaces/Time`` in seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def time_msg(t: float) -> Time:
    """Seconds (>= 0) as a ``builtin_interfaces/Time``."""
    sec = math.floor(t)
    nanosec = round((t - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return Time(sec=int(sec), nanosec=int(nanosec))


def yaw_of(pose: Pose) -> float:
    """Heading (rotation about z) of a pose's orientation quaternion, rad."""
    q = pose.orientation
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _set_yaw(pose: Pose, yaw: float) -> None:
    pose.orientation.z = math.sin(yaw / 2.0)
    pose.orientation.w = math.cos(yaw / 2.0)


def read_odometry(msg: Odometry) -> tuple[np.ndarray, np.ndarray, float]:
    """Position (2,), world-frame velocity (2,) and yaw of an odometry message.

    ``nav_msgs/Odometry`` gives the twist in the child (body) frame; it is rotated by the pose's yaw into
    the pose's frame.
    """
    pose = msg.pose.pose
    yaw = yaw_of(pose)
    c, s = math.cos(yaw), math.sin(yaw)
    vx, vy = msg.twist.twist.linear.x, msg.twist.twist.linear.y
    position = np.array([pose.position.x, pose.position.y])
    return position, np.array([c * vx - s * vy, s * vx + c * vy]), yaw


def read_pose_stamped(msg: PoseStamped) -> np.ndarray:
    """Position (2,) of a stamped pose."""
    return np.array([msg.pose.position.x, msg.pose.position.y])


def read_pose_array(msg: PoseArray) -> np.ndarray:
    """Positions (n, 2) of a pose array."""
    return np.array([[p.position.x, p.position.y] for p in msg.poses], dtype=np.float64).reshape(-1, 2)


def odometry_msg(
    position: np.ndarray, velocity: np.ndarray, t: float, frame_id: str, child_frame_id: str = "base_link"
) -> Odometry:
    """Odometry of a holonomic robot that keeps yaw 0, so its body-frame twist is the world velocity."""
    msg = Odometry()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(position[0]), float(position[1])
    _set_yaw(msg.pose.pose, 0.0)
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(velocity[0]), float(velocity[1])
    return msg


def pose_stamped_msg(position: np.ndarray, t: float, frame_id: str) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame_id
    msg.pose.position.x, msg.pose.position.y = float(position[0]), float(position[1])
    _set_yaw(msg.pose, 0.0)
    return msg


def pose_array_msg(positions: np.ndarray, t: float, frame_id: str) -> PoseArray:
    msg = PoseArray()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame_id
    for x, y in np.asarray(positions, dtype=np.float64).reshape(-1, 2):
        pose = Pose()
        pose.position.x, pose.position.y = float(x), float(y)
        _set_yaw(pose, 0.0)
        msg.poses.append(pose)
    return msg


def twist_stamped_msg(twist: Twist, stamp: Time, frame_id: str) -> TwistStamped:
    """``twist`` with a header: ``stamp`` and ``frame_id`` (the body frame the command is in)."""
    return TwistStamped(header=Header(stamp=stamp, frame_id=frame_id), twist=twist)
