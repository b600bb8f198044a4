"""Between the policy's action and a robot's velocity command: frames and drive kinematics (numpy only).

The policy's action is ``(vx, vy) / v_pref`` in the goal frame (:mod:`crowdsim.actions`); a ROS ``cmd_vel``
is a velocity in the robot's body frame. These functions make that trip in both directions with
crowdsim's own frame helpers, so the node and the simulation bridge agree with the envs to rounding.
"""

from __future__ import annotations

import math

import numpy as np

from crowdsim.actions import check_actions, limit_norm
from crowdsim.observation import goal_frame, to_goal_frame, to_world_frame


def action_to_world_velocity(
    action: np.ndarray, robot_position: np.ndarray, goal: np.ndarray, v_pref: float
) -> np.ndarray:
    """World velocity (2,) of a goal-frame action, as the envs execute it (norm limited to ``v_pref``).

    :param action: (2,) the policy's action.
    :param robot_position: (2,) world position of the robot.
    :param goal: (2,) world position of the goal.
    :param v_pref: preferred (maximum) speed, m/s.
    """
    action = limit_norm(check_actions(action))
    cos, sin = goal_frame(np.asarray(robot_position, float)[None], np.asarray(goal, float)[None])
    return to_world_frame(action[None], cos, sin)[0] * float(v_pref)


def world_velocity_to_action(
    velocity: np.ndarray, robot_position: np.ndarray, goal: np.ndarray, v_pref: float
) -> np.ndarray:
    """Inverse of :func:`action_to_world_velocity`: the goal-frame action (2,) of a world velocity."""
    cos, sin = goal_frame(np.asarray(robot_position, float)[None], np.asarray(goal, float)[None])
    return to_goal_frame(np.asarray(velocity, float)[None], cos, sin)[0] / float(v_pref)


def rotate(vector: np.ndarray, angle: float) -> np.ndarray:
    """``vector`` (2,) rotated by ``angle`` (rad, counter-clockwise)."""
    c, s = math.cos(angle), math.sin(angle)
    x, y = float(vector[0]), float(vector[1])
    return np.array([c * x - s * y, s * x + c * y])


def wrap_angle(angle: float) -> float:
    """``angle`` in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def unicycle_command(
    velocity: np.ndarray, yaw: float, period: float, max_angular_speed: float
) -> tuple[float, float]:
    """Forward speed and yaw rate that follow a holonomic world ``velocity`` with a differential drive.

    The robot turns towards the velocity's direction fast enough to face it within one control ``period``
    (limited to ``max_angular_speed``) and drives forward with the velocity's component along its heading
    (never backwards: a velocity behind the robot makes it turn on the spot).

    :param velocity: (2,) desired world velocity, m/s.
    :param yaw: the robot's heading in the world frame, rad.
    :param period: control period, s (> 0).
    :param max_angular_speed: yaw-rate limit, rad/s (> 0).
    :return: ``(linear_x, angular_z)``.
    """
    speed = math.hypot(float(velocity[0]), float(velocity[1]))
    if speed == 0.0:
        return 0.0, 0.0
    error = wrap_angle(math.atan2(float(velocity[1]), float(velocity[0])) - yaw)
    angular = max(-max_angular_speed, min(max_angular_speed, error / period))
    return speed * max(math.cos(error), 0.0), angular
