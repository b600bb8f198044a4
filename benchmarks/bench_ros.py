"""Decision latency through ROS 2: the simulation bridge publishes a state, the node answers with ``cmd_vel``.

For circle-crossing test cases it times, per decision, the round trip from the bridge publishing odometry
and pedestrians to it receiving the node's command (transport both ways, the node's tracker, observation
and ``SwitchingPolicy.predict``), with the node deciding on input (``trigger: input``) so no timer phase is
counted. Twice: node and bridge in one process (one executor), and the node as its own process
(``crowdswitch-ros``, the deployment). The baseline, measured in the same run on the same cases, is
``SwitchingPolicy.predict`` called directly in the env; the ratio says what ROS adds. Models as in
``bench_shield.py``: an untrained AWAC ``MultiInputPolicy`` and a default-size ``FlowAdministrator``
fitted for two epochs (weights change neither cost).

Usage: ``python benchmarks/bench_ros.py [--cases 5] [--threads 1]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_LOCALHOST_ONLY", "1")

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
import torch  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from crowdsim.env import CrowdNavEnv  # noqa: E402
from crowdsim.observation import stack_observations  # noqa: E402
from sb3_crowdswitch import AWAC, FlowAdministrator  # noqa: E402
from sb3_crowdswitch.model_files import save_model  # noqa: E402
from sb3_crowdswitch.ros.bridge import SimulationBridge, run_cases  # noqa: E402
from sb3_crowdswitch.ros.messages import String  # noqa: E402
from sb3_crowdswitch.ros.node import CrowdSwitchNode, load_switching_policy  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from bench_shield import observations  # noqa: E402


def policy_files(root: Path) -> tuple[str, str]:
    env = CrowdNavEnv("circle_crossing")
    FlowAdministrator(max_epochs=2).fit(stack_observations(observations(5, 400))).save(root / "adm.pt")
    model = AWAC("MultiInputPolicy", env, seed=0, device="cpu")
    return str(save_model(model, root / "awac.safetensors")), str(root / "adm.pt")


def direct(model: str, administrator: str, seeds: list[int]) -> tuple[np.ndarray, list[tuple]]:
    """Per-decision predict time (ms) in the env itself, and each episode's (outcome, time)."""
    times, ends = [], []
    for seed in seeds:
        policy = load_switching_policy(model, administrator)
        env = CrowdNavEnv("circle_crossing")
        obs, _ = env.reset(seed=seed)
        while True:
            start = time.perf_counter()
            action, _ = policy.predict(obs)
            times.append(time.perf_counter() - start)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                ends.append((info["outcome"], info["time"]))
                break
    return np.array(times) * 1e3, ends


def through_ros(
    model: str, administrator: str, seeds: list[int], separate: bool
) -> tuple[np.ndarray, np.ndarray, list]:
    """Round-trip latency (ms), the node's own decision time (ms) and each episode's (outcome, time)."""
    namespace = f"/bench_ros_{os.getpid()}_{int(separate)}"
    params = {"model": model, "administrator": administrator, "trigger": "input", "input_timeout": 30.0}
    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    process, node = None, None
    if separate:
        ros_args = [arg for name, value in params.items() for arg in ("-p", f"{name}:={value}")]
        command = [
            sys.executable,
            "-m",
            "sb3_crowdswitch.ros",
            "--ros-args",
            "-r",
            f"__ns:={namespace}",
            *ros_args,
        ]
        process = subprocess.Popen(command, env={**os.environ, "OMP_NUM_THREADS": "1"})
    else:
        node = CrowdSwitchNode(parameter_overrides=params, context=context, namespace=namespace)
        executor.add_node(node)
    bridge = SimulationBridge(context=context, namespace=namespace)
    executor.add_node(bridge)
    decision_ms = []
    bridge.create_subscription(
        String,
        "crowdswitch/shield_state",
        lambda m: decision_ms.append(json.loads(m.data).get("decision_ms")),
        100,
    )
    try:
        bridge.wait_for_node(timeout=120.0)
        episodes = []
        for seed in seeds:  # one case at a time, each with a fresh episode in the node (time restarts)
            episodes += run_cases(bridge, [seed], executor)
    finally:
        if process is not None:
            process.terminate()
            process.wait(timeout=30)
        executor.shutdown()
        bridge.destroy_node()
        if node is not None:
            node.destroy_node()
        rclpy.shutdown(context=context)
    latencies = np.array([t for e in episodes for t in e.latencies]) * 1e3
    own = np.array([d for d in decision_ms if d is not None])
    return latencies, own, [(e.outcome, e.time) for e in episodes]


def row(name: str, ms: np.ndarray, baseline: float) -> str:
    p50, p99 = np.percentile(ms, 50), np.percentile(ms, 99)
    return f"{name:<44} {len(ms):>6} {p50:8.3f} {p99:8.3f} {p50 / baseline:8.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=5, help="test cases 0 .. N-1 (seeds 1000 + i)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    seeds = [1000 + i for i in range(args.cases)]
    with tempfile.TemporaryDirectory(prefix="bench_ros_") as root:
        model, administrator = policy_files(Path(root))
        baseline_ms, direct_ends = direct(model, administrator, seeds)
        one_ms, one_own, one_ends = through_ros(model, administrator, seeds, separate=False)
        two_ms, two_own, two_ends = through_ros(model, administrator, seeds, separate=True)
    base = float(np.percentile(baseline_ms, 50))
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), {args.cases} circle-crossing cases, 5 pedestrians"
    )
    header = f"{'per decision':<44} {'n':>6} {'p50 ms':>8} {'p99 ms':>8} {'x base':>8}"
    print(header)
    print("-" * len(header))
    print(row("baseline: SwitchingPolicy.predict in the env", baseline_ms, base))
    print(row("node's own decision (one process)", one_own, base))
    print(row("ROS round trip, node and bridge one process", one_ms, base))
    print(row("node's own decision (node process)", two_own, base))
    print(row("ROS round trip, node in its own process", two_ms, base))
    same = direct_ends == one_ends == two_ends
    print(f"episodes through ROS identical to the env's (outcome, time): {same}")


if __name__ == "__main__":
    main()
