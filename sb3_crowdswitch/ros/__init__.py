"""The shielded policy on a robot: a ROS 2 node, a simulation bridge and the pieces between them.

Optional (``pip install 'sb3-crowdswitch[ros]'``); nothing else in the package imports it. The node and
the bridge need ROS 2 Jazzy's ``rclpy`` (from the ``[ros]`` extra or a sourced ROS 2 installation); the
parameters, the tracker and the drive conversions are plain numpy::

    from sb3_crowdswitch.ros.node import CrowdSwitchNode
    from sb3_crowdswitch.ros.bridge import SimulationBridge

Console script: ``crowdswitch-ros --model M --administrator A [--params FILE] [--ros-args ...]``.
"""

from sb3_crowdswitch.ros.params import NodeParams
from sb3_crowdswitch.ros.tracking import ConstantVelocityTracker

__all__ = ["ConstantVelocityTracker", "NodeParams"]
