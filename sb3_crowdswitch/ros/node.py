"""``CrowdSwitchNode``: the shielded policy as a ROS 2 node (the paper's Section VI deployment).

Inputs, all in the frame ``frame_id``: ``odom`` (``nav_msgs/Odometry``, twist in the body frame as the
message defines), ``goal_pose`` (``geometry_msgs/PoseStamped``) and ``pedestrians``
(``geometry_msgs/PoseArray``, positions only; velocities come from a
:class:`~sb3_crowdswitch.ros.tracking.ConstantVelocityTracker` over successive frames, stamped with their
measurement time). Outputs: ``cmd_vel`` (``geometry_msgs/Twist`` in the body frame, or ``TwistStamped`` in
``base_frame_id`` with ``cmd_vel_type: twist_stamped``) and ``~/shield_state``
(``std_msgs/String`` holding one JSON object per decision or stop). Topic names are remapped the ROS way
(``--ros-args -r odom:=/robot/odom``).

Each decision builds the envs' observation with :func:`crowdsim.observation.build_observation` and asks a
:class:`~sb3_crowdswitch.SwitchingPolicy`. A decision needs odometry *and* a pedestrian frame newer than
those of the previous decision; without them a tick sends nothing (the last command stands) until the
inputs are older than ``input_timeout``. The robot is stopped (a zero twist on every tick) while an input
is stale or non-finite, once the goal is reached, and when the decision fails.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, qos_profile_sensor_data

from crowdsim.observation import build_observation
from sb3_crowdswitch.ros.commands import action_to_world_velocity, rotate, unicycle_command
from sb3_crowdswitch.ros.messages import (
    Odometry,
    PoseArray,
    PoseStamped,
    String,
    Twist,
    TwistStamped,
    read_odometry,
    read_pose_array,
    read_pose_stamped,
    seconds,
    twist_stamped_msg,
)
from sb3_crowdswitch.ros.params import NodeParams
from sb3_crowdswitch.ros.tracking import ConstantVelocityTracker
from sb3_crowdswitch.shield import SwitchingPolicy

#: pedestrian slots of a model without an observation space (ORCA, linear): the paper's five
DEFAULT_SLOTS = 5
#: parameters every rclpy node may carry besides ours
_ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")


def load_switching_policy(model: str, administrator: str) -> SwitchingPolicy:
    """The shielded policy from files that load without unpickling: ``model`` (an AWAC ``.safetensors``
    model file, or ``orca`` / ``linear``) and a flow administrator (or ensemble) file."""
    from sb3_crowdswitch.cli import load_policy
    from sb3_crowdswitch.flows import load_administrator

    return SwitchingPolicy(load_policy(model), load_administrator(administrator))


class _Input:
    """The latest valid message of one input stream: its value, stamp, arrival time and freshness."""

    def __init__(self) -> None:
        self.value: Any = None
        self.stamp = -math.inf
        self.received = -math.inf
        self.fresh = False  # arrived after the last decision
        self.broken = False  # the latest message held non-finite numbers

    def accept(self, value: Any, stamp: float, received: float) -> None:
        self.value, self.stamp, self.received = value, stamp, received
        self.fresh, self.broken = True, False


class CrowdSwitchNode(Node):
    """The shielded crowd-navigation policy behind standard ROS 2 topics (see the module docstring).

    :param policy: a ready :class:`~sb3_crowdswitch.SwitchingPolicy`; default: loaded from the ``model``
        and ``administrator`` parameters.
    :param node_name: the ROS node name.
    :param parameter_overrides: parameter values that win over a parameters file (``{"rate_hz": 10.0}``).
    :param kwargs: passed to :class:`rclpy.node.Node` (``context``, ``cli_args``, ``namespace``, ...).
    :raises ValueError: for an unknown or invalid parameter, naming it.
    """

    def __init__(
        self,
        policy: SwitchingPolicy | None = None,
        *,
        node_name: str = "crowdswitch",
        parameter_overrides: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        overrides = [Parameter(name, value=value) for name, value in (parameter_overrides or {}).items()]
        super().__init__(
            node_name,
            parameter_overrides=overrides,
            automatically_declare_parameters_from_overrides=True,
            **kwargs,
        )
        self.params = self._read_parameters()
        if policy is None:
            self.params.require_files()
            policy = load_switching_policy(self.params.model, self.params.administrator)
        if not isinstance(policy, SwitchingPolicy):
            raise TypeError(f"policy must be a SwitchingPolicy, got {type(policy).__name__}")
        self.policy = policy
        space = getattr(policy.model, "observation_space", None)
        humans = getattr(space, "spaces", {}).get("humans") if space is not None else None
        self.slots = int(humans.shape[0]) if humans is not None else DEFAULT_SLOTS
        self.tracker = ConstantVelocityTracker(self.params.track_gate, self.params.track_max_age)
        self._odom, self._peds, self._goal = _Input(), _Input(), _Input()
        self._episode_start = True
        self.decisions = 0

        qos = QoSProfile(depth=10)
        # a best-effort subscription hears reliable and best-effort publishers; the goal stays reliable
        sensors = qos_profile_sensor_data if self.params.sensor_qos == "best_effort" else qos
        self._stamped = self.params.cmd_vel_type == "twist_stamped"
        self.cmd_pub = self.create_publisher(TwistStamped if self._stamped else Twist, "cmd_vel", qos)
        self.state_pub = self.create_publisher(String, "~/shield_state", qos)
        self.create_subscription(Odometry, "odom", self._on_odometry, sensors)
        self.create_subscription(PoseArray, "pedestrians", self._on_pedestrians, sensors)
        self.create_subscription(PoseStamped, "goal_pose", self._on_goal, qos)
        self.timer = self.create_timer(1.0 / self.params.rate_hz, self.step)
        self.add_on_set_parameters_callback(self._refuse_changes)

    # ------------------------------------------------------------------------------------ parameters
    def _read_parameters(self) -> NodeParams:
        defaults = NodeParams.defaults()
        given = set(self.get_parameters_by_prefix(""))
        unknown = sorted(given - set(defaults) - set(_ROS_PARAMETERS))
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; the node takes {sorted(defaults)}")
        values = {}
        for name, default in defaults.items():
            if not self.has_parameter(name):
                self.declare_parameter(name, default)
            values[name] = self.get_parameter(name).value
        return NodeParams(**values)

    def _refuse_changes(self, parameters: list[Parameter]) -> SetParametersResult:
        # the policy, timer and tracker are built from the parameters at start-up
        ours = [p.name for p in parameters if p.name in NodeParams.defaults()]
        if ours:
            return SetParametersResult(
                successful=False, reason=f"{ours} are read at start-up: restart the node"
            )
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------------------------------- inputs
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _in_frame(self, frame_id: str, topic: str) -> bool:
        if frame_id == self.params.frame_id:
            return True
        self.get_logger().warn(
            f"ignoring {topic} in frame {frame_id!r}: the node works in {self.params.frame_id!r}",
            throttle_duration_sec=5.0,
        )
        return False

    def _on_odometry(self, msg: Odometry) -> None:
        if not self._in_frame(msg.header.frame_id, "odometry"):
            return
        position, velocity, yaw = read_odometry(msg)
        if not (np.isfinite(position).all() and np.isfinite(velocity).all() and math.isfinite(yaw)):
            self._odom.broken = True
        else:
            stamp = seconds(msg.header.stamp)
            if stamp < self._odom.stamp:  # the clock went back (a simulator reset, a looping bag)
                self._episode_start = True
            self._odom.accept((position, velocity, yaw), stamp, self._now())
        self._on_input()

    def _on_pedestrians(self, msg: PoseArray) -> None:
        if not self._in_frame(msg.header.frame_id, "pedestrians"):
            return
        positions = read_pose_array(msg)
        stamp = seconds(msg.header.stamp)
        if not np.isfinite(positions).all():
            self._peds.broken = True
        elif stamp != self._peds.stamp:  # the same stamp again is a repeated frame
            velocities = self.tracker.update(positions, stamp)
            self._peds.accept((positions, velocities), stamp, self._now())
        self._on_input()

    def _on_goal(self, msg: PoseStamped) -> None:
        if not self._in_frame(msg.header.frame_id, "goal"):
            return
        goal = read_pose_stamped(msg)
        if not np.isfinite(goal).all():
            self._goal.broken = True
        else:
            if self._goal.value is None or not np.array_equal(goal, self._goal.value):
                self._episode_start = True  # a new goal is a new episode for the switch
            self._goal.accept(goal, seconds(msg.header.stamp), self._now())
        self._on_input()

    def _on_input(self) -> None:
        if self.params.trigger == "input":
            self.step()

    # ------------------------------------------------------------------------------------- deciding
    def stop_reason(self) -> str | None:
        """Why the robot must not move now (``waiting ...`` before the first inputs), or None."""
        inputs = (("goal", self._goal), ("odometry", self._odom), ("pedestrians", self._peds))
        missing = [name for name, stream in inputs if stream.value is None and not stream.broken]
        if missing:
            return f"waiting for {', '.join(missing)}"
        for name, stream in inputs:
            if stream.broken:
                return f"non-finite {name}"
        now = self._now()
        for name, stream in inputs[1:]:
            if now - stream.received > self.params.input_timeout:
                return f"stale {name} ({now - stream.received:.2f} s old)"
        if np.hypot(*(self._odom.value[0] - self._goal.value)) < self.params.goal_tolerance:
            return "goal reached"
        return None

    def step(self) -> None:
        """One tick: stop, decide on fresh inputs, or hold the last command."""
        reason = self.stop_reason()
        if reason is not None:
            if not reason.startswith("waiting"):  # nothing was commanded before the first inputs
                self._publish(Twist(), stop=reason)
            else:
                self._publish(None, stop=reason)
            return
        if not (self._odom.fresh and self._peds.fresh):
            return
        started = time.perf_counter()
        try:
            twist = self._decide()
        except Exception as err:  # fail safe: whatever breaks, the robot stops
            self.get_logger().error(f"decision failed, stopping: {type(err).__name__}: {err}")
            self._publish(Twist(), stop=f"decision failed: {type(err).__name__}")
            return
        self._publish(twist, decision_ms=(time.perf_counter() - started) * 1e3, **self._shield_state())

    def observation(self) -> dict[str, np.ndarray]:
        """The crowd observation of the latest inputs, exactly as the envs build theirs."""
        position, velocity, _ = self._odom.value
        peds, ped_velocities = self._peds.value
        n = len(peds)
        p = self.params
        obs = build_observation(
            np.concatenate([position[None], peds])[None],
            np.concatenate([velocity[None], ped_velocities])[None],
            np.array([[p.robot_radius] + [p.human_radius] * n]),
            self._goal.value[None],
            np.array([p.v_pref]),
            max(n, self.slots),
        )
        return {key: value[0] for key, value in obs.items()}

    def _decide(self) -> Twist:
        obs = self.observation()
        action, _ = self.policy.predict(obs, episode_start=np.array([self._episode_start]))
        self._episode_start = False
        self._odom.fresh = self._peds.fresh = False
        self.decisions += 1
        position, _, yaw = self._odom.value
        velocity = action_to_world_velocity(action, position, self._goal.value, self.params.v_pref)
        twist = Twist()
        if self.params.drive == "unicycle":
            twist.linear.x, twist.angular.z = unicycle_command(
                velocity, yaw, 1.0 / self.params.rate_hz, self.params.max_angular_speed
            )
        else:
            twist.linear.x, twist.linear.y = (float(v) for v in rotate(velocity, -yaw))
        return twist

    def _shield_state(self) -> dict[str, Any]:
        return {
            "active": bool(self.policy.last_active[0]),
            "score": float(self.policy.last_scores[0]),
            "threshold": float(self.policy.threshold),
            "failsafe": bool(self.policy.last_failsafe[0]),
        }

    def _publish(self, twist: Twist | None, stop: str = "", **state: Any) -> None:
        if twist is not None and self._stamped:
            stamp = self.get_clock().now().to_msg()
            self.cmd_pub.publish(twist_stamped_msg(twist, stamp, self.params.base_frame_id))
        elif twist is not None:
            self.cmd_pub.publish(twist)
        state = {"stop": stop, "decisions": self.decisions, **state}
        if twist is not None:
            state["cmd_vel"] = [twist.linear.x, twist.linear.y, twist.angular.z]
        # JSON has no NaN / inf: an unscored state reads null
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in state.items()}
        self.state_pub.publish(String(data=json.dumps(clean)))


def spin(node: Node) -> None:
    """Spin ``node`` until Ctrl-C or shutdown, then destroy it."""
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
