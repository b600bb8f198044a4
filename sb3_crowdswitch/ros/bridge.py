"""``SimulationBridge``: a crowdsim env behind the same ROS 2 topics as a robot, for tests and demos.

The bridge publishes the robot's ``odom``, the ``pedestrians`` (positions only, as a tracker would) and the
``goal_pose`` in ``frame_id``, and steps the env once for every ``cmd_vel`` it receives, synchronously, so a
loop through ROS makes exactly the episode the same policy makes in the env directly. The env's robot is
holonomic and keeps yaw 0, so a body-frame twist is its world velocity.

Demo, next to a running node::

    crowdswitch-ros --model orca --administrator adm.pt &
    python -m sb3_crowdswitch.ros.bridge --cases 3
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile

import crowdsim  # noqa: F401  (registers the envs)
from crowdsim.env import CrowdNavEnv
from sb3_crowdswitch.ros.commands import world_velocity_to_action
from sb3_crowdswitch.ros.messages import (
    Odometry,
    PoseArray,
    PoseStamped,
    Twist,
    TwistStamped,
    odometry_msg,
    pose_array_msg,
    pose_stamped_msg,
)
from sb3_crowdswitch.ros.params import CMD_VEL_TYPES


@dataclass
class Episode:
    """What the bridge saw of one episode."""

    case_seed: int
    outcome: str = "running"
    time: float = 0.0
    steps: int = 0
    robot_positions: list[np.ndarray] = field(default_factory=list)
    refused_commands: int = 0  # non-finite twists, or twists after the end
    #: seconds from publishing each state to receiving the command that answered it (ROS round trip)
    latencies: list[float] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.outcome != "running"


def make_env(env: CrowdNavEnv | str) -> CrowdNavEnv:
    """A crowdsim env from an instance or a registered id (the raw env: no gymnasium wrappers)."""
    if isinstance(env, CrowdNavEnv):
        return env
    return CrowdNavEnv(**gym.spec(env).kwargs)


class SimulationBridge(Node):
    """A crowdsim env published on ROS topics and stepped by ``cmd_vel``.

    :param env: a :class:`~crowdsim.env.CrowdNavEnv` or a registered crowdsim env id.
    :param frame_id: the frame of every published pose.
    :param cmd_vel_type: the type of ``cmd_vel`` it takes: ``twist`` or ``twist_stamped``, as the node's
        parameter of that name.
    :param node_name: the ROS node name.
    :param kwargs: passed to :class:`rclpy.node.Node` (``context``, ...).
    """

    def __init__(
        self,
        env: CrowdNavEnv | str = "crowdsim/CircleCrossing-v0",
        *,
        frame_id: str = "odom",
        cmd_vel_type: str = "twist",
        node_name: str = "crowdsim_bridge",
        **kwargs: Any,
    ) -> None:
        if cmd_vel_type not in CMD_VEL_TYPES:
            raise ValueError(f"cmd_vel_type must be one of {CMD_VEL_TYPES}, got {cmd_vel_type!r}")
        super().__init__(node_name, **kwargs)
        self.env = make_env(env)
        self.frame_id = frame_id
        self.episode: Episode | None = None
        self._published = 0.0
        qos = QoSProfile(depth=10)
        self.odom_pub = self.create_publisher(Odometry, "odom", qos)
        self.peds_pub = self.create_publisher(PoseArray, "pedestrians", qos)
        self.goal_pub = self.create_publisher(PoseStamped, "goal_pose", qos)
        stamped = cmd_vel_type == "twist_stamped"
        self.cmd_sub = self.create_subscription(
            TwistStamped if stamped else Twist,
            "cmd_vel",
            (lambda msg: self._on_cmd_vel(msg.twist)) if stamped else self._on_cmd_vel,
            qos,
        )

    def wait_for_node(self, timeout: float = 10.0) -> None:
        """Block until a node subscribes to every published topic and publishes ``cmd_vel``.

        :raises TimeoutError: if discovery takes longer than ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pubs = (self.odom_pub, self.peds_pub, self.goal_pub)
            if all(p.get_subscription_count() for p in pubs) and self.cmd_sub.get_publisher_count():
                return
            time.sleep(0.01)
        raise TimeoutError(f"no node subscribed to odom, pedestrians and goal_pose within {timeout} s")

    def start(self, case_seed: int) -> Episode:
        """Reset the env to case ``case_seed`` and publish the goal and the first state."""
        self.env.reset(seed=case_seed)
        self.episode = Episode(case_seed)
        state = self.env.state()
        self.goal_pub.publish(pose_stamped_msg(state["robot_goal"], state["time"], self.frame_id))
        self._publish_state()
        return self.episode

    def _publish_state(self) -> None:
        state = self.env.state()
        t = state["time"]
        self.episode.robot_positions.append(state["robot_position"])
        self.odom_pub.publish(
            odometry_msg(state["robot_position"], state["robot_velocity"], t, self.frame_id)
        )
        self.peds_pub.publish(pose_array_msg(state["human_positions"], t, self.frame_id))
        self._published = time.perf_counter()

    def _on_cmd_vel(self, msg: Twist) -> None:
        episode = self.episode
        velocity = np.array([msg.linear.x, msg.linear.y])
        if episode is None or episode.done or not np.isfinite(velocity).all():
            if episode is not None:
                episode.refused_commands += 1
            return
        episode.latencies.append(time.perf_counter() - self._published)
        state = self.env.state()
        action = world_velocity_to_action(
            velocity, state["robot_position"], state["robot_goal"], self.env.config.robot.v_pref
        )
        _, _, terminated, truncated, info = self.env.step(action)
        episode.steps += 1
        episode.time = info["time"]
        if terminated or truncated:
            episode.outcome = info["outcome"]
            episode.robot_positions.append(self.env.state()["robot_position"])
        else:
            self._publish_state()


def run_cases(
    bridge: SimulationBridge, seeds: list[int], executor: Any, timeout: float = 120.0
) -> list[Episode]:
    """Drive the episodes of ``seeds`` one after the other, spinning ``executor`` (which holds ``bridge``).

    :raises TimeoutError: if an episode does not end within ``timeout`` seconds.
    """
    episodes = []
    for seed in seeds:
        episode = bridge.start(seed)
        deadline = time.monotonic() + timeout
        while not episode.done:
            if time.monotonic() > deadline:
                raise TimeoutError(f"case {seed} did not end within {timeout} s ({episode.steps} steps)")
            executor.spin_once(timeout_sec=0.05)
        episodes.append(episode)
    return episodes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_crowdswitch.ros.bridge", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--env", default="crowdsim/CircleCrossing-v0", help="crowdsim env id")
    parser.add_argument("--cases", type=int, default=1, help="test cases 0 .. N-1 (seeds 1000 + i)")
    parser.add_argument("--frame-id", default="odom")
    parser.add_argument("--cmd-vel-type", choices=CMD_VEL_TYPES, default="twist")
    args, ros_args = parser.parse_known_args(argv)
    rclpy.init(args=["bridge", *ros_args])
    try:
        bridge = SimulationBridge(args.env, frame_id=args.frame_id, cmd_vel_type=args.cmd_vel_type)
        executor = SingleThreadedExecutor()
        executor.add_node(bridge)
        bridge.wait_for_node(timeout=60.0)
        for episode in run_cases(bridge, [1000 + i for i in range(args.cases)], executor):
            print(
                f"case {episode.case_seed}: {episode.outcome} at {episode.time:.2f} s ({episode.steps} steps)"
            )
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
