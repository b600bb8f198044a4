"""Sweeps over seeds x settings x scenarios: the reproduction's stages as cached tasks run by a local
executor or by Ray (:mod:`~sb3_crowdswitch.sweep.executors`), aggregated into mean +- std tables."""

from sb3_crowdswitch.sweep.config import Method, Preset
from sb3_crowdswitch.sweep.driver import execute, run_sweep
from sb3_crowdswitch.sweep.executors import EXECUTORS, LocalExecutor, RayExecutor, TaskFailed, make_executor
from sb3_crowdswitch.sweep.storage import Cache
from sb3_crowdswitch.sweep.tasks import Graph, Storage, Task, build_graph, code_version, run_task

__all__ = [
    "EXECUTORS",
    "Cache",
    "Graph",
    "LocalExecutor",
    "Method",
    "Preset",
    "RayExecutor",
    "Storage",
    "Task",
    "TaskFailed",
    "build_graph",
    "code_version",
    "execute",
    "make_executor",
    "run_sweep",
    "run_task",
]
