"""Pools of spawned worker processes that end with the process that started them.

A ``concurrent.futures.ProcessPoolExecutor`` cleans up its workers when its ``with`` block exits, but not when
its process is killed (``kill``, a job scheduler's ``SIGTERM``, ``timeout``): the workers are re-parented, finish
the task they hold and any queued ones, minutes of torch or numba work each, then wait forever on a queue
nobody writes to. Ctrl-C is not the problem (the terminal signals the whole process group); a signal to the
main process alone is. Every pool of the package (the sweep's local executor, the reproduction's figures, the
online-agents study, :mod:`crowdsim.precompile`) comes from :func:`spawn_pool`, whose workers watch their
parent and exit once it is gone. The sweep's storage writes are atomic, so a worker that stops mid-task leaves
no half-written entry; a later run recomputes that task.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

#: how often a worker's watcher checks that its parent is alive (seconds)
PARENT_POLL_SECONDS = 1.0
#: ``prctl`` option (linux/prctl.h): the signal the kernel sends this process when its parent exits
_PR_SET_PDEATHSIG = 1


def spawn_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` freshly spawned processes (never forked: torch's and numba's threads may have
    started here) that exit when this process ends, however it ends.

    :param workers: the number of worker processes (>= 1).
    """
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=end_with_parent,
        initargs=(os.getpid(),),
    )


def end_with_parent(parent_pid: int) -> None:
    """Pool initializer: end this worker as soon as process ``parent_pid`` is no longer its parent.

    On Linux the kernel signals the worker the moment its parent dies (``PR_SET_PDEATHSIG``), even while the
    worker runs compiled code that holds the GIL. Everywhere, a daemon thread also compares ``os.getppid()``
    with ``parent_pid`` every :data:`PARENT_POLL_SECONDS`: that covers other systems and a parent that died
    before this initializer ran.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl here: the watcher below still ends the worker
    if os.getppid() != parent_pid:
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="end-with-parent", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_SECONDS)
    # the parent is gone: nobody will read this worker's results, and queued tasks must not start
    os._exit(1)
