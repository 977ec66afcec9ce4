"""Servers of the agent for its tests: the ASGI app in process or ``serve`` (picows) in a process of its own,
behind one interface, and the small helpers the server tests share."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx2 as httpx
import numpy as np
import pytest
from starlette.testclient import TestClient

from backchannel.agent import Agent, ServerConfig, create_app, load_agent_model


def start(**extra: Any) -> str:
    message = {"type": "session.start", "protocol": "bc/1", "audio": {"encoding": "pcm_s16le", "sample_rate": 16000}}
    message.update(pace="free", **extra)
    return json.dumps(message)


def pcm(audio: np.ndarray) -> np.ndarray:
    return (np.clip(audio, -1, 1) * 32767).astype(np.int16)


def offline(run: Path, samples: np.ndarray, seed: int = 0) -> list[tuple[int, str, bool]]:
    agent = Agent(run, seed=seed)
    return [(d.step, "laugh" if d.laughing else "none", d.onset) for d in agent.push(samples)]


def errors_of(ws: Any, *texts_or_bytes: str | bytes) -> list[str]:
    codes = []
    for item in texts_or_bytes:
        (ws.send_bytes if isinstance(item, bytes) else ws.send_text)(item)
        message = ws.receive_json()
        if message["type"] == "error":
            codes.append(message["code"])
    return codes


def start_server(run: Path, tmp_path: Path, **config: Any) -> tuple[Any, int]:
    """``serve`` (picows) of ``run`` in its own process on a free loopback port, with ``ServerConfig(**config)``;
    returns the process and its port once it listens (it stops by itself after 900 s)."""
    import subprocess
    import sys
    import time

    port_file = tmp_path / f"port-{len(list(tmp_path.glob('port-*')))}"
    code = (
        "import json, sys; from pathlib import Path; "
        "from backchannel.agent import ServerConfig, load_agent_model, serve; "
        "serve(load_agent_model(sys.argv[1]), port=0, lifetime_s=900, config=ServerConfig(**json.loads(sys.argv[3])), "
        "ready=lambda port, stop: Path(sys.argv[2]).write_text(str(port)))"
    )
    process = subprocess.Popen([sys.executable, "-c", code, str(run), str(port_file), json.dumps(config)])
    deadline = time.monotonic() + 120
    while not (port_file.exists() and port_file.read_text()):
        assert process.poll() is None, "the server exited before it listened"
        assert time.monotonic() < deadline, "the server did not start listening"
        time.sleep(0.05)  # polling the observable state (the port file), not a fixed wait
    return process, int(port_file.read_text())


def stop_server(process: Any) -> None:
    process.terminate()
    assert process.wait(30) is not None


class RealSocket:
    """A real WebSocket (the websockets client) with the methods of Starlette's test socket that the
    tests use, so one test drives the ASGI app in process and the picows server over loopback alike."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self.connection = connect(url, compression=None, max_size=2**24)

    def __enter__(self) -> RealSocket:
        self.ws = self.connection.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.connection.__exit__(None, None, None)

    def send_text(self, text: str) -> None:
        self.ws.send(text)

    def send_bytes(self, data: bytes) -> None:
        self.ws.send(data)

    def receive_json(self) -> Any:
        return json.loads(self.ws.recv(timeout=30))

    def close_code(self) -> int | None:
        """The code of the server's close frame, once the connection is closed."""
        from websockets.exceptions import ConnectionClosed

        with pytest.raises(ConnectionClosed) as closed:
            self.ws.recv(timeout=30)
        assert closed.value.rcvd is not None, "the server closed without a close frame"
        return closed.value.rcvd.code


class Transports:
    """The ASGI app (Starlette's TestClient) or the picows server (``serve`` over loopback) of one
    model and config, behind one interface: ``websocket()`` and ``get(path)``."""

    def __init__(self, transport: str, run: Path, tmp_path: Path, **config: Any) -> None:
        self.transport = transport
        if transport == "asgi":
            self.client = TestClient(create_app(load_agent_model(run), ServerConfig(**config)))
            self.client.__enter__()
        else:
            self.process, self.port = start_server(run, tmp_path, **config)

    def websocket(self, query: str = "") -> Any:
        if self.transport == "asgi":
            return self.client.websocket_connect("/ws" + query)
        return RealSocket(f"ws://127.0.0.1:{self.port}/ws{query}")

    def get(self, path: str) -> Any:
        if self.transport == "asgi":
            return self.client.get(path)
        return httpx.get(f"http://127.0.0.1:{self.port}{path}", timeout=30)

    def close(self) -> None:
        if self.transport == "asgi":
            self.client.__exit__(None, None, None)
        else:
            stop_server(self.process)


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for process {pid}")


def worker_pids(server: Any) -> set[int]:
    """The pids of the ``--workers`` processes of the server process ``server`` (a ``subprocess.Popen``)."""
    found = set()
    for child in Path(f"/proc/{server.pid}/task/{server.pid}/children").read_text().split():
        try:
            if "spawn_main" in Path(f"/proc/{child}/cmdline").read_text():
                found.add(int(child))
        except FileNotFoundError:  # it ended (and was reaped) since the list was read
            pass
    return found


def start_workers(run: Path, tmp_path: Path, workers: int = 2) -> tuple[Any, int]:
    """``agent serve --workers`` of ``run`` in its own process (the CLI) on a free loopback port; returns the
    process and its port once its port file is written (it stops by itself after 300 s)."""
    import subprocess
    import sys
    import time

    port_file = tmp_path / "port"
    argv = [sys.executable, "-m", "backchannel", "agent", "serve", str(run), "--port", "0", "--workers", str(workers)]
    process = subprocess.Popen([*argv, "--lifetime", "300", "--port-file", str(port_file)])
    deadline = time.monotonic() + 240
    while not (port_file.exists() and port_file.read_text()):
        assert process.poll() is None and time.monotonic() < deadline, "the server did not start listening"
        time.sleep(0.05)  # polling the observable state (the port file), not a fixed wait
    return process, int(port_file.read_text())
