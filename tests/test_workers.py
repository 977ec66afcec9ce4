"""Pool workers end with the process that started them, even when it is killed without a word."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

PARENT = """
import os, sys, time
from pathlib import Path
from backchannel._workers import spawn_pool

if __name__ == "__main__":
    with spawn_pool(1) as pool:
        worker = pool.submit(os.getpid).result()
        Path(sys.argv[1]).write_text(str(worker))
        pool.submit(time.sleep, 300).result()  # a long piece of work, still running when this process dies
"""


def _ended(pid: int) -> bool:
    """Gone, or a zombie that nobody reaps (a container's pid 1 may not)."""
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
    return "\nState:\tZ" in state


def test_a_worker_ends_when_its_parent_is_killed(tmp_path: Path) -> None:
    script, pid_file = tmp_path / "parent.py", tmp_path / "worker.pid"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file)])
    try:
        deadline = time.monotonic() + 120
        while not (pid_file.exists() and pid_file.read_text()):
            assert parent.poll() is None, "the parent exited before its worker started"
            assert time.monotonic() < deadline, "the worker did not start"
            time.sleep(0.05)  # polling observable state (the pid file), not a fixed wait
        worker = int(pid_file.read_text())
        assert not _ended(worker)
        os.kill(parent.pid, signal.SIGKILL)  # no shutdown, no atexit: only the worker's own watch can end it
        parent.wait(30)
        deadline = time.monotonic() + 30
        while not _ended(worker):
            assert time.monotonic() < deadline, "the worker outlived its parent by 30 s"
            time.sleep(0.05)
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_pool_worker_runs_one_thread_per_library() -> None:
    from backchannel._threads import _THREAD_VARIABLES
    from backchannel._workers import spawn_pool

    with spawn_pool(1) as pool:
        seen = [pool.submit(os.getenv, name).result() for name in _THREAD_VARIABLES]
    assert seen == ["1"] * len(_THREAD_VARIABLES)
