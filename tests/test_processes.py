"""crowdsim.processes: pool workers end with the process that started them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from crowdsim.processes import spawn_pool

linux_only = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")

# a main process whose pool worker runs a long task, then a queued one that records that it started
LAUNCHER = textwrap.dedent(
    """
    import os, sys, time
    from crowdsim.processes import spawn_pool

    def long_task(marker):
        with open(marker, "w") as f:
            f.write(str(os.getpid()))
        time.sleep(60)

    def queued_task(marker):
        open(marker + ".queued", "w").close()

    if __name__ == "__main__":
        marker = sys.argv[1]
        with spawn_pool(1) as pool:
            first = pool.submit(long_task, marker)
            pool.submit(queued_task, marker)
            first.result()
    """
)


def _running(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie nobody has reaped yet has ended)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _wait_for(predicate, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@linux_only
@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGKILL])
def test_a_worker_ends_when_its_main_process_is_killed(tmp_path: Path, how: signal.Signals) -> None:
    script, marker = tmp_path / "launcher.py", tmp_path / "worker.pid"
    script.write_text(LAUNCHER)
    main = subprocess.Popen([sys.executable, str(script), str(marker)], cwd=tmp_path)
    try:
        assert _wait_for(lambda: marker.exists() and marker.read_text(), 60), "the worker never started"
        worker = int(marker.read_text())
        assert _running(worker)
        main.send_signal(how)
        main.wait(10)
        # without the pool's watcher the worker would sleep out its 60 s task, then run the queued one
        assert _wait_for(lambda: not _running(worker), 5), "the worker outlived its main process"
        assert not (tmp_path / "worker.pid.queued").exists()
    finally:
        if main.poll() is None:
            main.kill()
        if marker.exists() and marker.read_text() and _running(int(marker.read_text())):
            os.kill(int(marker.read_text()), signal.SIGKILL)


def test_a_worker_started_after_its_parent_died_exits_at_once() -> None:
    # end_with_parent's check for the race: the process it names is not (any longer) this one's parent
    code = "from crowdsim.processes import end_with_parent; import time; end_with_parent(-1); time.sleep(30)"
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert result.returncode == 1
    assert time.monotonic() - started < 30


def test_a_pool_runs_tasks_and_returns_their_results() -> None:
    with spawn_pool(2) as pool:
        assert list(pool.map(abs, [-1, -2, 3])) == [1, 2, 3]


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2"])
def test_a_bad_worker_count_is_refused(workers) -> None:
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        spawn_pool(workers)
