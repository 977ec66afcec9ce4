"""The bc/1 server: decisions as the in-process agent's, bad input a coded error, nobody waits on a stalled client."""

from __future__ import annotations

import asyncio
import json
import threading
from pathlib import Path
from typing import Any

import httpx2 as httpx
import numpy as np
import pytest
from starlette.testclient import TestClient

from agent_fixtures import user_audio
from backchannel.agent import Agent, AsyncClient, Client, ServerConfig, ServerError, create_app, load_agent_model, serve


def start(**extra: Any) -> str:
    message = {"type": "session.start", "protocol": "bc/1", "audio": {"encoding": "pcm_s16le", "sample_rate": 16000}}
    message.update(pace="free", **extra)
    return json.dumps(message)


def pcm(audio: np.ndarray) -> np.ndarray:
    return (np.clip(audio, -1, 1) * 32767).astype(np.int16)


def offline(run: Path, samples: np.ndarray, seed: int = 0) -> list[tuple[int, str, bool]]:
    agent = Agent(run, seed=seed)
    return [(d.step, "laugh" if d.laughing else "none", d.onset) for d in agent.push(samples)]


@pytest.mark.parametrize("kind", ["mlp", "fc-lstm"])
def test_the_server_decides_as_the_agent_does(runs: dict[str, Path], kind: str) -> None:
    samples = pcm(user_audio(runs["wav"], 4.0))
    app = create_app(load_agent_model(runs[kind]))
    with TestClient(app) as client, client.websocket_connect("/ws") as ws:
        ws.send_text(start(policy={"seed": 0}))
        started = ws.receive_json()
        assert started["type"] == "session.started" and started["hop_ms"] == 25
        got = []
        for at in range(0, len(samples), 320):  # 20 ms frames
            ws.send_bytes(samples[at : at + 320].tobytes())
        ws.send_text(json.dumps({"type": "session.end"}))
        while (message := ws.receive_json())["type"] != "session.ended":
            assert message["type"] == "decision"
            got.append((message["step"], message["action"], message["onset"]))
        assert message["steps"] == len(samples) // 400
    assert got == offline(runs[kind], samples.astype(np.float32) / 32768)


def errors_of(ws: Any, *texts_or_bytes: str | bytes) -> list[str]:
    codes = []
    for item in texts_or_bytes:
        (ws.send_bytes if isinstance(item, bytes) else ws.send_text)(item)
        message = ws.receive_json()
        if message["type"] == "error":
            codes.append(message["code"])
    return codes


def test_bad_input_gets_a_coded_error_and_the_server_keeps_serving(runs: dict[str, Path]) -> None:
    app = create_app(load_agent_model(runs["mlp"]), ServerConfig(max_frame_s=0.5))
    good = pcm(user_audio(runs["wav"], 1.5))
    with TestClient(app) as client:
        fatal = {
            "no_session": [b"\x00\x00" * 160],
            "bad_protocol": [start(protocol="bc/9")],
            "bad_format": [json.dumps({"type": "session.start", "audio": {"encoding": "opus"}})],
            "bad_frame": [start(), b"\x00" * 321],
            "frame_too_large": [start(), b"\x00\x00" * 16000],
            "session_exists": [start(), start()],
        }
        for code, sequence in fatal.items():
            with client.websocket_connect("/ws") as ws:
                for item in sequence[:-1]:
                    (ws.send_bytes if isinstance(item, bytes) else ws.send_text)(item)
                    assert ws.receive_json()["type"] == "session.started"
                assert errors_of(ws, sequence[-1]) == [code], code
        for rate in (1000, 16001, "16000"):
            with client.websocket_connect("/ws") as ws:
                bad = {"type": "session.start", "audio": {"encoding": "pcm_s16le", "sample_rate": rate}}
                assert errors_of(ws, json.dumps(bad)) == ["bad_format"]
        # recoverable: the session goes on and still decides
        with client.websocket_connect("/ws") as ws:
            assert errors_of(ws, start()) == []
            assert errors_of(ws, "{not json", json.dumps({"type": "dance"}), json.dumps([1, 2])) == [
                "bad_json",
                "unknown_type",
                "bad_message",
            ]
            ws.send_text(json.dumps({"type": "ping", "t": 7}))
            assert ws.receive_json() == {"type": "pong", "t": 7}
            ws.send_bytes(good[:1600].tobytes())
            assert ws.receive_json()["type"] == "decision"
        metrics = client.get("/metrics").text
        assert 'backchannel_errors_total{code="bad_frame"} 1' in metrics
        assert client.get("/health").json()["status"] == "ok"


def test_a_token_is_required_when_set(runs: dict[str, Path]) -> None:
    app = create_app(load_agent_model(runs["mlp"]), ServerConfig(token="s3cret"))
    with TestClient(app) as client:
        with client.websocket_connect("/ws?token=wrong") as ws:
            assert errors_of(ws, start()) == ["unauthorized"] or ws.receive_json()["code"] == "unauthorized"
        with client.websocket_connect("/ws?token=s3cret") as ws:
            assert errors_of(ws, start()) == []
    with pytest.raises(Exception, match="needs --token"):
        serve(load_agent_model(runs["mlp"]), host="0.0.0.0")


@pytest.fixture
def server(runs: dict[str, Path], tmp_path: Path) -> Any:
    """``agent serve`` in its own process on a free loopback port (its port written to a file once it
    listens), stopped at the end and, whatever happens, after 180 s."""
    import subprocess
    import sys
    import time

    port_file = tmp_path / "port"
    code = (
        "import sys; from pathlib import Path; from backchannel.agent import load_agent_model, serve; "
        "serve(load_agent_model(sys.argv[1]), port=0, lifetime_s=180, "
        "ready=lambda port, stop: Path(sys.argv[2]).write_text(str(port)))"
    )
    process = subprocess.Popen([sys.executable, "-c", code, str(runs["fc-lstm"]), str(port_file)])
    deadline = time.monotonic() + 120
    while not (port_file.exists() and port_file.read_text()):
        assert process.poll() is None, "the server exited before it listened"
        assert time.monotonic() < deadline, "the server did not start listening"
        time.sleep(0.05)  # polling the observable state (the port file), not a fixed wait
    yield {"port": int(port_file.read_text()), "pid": process.pid}
    process.terminate()
    assert process.wait(30) is not None


def test_clients_over_a_real_server_and_a_stalled_one_delays_nobody(runs: dict[str, Path], server: Any) -> None:
    url = f"ws://127.0.0.1:{server['port']}/ws"
    a = pcm(user_audio(runs["wav"], 2.0))
    b = a[::-1].copy()
    # a client that starts a session, sends audio and never reads: its replies pile up on its own socket only
    from websockets.sync.client import connect

    with connect(url) as stalled:
        stalled.send(start())
        for _ in range(50):
            stalled.send(a[:16000].tobytes())
        results: dict[str, list[tuple[int, str, bool]]] = {}

        failures: list[BaseException] = []

        def sync_client(name: str, samples: np.ndarray) -> None:
            try:
                streamed(name, samples)
            except BaseException as exc:  # re-raised in the test's own thread below
                failures.append(exc)

        def streamed(name: str, samples: np.ndarray) -> None:
            got = []
            with Client(url, pace="free") as c:
                for at in range(0, len(samples), 1000):  # chunks that are not whole frames: the client frames them
                    got += c.send(samples[at : at + 1000])
                rest, ended = c.end()
                got += rest
            assert ended["steps"] == len(samples) // 400
            results[name] = [(m["step"], m["action"], m["onset"]) for m in got]

        async def async_client(samples: np.ndarray) -> list[tuple[int, str, bool]]:
            async with AsyncClient(url, pace="free") as c:
                got = []
                for at in range(0, len(samples), 640):
                    got += await c.send(samples[at : at + 640])
                rest, _ = await c.end()
            return [(m["step"], m["action"], m["onset"]) for m in got + rest]

        threads = [threading.Thread(target=sync_client, args=(n, x)) for n, x in (("a", a), ("b", b))]
        for t in threads:
            t.start()
        results["async"] = asyncio.run(async_client(a))
        for t in threads:
            t.join(120)
        for failure in failures:
            raise failure
    reference = offline(runs["fc-lstm"], a.astype(np.float32) / 32768)
    assert results["a"] == reference and results["async"] == reference
    assert results["b"] == offline(runs["fc-lstm"], b.astype(np.float32) / 32768)
    metrics = httpx.get(f"http://127.0.0.1:{server['port']}/metrics").text
    assert "backchannel_sessions_total 4" in metrics
    with pytest.raises(ServerError, match="bad_format"), Client(url, sample_rate=1234):
        pass


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for process {pid}")


def test_thousands_of_sessions_leave_memory_flat(runs: dict[str, Path], server: Any) -> None:
    """A soak: 1,800 sessions open, stream past the first state and close (one in three abruptly, mid-stream);
    the server's memory after the last 1,500 is where it was after the first 300, and no session is left."""
    from websockets.asyncio.client import connect

    url = f"ws://127.0.0.1:{server['port']}/ws"
    audio = pcm(user_audio(runs["wav"], 1.2)).tobytes()  # 48 steps: the network steps for 8 of them

    async def one(k: int) -> None:
        async with connect(url, compression=None) as ws:
            await ws.send(start())
            assert json.loads(await ws.recv())["type"] == "session.started"
            await ws.send(audio[: len(audio) // 2])
            if k % 3 == 0:
                return  # gone without session.end, its second half never sent
            await ws.send(audio[len(audio) // 2 :])
            await ws.send(json.dumps({"type": "session.end"}))
            async for raw in ws:
                if json.loads(raw)["type"] == "session.ended":
                    return

    async def sessions(count: int, at_once: int = 16) -> None:
        for first in range(0, count, at_once):
            await asyncio.gather(*(one(k) for k in range(first, min(count, first + at_once))))

    asyncio.run(sessions(300))
    before = rss_mib(server["pid"])
    asyncio.run(sessions(1500))
    after = rss_mib(server["pid"])
    health = httpx.get(f"http://127.0.0.1:{server['port']}/health").json()
    metrics = httpx.get(f"http://127.0.0.1:{server['port']}/metrics").text
    assert "backchannel_sessions_total 1800" in metrics
    assert health["sessions"] == 0
    assert after - before < 16, f"memory grew {after - before:.1f} MiB over 1,500 sessions ({before:.0f} MiB before)"


def test_workers_share_one_port_and_decide_as_the_agent_does(runs: dict[str, Path], tmp_path: Path) -> None:
    """``agent serve --workers 2``: two server processes behind one socket, each session decided as offline."""
    import subprocess
    import sys
    import time

    port_file = tmp_path / "port"
    argv = [sys.executable, "-m", "backchannel", "agent", "serve", str(runs["mlp"]), "--port", "0"]
    process = subprocess.Popen([*argv, "--workers", "2", "--lifetime", "120", "--port-file", str(port_file)])
    try:
        deadline = time.monotonic() + 120
        while not (port_file.exists() and port_file.read_text()):
            assert process.poll() is None, "the server exited before it listened"
            assert time.monotonic() < deadline, "the server did not start listening"
            time.sleep(0.05)  # polling the observable state (the port file), not a fixed wait
        url = f"ws://127.0.0.1:{port_file.read_text()}/ws"
        samples = pcm(user_audio(runs["wav"], 2.0))
        reference = offline(runs["mlp"], samples.astype(np.float32) / 32768)

        async def one() -> list[tuple[int, str, bool]]:
            async with AsyncClient(url, pace="free") as c:
                got = await c.send(samples)
                rest, _ = await c.end()
            return [(m["step"], m["action"], m["onset"]) for m in got + rest]

        async def many() -> list[list[tuple[int, str, bool]]]:
            return list(await asyncio.gather(*(one() for _ in range(6))))

        assert all(result == reference for result in asyncio.run(many()))
        children = Path(f"/proc/{process.pid}/task/{process.pid}/children").read_text().split()
        workers = [c for c in children if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
        assert len(workers) == 2, f"expected two worker processes, found {children}"
    finally:
        process.terminate()
        assert process.wait(30) is not None
