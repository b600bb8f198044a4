"""sb3_crowdswitch.ros: parameters, tracker and drive conversions; through ROS 2, the node and the simulation
bridge drive test cases exactly as the env does, and the node stops on stale, non-finite and reached inputs.

ROS traffic stays on this machine: discovery is limited to localhost (set before rclpy is imported) and
every test runs its nodes in a namespace of its own, so parallel runs cannot hear each other.
"""

import itertools
import json
import math
import os
import time

import numpy as np
import pytest
import torch

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_LOCALHOST_ONLY", "1")

from crowdsim.env import CrowdNavEnv  # noqa: E402
from crowdsim.observation import stack_observations  # noqa: E402
from crowdsim.policies import LinearPolicy, ORCAPolicy  # noqa: E402
from sb3_crowdswitch import AWAC, FlowAdministrator, RandomSwitch, SwitchingPolicy  # noqa: E402
from sb3_crowdswitch.ros import ConstantVelocityTracker, NodeParams  # noqa: E402
from sb3_crowdswitch.ros.commands import (  # noqa: E402
    action_to_world_velocity,
    unicycle_command,
    world_velocity_to_action,
)

try:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from sb3_crowdswitch.ros.bridge import SimulationBridge, run_cases
    from sb3_crowdswitch.ros.messages import (
        Odometry,
        PoseArray,
        PoseStamped,
        String,
        odometry_msg,
        pose_array_msg,
        pose_stamped_msg,
    )
    from sb3_crowdswitch.ros.node import CrowdSwitchNode, load_switching_policy

    ROS_MISSING = ""
except ImportError as err:
    ROS_MISSING = f"ROS 2 Jazzy's rclpy is not importable ({err}); scripts/setup.sh installs the [ros] extra"

needs_ros = pytest.mark.skipif(bool(ROS_MISSING), reason=ROS_MISSING)
torch.set_num_threads(1)
_namespaces = itertools.count()


# ------------------------------------------------------------------------------------------ plain parts
def test_params_defaults_and_errors():
    params = NodeParams()
    assert params.rate_hz == 4.0 and params.drive == "holonomic" and params.frame_id == "odom"
    assert NodeParams(rate_hz=10).rate_hz == 10.0
    for bad, match in [
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"input_timeout": math.nan}, "input_timeout"),
        ({"v_pref": -1.0}, "v_pref"),
        ({"drive": "tank"}, "drive"),
        ({"trigger": "sometimes"}, "trigger"),
        ({"frame_id": ""}, "frame_id"),
        ({"rate_hz": 5000.0}, "rate_hz"),
        ({"sensor_qos": "fast"}, "sensor_qos"),
        ({"cmd_vel_type": "twist_with_covariance"}, "cmd_vel_type"),
        ({"base_frame_id": ""}, "base_frame_id"),
    ]:
        with pytest.raises(ValueError, match=match):
            NodeParams(**bad)
    with pytest.raises(TypeError, match="robot_radius"):
        NodeParams(robot_radius="big")
    with pytest.raises(TypeError, match="model"):
        NodeParams(model=3)
    with pytest.raises(ValueError, match="'model' is required"):
        NodeParams().require_files()


def test_tracker_estimates_velocities_in_any_order():
    tracker = ConstantVelocityTracker(gate=1.0, max_age=1.0)
    start = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    velocity = np.array([[1.0, 0.0], [0.0, -0.5], [-0.4, 0.4]])
    np.testing.assert_array_equal(tracker.update(start, 0.0), np.zeros((3, 2)))  # new tracks start at rest
    order = [2, 0, 1]  # a PoseArray has no order
    moved = (start + velocity * 0.25)[order]
    np.testing.assert_allclose(tracker.update(moved, 0.25), velocity[order], atol=1e-12)
    again = start + velocity * 0.5
    np.testing.assert_allclose(tracker.update(again, 0.5), velocity, atol=1e-12)


def test_tracker_new_lost_and_restarted_tracks():
    tracker = ConstantVelocityTracker(gate=0.5, max_age=0.6)
    tracker.update(np.array([[0.0, 0.0], [5.0, 5.0]]), 0.0)
    # the second person is missed, a third appears far from everyone
    velocities = tracker.update(np.array([[0.25, 0.0], [-5.0, 0.0]]), 0.25)
    np.testing.assert_allclose(velocities, [[1.0, 0.0], [0.0, 0.0]])
    # seen again within max_age: velocity over the whole gap
    velocities = tracker.update(np.array([[0.5, 0.0], [5.0, 5.5]]), 0.5)
    np.testing.assert_allclose(velocities, [[1.0, 0.0], [0.0, 1.0]])
    # the clock goes back (a simulator reset): every track restarts at rest
    np.testing.assert_array_equal(tracker.update(np.array([[0.5, 0.0]]), 0.1), [[0.0, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        tracker.update(np.array([[np.nan, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="gate"):
        ConstantVelocityTracker(gate=0.0)


def test_action_velocity_round_trip_and_unicycle():
    position, goal = np.array([1.0, -2.0]), np.array([-3.0, 4.0])
    action = np.array([0.6, -0.3])
    velocity = action_to_world_velocity(action, position, goal, 1.2)
    assert math.isclose(np.hypot(*velocity), 1.2 * np.hypot(*action))
    np.testing.assert_allclose(world_velocity_to_action(velocity, position, goal, 1.2), action, atol=1e-12)
    # a longer action is limited to v_pref, as the envs do
    assert math.isclose(np.hypot(*action_to_world_velocity(np.array([3.0, 4.0]), position, goal, 1.0)), 1.0)
    # unicycle: straight ahead, a quarter turn limited by the yaw rate, and a velocity behind the robot
    assert unicycle_command(np.array([1.0, 0.0]), 0.0, 0.25, 1.5) == (1.0, 0.0)
    forward, turn = unicycle_command(np.array([0.0, 1.0]), 0.0, 0.25, 1.5)
    assert forward == pytest.approx(0.0, abs=1e-12) and turn == 1.5
    forward, turn = unicycle_command(np.array([-1.0, -1e-9]), 0.0, 0.25, 1.5)
    assert forward == 0.0 and turn == -1.5
    assert unicycle_command(np.zeros(2), 1.0, 0.25, 1.5) == (0.0, 0.0)


# ------------------------------------------------------------------------------------------ through ROS
@pytest.fixture
def ros():
    """A private rclpy context, an executor, and a fresh namespace for the nodes of one test."""
    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    namespace = f"/test_ros_{os.getpid()}_{next(_namespaces)}"
    nodes = []

    def add(node):
        executor.add_node(node)
        nodes.append(node)
        return node

    yield {"context": context, "namespace": namespace, "executor": executor, "add": add}
    executor.shutdown()
    for node in nodes:
        node.destroy_node()
    rclpy.shutdown(context=context)


@pytest.fixture(scope="module")
def policy_files(tmp_path_factory):
    """A small fitted flow administrator and an (untrained) AWAC model, saved as files."""
    from sb3_crowdswitch.model_files import save_model

    root = tmp_path_factory.mktemp("ros_policy")
    env = CrowdNavEnv("circle_crossing")
    observations = []
    for seed in (2000, 2001, 2002):  # training cases, not the test cases driven below
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            observations.append(obs)
            obs, _, terminated, truncated, _ = env.step(ORCAPolicy().predict(obs)[0])
            done = terminated or truncated
    tiny = dict(depth=1, hidden=16, heads=2, max_epochs=3, batch_size=64, patience=2)
    FlowAdministrator(**tiny).fit(stack_observations(observations)).save(root / "administrator.pt")
    model = AWAC("MultiInputPolicy", env, policy_kwargs=dict(net_arch=[16]), seed=0)
    return str(save_model(model, root / "awac.safetensors")), str(root / "administrator.pt")


def run_directly(policy, seed):
    """The episode of ``policy`` in the env itself: outcome, time, steps, fallback use, final position."""
    env = CrowdNavEnv("circle_crossing")
    obs, _ = env.reset(seed=seed)
    active = []
    while True:
        action, _ = policy.predict(obs)
        active.append(bool(policy.last_active[0]))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info["outcome"], info["time"], len(active), active, env.state()["robot_position"]


@needs_ros
@pytest.mark.parametrize(
    ("trigger", "learned", "seed", "robot"),
    [
        ("timer", "awac", 1000, {}),
        ("input", "linear", 1001, {}),
        # a Jazzy-style robot: best-effort sensor subscriptions, stamped velocity commands
        ("input", "linear", 1001, {"sensor_qos": "best_effort", "cmd_vel_type": "twist_stamped"}),
    ],
)
def test_loop_through_ros_matches_the_env(ros, policy_files, trigger, learned, seed, robot):
    # the untrained AWAC model times out (117 steps, 18 on the fallback); linear succeeds (12 on the fallback)
    model, administrator = policy_files
    model = model if learned == "awac" else learned
    overrides = {
        "model": model,
        "administrator": administrator,
        "trigger": trigger,
        "rate_hz": 200.0,  # the bridge waits for each command: a fast timer only shortens the test
        "input_timeout": 30.0,  # never stale while the loop runs, however loaded the machine is
        **robot,
    }
    node = ros["add"](
        CrowdSwitchNode(parameter_overrides=overrides, context=ros["context"], namespace=ros["namespace"])
    )
    bridge = ros["add"](
        SimulationBridge(
            cmd_vel_type=robot.get("cmd_vel_type", "twist"),
            context=ros["context"],
            namespace=ros["namespace"],
        )
    )
    states = []
    bridge.create_subscription(
        String, "crowdswitch/shield_state", lambda m: states.append(json.loads(m.data)), 100
    )
    bridge.wait_for_node()
    (episode,) = run_cases(bridge, [seed], ros["executor"], timeout=60.0)
    for _ in range(20):  # the last decisions' states may still be in flight
        ros["executor"].spin_once(timeout_sec=0.01)

    outcome, duration, steps, active, final = run_directly(load_switching_policy(model, administrator), seed)
    assert (episode.outcome, episode.time, episode.steps) == (outcome, duration, steps)
    assert 0 < sum(active) < steps  # both the learned policy and the fallback drove
    assert episode.refused_commands == 0 and node.decisions == steps
    np.testing.assert_allclose(episode.robot_positions[-1], final, atol=1e-6)
    decided = [s for s in states if "active" in s]
    assert [s["active"] for s in decided[:steps]] == active
    assert all(s["stop"] == "" and s["threshold"] == node.policy.threshold for s in decided)


class Probe:
    """Publishes a robot's inputs by hand and records the node's states (each with its cmd_vel).

    :param sensor_qos: the QoS of the odometry and pedestrian publishers (depth 10, reliable by default).
    """

    def __init__(self, ros, frame_id="odom", sensor_qos=10):
        self.node = ros["add"](rclpy.create_node("probe", context=ros["context"], namespace=ros["namespace"]))
        self.executor, self.frame_id, self.t = ros["executor"], frame_id, 0.0
        self.odom = self.node.create_publisher(Odometry, "odom", sensor_qos)
        self.peds = self.node.create_publisher(PoseArray, "pedestrians", sensor_qos)
        self.goal = self.node.create_publisher(PoseStamped, "goal_pose", 10)
        self.states = []
        self.node.create_subscription(
            String, "crowdswitch/shield_state", lambda m: self.states.append(json.loads(m.data)), 10
        )
        deadline = time.monotonic() + 10
        while not all(p.get_subscription_count() for p in (self.odom, self.peds, self.goal)):
            assert time.monotonic() < deadline, "the node did not subscribe"
            time.sleep(0.01)

    def send(self, robot=(0.0, -4.0), humans=((1.0, 0.0), (-1.0, 1.0)), goal=(0.0, 4.0), frame_id=None):
        """Publish goal, odometry and pedestrians, stamped 0.25 s after the previous ones."""
        self.t += 0.25
        self.states.clear()
        frame = frame_id or self.frame_id
        self.goal.publish(pose_stamped_msg(np.array(goal), self.t, frame))
        self.odom.publish(odometry_msg(np.array(robot), np.zeros(2), self.t, frame))
        self.peds.publish(pose_array_msg(np.array(humans), self.t, frame))

    def wait_for(self, predicate, timeout=10.0):
        """The first state (since the last send) that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        while True:
            for state in self.states:
                if predicate(state):
                    return state
            assert time.monotonic() < deadline, f"no such state; got {self.states[-3:]}"
            self.executor.spin_once(timeout_sec=0.01)


def decided(state):
    return "active" in state


@needs_ros
def test_node_stops_on_stale_non_finite_and_reached_inputs(ros):
    policy = SwitchingPolicy(LinearPolicy(), RandomSwitch(0.0, seed=0))  # never switches: straight ahead
    params = {"trigger": "input", "rate_hz": 20.0, "input_timeout": 0.5}
    ros["add"](
        CrowdSwitchNode(
            policy, parameter_overrides=params, context=ros["context"], namespace=ros["namespace"]
        )
    )
    probe = Probe(ros)
    go, stop = pytest.approx([0.0, 1.0, 0.0]), [0.0, 0.0, 0.0]

    probe.send()
    state = probe.wait_for(decided)
    assert state["cmd_vel"] == go and state["stop"] == "" and state["active"] is False

    probe.send(humans=((np.nan, 0.0),))
    assert probe.wait_for(lambda s: s["stop"] == "non-finite pedestrians")["cmd_vel"] == stop
    probe.send()
    assert probe.wait_for(decided)["cmd_vel"] == go

    probe.send(robot=(0.0, np.nan))
    assert probe.wait_for(lambda s: s["stop"] == "non-finite odometry")["cmd_vel"] == stop
    probe.send()
    assert probe.wait_for(decided)["cmd_vel"] == go

    # no more inputs: zero twists once they are older than input_timeout
    started = time.monotonic()
    state = probe.wait_for(lambda s: s["stop"].startswith("stale"))
    assert state["cmd_vel"] == stop and time.monotonic() - started >= 0.25  # not before the timeout

    probe.send(robot=(0.0, 3.9))  # within goal_tolerance (0.3 m) of the goal
    assert probe.wait_for(lambda s: s["stop"] == "goal reached")["cmd_vel"] == stop

    probe.send(frame_id="map")  # inputs in another frame are ignored: no decision, and they go stale
    state = probe.wait_for(lambda s: s["stop"].startswith("stale"))
    assert state["cmd_vel"] == stop and not any(decided(s) for s in probe.states)


@needs_ros
def test_node_unicycle_drive_turns_towards_the_goal(ros):
    policy = SwitchingPolicy(LinearPolicy(), RandomSwitch(0.0, seed=0))
    params = {"trigger": "input", "drive": "unicycle", "rate_hz": 4.0, "max_angular_speed": 1.0}
    ros["add"](
        CrowdSwitchNode(
            policy, parameter_overrides=params, context=ros["context"], namespace=ros["namespace"]
        )
    )
    probe = Probe(ros)
    probe.send(robot=(-4.0, 4.0))  # the goal (0, 4) straight ahead along +x (yaw 0)
    assert probe.wait_for(decided)["cmd_vel"] == pytest.approx([1.0, 0.0, 0.0])
    probe.send(robot=(0.0, -4.0))  # the goal along +y: a quarter turn, limited to 1 rad/s, no forward motion
    assert probe.wait_for(decided)["cmd_vel"] == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)


@needs_ros
def test_best_effort_sensors_reach_the_node_only_with_sensor_qos_best_effort(ros):
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    best_effort = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)  # as many sensor drivers
    policy = SwitchingPolicy(LinearPolicy(), RandomSwitch(0.0, seed=0))
    params = {"trigger": "input", "rate_hz": 20.0, "sensor_qos": "best_effort"}
    node = ros["add"](
        CrowdSwitchNode(
            policy, parameter_overrides=params, context=ros["context"], namespace=ros["namespace"]
        )
    )
    probe = Probe(ros, sensor_qos=best_effort)
    probe.send()
    assert probe.wait_for(decided)["cmd_vel"] == pytest.approx([0.0, 1.0, 0.0])
    ros["executor"].remove_node(node)
    node.destroy_node()

    # the default reliable subscriptions do not match best-effort publishers: nothing would ever arrive
    ros["add"](
        CrowdSwitchNode(
            policy,
            parameter_overrides={"trigger": "input"},
            context=ros["context"],
            namespace=ros["namespace"],
        )
    )
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        ros["executor"].spin_once(timeout_sec=0.01)
    assert probe.goal.get_subscription_count() == 1  # the new node is up and discovered
    assert probe.odom.get_subscription_count() == 0 and probe.peds.get_subscription_count() == 0


@needs_ros
def test_stamped_commands_carry_the_body_frame_and_the_time_they_are_sent(ros):
    from sb3_crowdswitch.ros.messages import TwistStamped, seconds

    policy = SwitchingPolicy(LinearPolicy(), RandomSwitch(0.0, seed=0))
    params = {"trigger": "input", "cmd_vel_type": "twist_stamped", "base_frame_id": "base_footprint"}
    node = ros["add"](
        CrowdSwitchNode(
            policy, parameter_overrides=params, context=ros["context"], namespace=ros["namespace"]
        )
    )
    probe = Probe(ros)
    commands = []
    probe.node.create_subscription(TwistStamped, "cmd_vel", commands.append, 10)
    deadline = time.monotonic() + 10
    while not node.cmd_pub.get_subscription_count():
        assert time.monotonic() < deadline, "the probe did not subscribe to cmd_vel"
        ros["executor"].spin_once(timeout_sec=0.01)
    before = node.get_clock().now().nanoseconds * 1e-9
    probe.send()
    state = probe.wait_for(decided)
    probe.wait_for(lambda s: bool(commands))
    (command,) = commands
    assert [command.twist.linear.x, command.twist.linear.y, command.twist.angular.z] == state["cmd_vel"]
    assert state["cmd_vel"] == pytest.approx([0.0, 1.0, 0.0])
    assert command.header.frame_id == "base_footprint"
    assert before <= seconds(command.header.stamp) <= node.get_clock().now().nanoseconds * 1e-9


@needs_ros
def test_node_parameter_errors(ros, policy_files):
    def make(**params):
        return CrowdSwitchNode(parameter_overrides=params, context=ros["context"], namespace=ros["namespace"])

    with pytest.raises(ValueError, match="'model' is required"):
        make()
    with pytest.raises(ValueError, match="rate_hz"):
        make(model="orca", administrator=policy_files[1], rate_hz=0.0)
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['rate'\]"):
        make(model="orca", administrator=policy_files[1], rate=4.0)
    with pytest.raises(FileNotFoundError, match="(?i)administrator"):
        make(model="orca", administrator="/nonexistent/adm.pt")
    node = ros["add"](make(model="orca", administrator=policy_files[1]))
    result = node.set_parameters([rclpy.parameter.Parameter("rate_hz", value=10.0)])[0]
    assert not result.successful and "restart" in result.reason and node.params.rate_hz == 4.0


@needs_ros
def test_console_script_refuses_bad_input(tmp_path, capsys):
    from sb3_crowdswitch.ros.__main__ import main

    assert main(["--model", "orca", "--params", str(tmp_path / "missing.yaml")]) == 2
    assert "no parameters file" in capsys.readouterr().err
    params = tmp_path / "params.yaml"
    params.write_text("crowdswitch:\n  ros__parameters:\n    rate_hz: -1.0\n")
    assert main(["--model", "orca", "--administrator", "x", "--params", str(params)]) == 2
    assert "rate_hz" in capsys.readouterr().err
