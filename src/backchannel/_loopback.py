"""A real multi-node Ray cluster on one machine, reachable from loopback alone (tests and benchmarks).

``ray start --head`` and ``ray start --address`` nodes of one CPU each, started inside a network
namespace of their own whose only interface is loopback: Ray's gRPC servers bind every interface of
their namespace, so this is how they listen on 127.0.0.1 and nothing else. Commands that drive the
cluster run in the namespace too (:meth:`LoopbackCluster.run`). The nodes stop with
:meth:`LoopbackCluster.close`, or, if the process that made them dies first, within a second of it
(a watchdog), and in any case after ``lifetime_s``. Needs root (``ip netns``) and iproute2.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["LoopbackCluster"]

PORT = 6379
ENV = {**os.environ, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0", "PYTHONUNBUFFERED": "1"}
_WATCHDOG = """
import os, subprocess, sys, time
parent, name, deadline = int(sys.argv[1]), sys.argv[2], time.monotonic() + float(sys.argv[3])
while time.monotonic() < deadline:
    try:
        os.kill(parent, 0)
    except OSError:
        break
    time.sleep(1)
for pid in subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True).stdout.split():
    try:
        os.kill(int(pid), 9)
    except OSError:
        pass
subprocess.run(["ip", "netns", "del", name])
"""


class LoopbackCluster:
    """A head node and ``workers`` worker nodes (one CPU each) in a loopback-only network namespace."""

    address = f"127.0.0.1:{PORT}"

    def __init__(self, workers: int = 1, *, lifetime_s: float = 1200.0) -> None:
        self.namespace = f"bcray{os.getpid()}"
        self.ray = str(Path(sys.executable).with_name("ray"))
        self.nodes = 0
        self.worker = ""
        """the worker node started last"""
        subprocess.run(["ip", "netns", "add", self.namespace], check=True)
        subprocess.run(["ip", "netns", "exec", self.namespace, "ip", "link", "set", "lo", "up"], check=True)
        self._watchdog = subprocess.Popen(
            [sys.executable, "-c", _WATCHDOG, str(os.getpid()), self.namespace, str(lifetime_s)], start_new_session=True
        )
        self.temp = Path(tempfile.mkdtemp(prefix="bcray", dir="/tmp"))  # short: Ray's socket paths live under it
        try:
            self.run(
                self.ray, "start", "--head", f"--port={PORT}", "--node-ip-address=127.0.0.1", "--num-cpus=1",
                "--include-dashboard=false", f"--temp-dir={self.temp}", "--node-name=head", "--disable-usage-stats",
            )  # fmt: skip
            for _ in range(workers):
                self.add_worker()
        except BaseException:
            self.close()
            raise

    def run(self, *argv: str, check: bool = True, **kw: Any) -> subprocess.CompletedProcess[str]:
        """``argv`` inside the cluster's namespace, its output captured; a failure raises with its stderr."""
        done = subprocess.run(
            ["ip", "netns", "exec", self.namespace, *argv], env=ENV, capture_output=True, text=True, **kw
        )
        if check and done.returncode != 0:
            raise RuntimeError(f"{argv}: exit status {done.returncode}\n{done.stderr[-3000:]}")
        return done

    def popen(self, *argv: str) -> subprocess.Popen[str]:
        """``argv`` started inside the namespace (stdout and stderr piped)."""
        return subprocess.Popen(
            ["ip", "netns", "exec", self.namespace, *argv],
            env=ENV,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def add_worker(self) -> str:
        """Start one more worker node of one CPU; returns its node name."""
        self.nodes += 1
        name = f"worker{self.nodes}"
        self.run(
            self.ray, "start", f"--address={self.address}", "--node-ip-address=127.0.0.1", "--num-cpus=1",
            f"--node-name={name}", "--disable-usage-stats",
        )  # fmt: skip
        self.worker = name
        return name

    def alive_nodes(self) -> int:
        """How many nodes the cluster's GCS counts alive."""
        code = f"import ray; ray.init(address={self.address!r}); print(sum(n['Alive'] for n in ray.nodes()))"
        return int(self.run(sys.executable, "-c", code).stdout.split()[-1])

    def kill_node(self, name: str) -> None:
        """SIGKILL a worker node: its raylet and every process under it (its Ray workers and agents)."""
        raylets = [
            pid
            for pid in _pids()
            if f"--node-name={name}" in _argv(pid) and _argv(pid) and _argv(pid)[0].endswith("/raylet/raylet")
        ]
        if len(raylets) != 1:
            raise RuntimeError(f"expected one raylet of node {name}, found {raylets}")
        doomed, grew = {raylets[0]}, True
        while grew:
            more = {pid for pid in _pids() if _ppid(pid) in doomed} - doomed
            doomed |= more
            grew = bool(more)
        for pid in doomed:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    def close(self) -> None:
        """Kill every process of the namespace, remove it and the nodes' temporary folder."""
        pids = subprocess.run(["ip", "netns", "pids", self.namespace], capture_output=True, text=True).stdout.split()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
        subprocess.run(["ip", "netns", "del", self.namespace], capture_output=True)
        shutil.rmtree(self.temp, ignore_errors=True)
        self._watchdog.kill()
        self._watchdog.wait()

    def __enter__(self) -> LoopbackCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _pids() -> list[int]:
    return [int(p) for p in os.listdir("/proc") if p.isdigit()]


def _argv(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _ppid(pid: int) -> int:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return -1
