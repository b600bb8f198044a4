"""``crowdswitch-ros``: run :class:`~sb3_crowdswitch.ros.node.CrowdSwitchNode` until Ctrl-C.

``crowdswitch-ros --model M --administrator A --params FILE`` is the same as
``python -m sb3_crowdswitch.ros ...``; anything after ``--ros-args`` goes to ROS (remappings ``-r``,
parameters ``-p name:=value``). ``--model`` and ``--administrator`` win over the parameters file.
"""

from __future__ import annotations

import argparse
import os
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="crowdswitch-ros", description="Run the shielded crowd-navigation policy as a ROS 2 node."
    )
    parser.add_argument("--model", help="saved AWAC model (.zip), or orca / linear")
    parser.add_argument("--administrator", help="saved FlowAdministrator or FlowEnsemble file")
    parser.add_argument("--params", help="ROS 2 parameters file (YAML, `crowdswitch: ros__parameters: ...`)")
    parser.add_argument("--node-name", default="crowdswitch")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    split = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    args = build_parser().parse_args(argv[:split])
    ros_args = argv[split:]
    if args.params:
        if not os.path.isfile(args.params):
            print(f"crowdswitch-ros: error: no parameters file at {args.params!r}", file=sys.stderr)
            return 2
        ros_args = ["--ros-args", "--params-file", args.params, *ros_args]
    overrides = {name: value for name in ("model", "administrator") if (value := getattr(args, name))}

    import rclpy

    from sb3_crowdswitch.ros.node import CrowdSwitchNode, spin

    rclpy.init(args=["crowdswitch-ros", *ros_args])
    try:
        try:
            node = CrowdSwitchNode(node_name=args.node_name, parameter_overrides=overrides)
        except (ValueError, TypeError, FileNotFoundError) as err:
            print(f"crowdswitch-ros: error: {err}", file=sys.stderr)
            return 2
        node.get_logger().info(
            f"running at {node.params.rate_hz:g} Hz in frame {node.params.frame_id!r} "
            f"(model {node.params.model}, administrator {node.params.administrator})"
        )
        spin(node)
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
