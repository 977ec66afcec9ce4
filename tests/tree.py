"""What a folder holds, byte for byte: to check that a refused command changed nothing, or that a
command killed -9 once its work is on disk (:func:`kill_when`) and run again ends where an
uninterrupted one does."""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path


def snapshot(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` (folders as ``/``), symlinks not followed."""
    found: dict[str, str] = {}
    if not root.exists():
        return found
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        found[rel] = "/" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return found


def kill_when(argv: Sequence[str], ready: Callable[[], bool], *, timeout: float = 300.0) -> None:
    """Run ``argv`` in a process group of its own; as soon as ``ready()`` holds, SIGKILL the whole group.

    ``ready`` looks at what is on disk (a marker, a checkpoint, a file count), so the kill follows
    observable work, wherever that lands in the command, rather than a guessed delay; the group
    takes the worker processes with it. Fails (after killing) if the command finished or failed
    before ``ready()``, or if ``ready()`` did not come within ``timeout`` seconds.
    """
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(list(argv), stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        deadline = time.monotonic() + timeout
        late = False
        while proc.poll() is None and not ready():
            if time.monotonic() > deadline:
                late = True
                break
            time.sleep(0.01)  # polling what is on disk, not waiting for a guess
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        err.seek(0)
        tail = err.read().decode(errors="replace")[-2000:]
    assert not late, f"{argv}: no work on disk in {timeout} s"
    assert proc.returncode == -signal.SIGKILL, f"{argv}: ended by itself ({proc.returncode}) before the kill:\n{tail}"


def python(code: str) -> list[str]:
    """The argv that runs ``code`` in this interpreter (and so this checkout's package)."""
    return [sys.executable, "-c", code]


def cli(*args: str) -> list[str]:
    """The argv of ``backchannel ARGS`` run by this interpreter."""
    return [sys.executable, "-m", "backchannel", *args]
