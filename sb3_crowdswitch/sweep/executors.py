"""Executors of a sweep's task graph: ``local`` (this process, or a pool of local processes) and ``ray``.

Neither schedules anything of its own: the local executor runs the tasks in the graph's topological order
(a pool starts each task once the tasks it reads are done); the Ray executor hands every task to Ray as a
remote task whose upstream results are its arguments, and Ray runs each when its inputs exist.  Both skip the
tasks whose outputs are in the storage already, show one progress bar (tasks done / total) and print one line
per finished task.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from concurrent.futures import FIRST_COMPLETED, wait
from typing import Any

from tqdm.auto import tqdm

from crowdsim.processes import spawn_pool
from sb3_crowdswitch.sweep.tasks import Storage, Task, run_task

EXECUTORS = ("local", "ray")
RAY_MISSING = (
    "the ray executor needs Ray, which is not installed: pip install 'sb3-crowdswitch[ray]' "
    "(or pip install ray), or run with --executor local"
)


class TaskFailed(RuntimeError):
    """Some tasks of a sweep failed; what finished is in the storage, and a rerun resumes from there."""


class Progress:
    """One bar over the sweep's tasks and one log line per finished task."""

    def __init__(self, total: int, cached: int, enabled: bool) -> None:
        self.bar = tqdm(total=total, initial=cached, desc="sweep tasks", unit="task", disable=not enabled)
        self.computed: list[dict[str, Any]] = []
        self.failed: list[str] = []

    def finished(self, report: dict[str, Any]) -> None:
        self.computed.append(report)
        self.bar.write(f"[sweep] done   {report['label']} ({report['seconds']:.1f} s)")
        self.bar.update(1)

    def fail(self, task: Task, error: BaseException) -> None:
        self.failed.append(task.key)
        self.bar.write(f"[sweep] FAILED {task.label}: {type(error).__name__}: {error}")

    def close(self) -> None:
        self.bar.close()

    def raise_failures(self) -> None:
        if self.failed:
            raise TaskFailed(
                f"{len(self.failed)} task(s) failed (and the tasks depending on them did not run); "
                "finished tasks are stored: rerun the same command to resume"
            )


def worker_count(requested: int | str, n_jobs: int) -> int:
    """``auto`` is one worker per core; never more workers than jobs."""
    if requested == "auto":
        requested = os.cpu_count() or 1
    if not isinstance(requested, int) or isinstance(requested, bool) or requested < 1:
        raise ValueError(f"workers must be a positive integer or 'auto', got {requested!r}")
    return max(1, min(requested, n_jobs))


def _pending(tasks: dict[str, Task], storage: Storage) -> dict[str, Task]:
    return {key: task for key, task in tasks.items() if not task.done(storage)}


class LocalExecutor:
    """Runs the tasks here: in this process (``workers=1``) or in a pool of spawned local processes.

    :param workers: processes (``auto``: one per core).
    """

    def __init__(self, workers: int | str = 1) -> None:
        worker_count(workers, 1)  # checks the value
        self.workers = workers

    def run(self, tasks: dict[str, Task], storage: Storage, progress: bool = True) -> list[dict[str, Any]]:
        """Compute every task not stored yet; returns the reports of those it ran, in the order they finished
        (``key``, ``label``, ``computed``: False where another worker had stored it meanwhile, ``seconds``)."""
        pending = _pending(tasks, storage)
        bar = Progress(len(tasks), len(tasks) - len(pending), progress)
        failed: set[str] = set()
        workers = worker_count(self.workers, len(pending)) if pending else 1
        try:
            if workers == 1:
                for task in pending.values():  # a topological order: dependencies first
                    if failed.intersection(task.deps):
                        failed.add(task.key)
                    else:
                        self._one(task, storage, bar, failed)
            else:
                with spawn_pool(workers) as pool:
                    self._share_cores(pool, list(pending.values()), storage, bar, failed, workers)
        finally:
            bar.close()
        bar.raise_failures()
        return bar.computed

    @staticmethod
    def _share_cores(
        pool, tasks: list[Task], storage: Storage, bar: Progress, failed: set[str], cores: int
    ) -> None:
        """Run ``tasks`` in the pool, each once the tasks among them it depends on are done, with at most
        ``cores`` torch threads busy at once (a task takes as many as it uses, as on Ray): two 2-thread fits
        side by side on two cores would each crawl, their threads waiting for one another. The tasks ready
        start in order: one that needs more cores than are free waits for them, and those after it wait too,
        so that evaluations never starve the fits (which come first in a graph, and which the rest waits
        for). A task whose dependency failed does not run."""
        keys = {task.key for task in tasks}
        queue, running, busy, done = list(tasks), {}, 0, set()
        while queue or running:
            for task in list(queue):
                waiting_for = [key for key in task.deps if key in keys and key not in done]
                if failed.intersection(waiting_for):
                    queue.remove(task)
                    failed.add(task.key)
                    continue
                if waiting_for:
                    continue
                need = min(task.threads, cores)
                if running and busy + need > cores:
                    break
                queue.remove(task)
                running[pool.submit(run_task, task, storage)] = (task, need)
                busy += need
            if not running:  # what is left waits for failed tasks only: marked above on the next pass
                continue
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                task, need = running.pop(future)
                busy -= need
                try:
                    bar.finished(future.result())
                    done.add(task.key)
                except Exception as error:
                    bar.fail(task, error)
                    failed.add(task.key)

    @staticmethod
    def _one(task: Task, storage: Storage, bar: Progress, failed: set[str]) -> None:
        try:
            bar.finished(run_task(task, storage))
        except Exception as error:
            bar.fail(task, error)
            failed.add(task.key)


def _loopback_only() -> None:
    """Keep a private Ray instance on 127.0.0.1: with its "cluster" mode off (the mode Ray uses on macOS and
    Windows) Ray takes the loopback address as the node's and its servers listen there only; otherwise it
    swaps 127.0.0.1 for the machine's address and listens on every interface. The variable is read when ray
    is imported, here and in the processes it starts (they inherit it)."""
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    ray_module = sys.modules.get("ray")
    if ray_module is not None:  # imported before: its constant was read already
        ray_module._private.ray_constants.ENABLE_RAY_CLUSTER = (
            os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] != "0"
        )


def import_ray():
    """Ray, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(RAY_MISSING) from error
    return ray


class RayExecutor:
    """Runs every task as a Ray remote task (as many CPUs as its torch threads), dependencies passed as Ray
    object references.

    :param address: ``None``: start a private Ray instance on this machine, listening on 127.0.0.1 only;
        ``auto``: the running cluster this machine belongs to; ``ray://host:10001``: a cluster's client port.
    :param num_cpus: CPUs of the private instance (``None``: all cores); ignored with an address.
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        if address is None:
            _loopback_only()
        self.ray = import_ray()
        self.address = address
        self.num_cpus = num_cpus

    def _init(self) -> bool:
        """Connect (or start); True if this call started the connection and must shut it down."""
        if self.ray.is_initialized():
            return False
        options: dict[str, Any] = {"log_to_driver": False}  # the driver prints one line per task instead
        if self.address is None:
            # Ray lowers its workers' priority (nice 15) by default; a sweep's workers are the work itself
            options.update(
                num_cpus=self.num_cpus,
                include_dashboard=False,
                _node_ip_address="127.0.0.1",
                _system_config={"worker_niceness": 0},
            )
        self.ray.init(address=self.address, **options)
        return True

    def run(self, tasks: dict[str, Task], storage: Storage, progress: bool = True) -> list[dict[str, Any]]:
        """Compute every task not stored yet; returns the reports of those it ran, in the order they finished
        (``key``, ``label``, ``computed``: False where another worker had stored it meanwhile, ``seconds``)."""
        pending = _pending(tasks, storage)
        bar = Progress(len(tasks), len(tasks) - len(pending), progress)
        started = self._init()
        try:
            remote = self.ray.remote(max_retries=0)(_ray_task)
            cpus = max(1, int(self.ray.cluster_resources().get("CPU", 1)))
            refs: dict[str, Any] = {}
            for key, task in pending.items():  # topological order: upstream references exist already
                upstream = [refs[d] for d in task.deps if d in refs]
                options = {"name": task.label[:100], "num_cpus": min(task.threads, cpus)}
                refs[key] = remote.options(**options).remote(task, storage, *upstream)
            by_ref = {ref: pending[key] for key, ref in refs.items()}
            waiting = list(refs.values())
            while waiting:
                ready, waiting = self.ray.wait(waiting, num_returns=1)
                task = by_ref[ready[0]]
                try:
                    bar.finished(self.ray.get(ready[0]))
                except Exception as error:  # a failed upstream task fails its dependents the same way
                    bar.fail(task, _cause(error))
        finally:
            bar.close()
            if started:
                self.ray.shutdown()
        bar.raise_failures()
        return bar.computed


def _cause(error: BaseException) -> BaseException:
    """The task's own exception inside Ray's wrapper, when Ray kept it."""
    cause = getattr(error, "cause", None)
    return cause if isinstance(cause, BaseException) else error


def _ray_task(task: Task, storage: Storage, *upstream: Iterable[Any]) -> dict[str, Any]:
    """A Ray worker's task: ``upstream`` only orders it after the tasks it reads (their reports)."""
    return run_task(task, storage)


def make_executor(
    name: str, address: str | None = None, workers: int | str = 1, num_cpus: int | None = None
) -> LocalExecutor | RayExecutor:
    """The executor named ``name`` (:data:`EXECUTORS`)."""
    if name not in EXECUTORS:
        raise ValueError(f"unknown executor {name!r}; known: {EXECUTORS}")
    if name == "local":
        if address is not None:
            raise ValueError("--address names a Ray cluster: use it with --executor ray")
        return LocalExecutor(workers)
    return RayExecutor(address, num_cpus)
