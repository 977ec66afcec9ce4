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
from agent_servers import (
    RealSocket,
    Transports,
    errors_of,
    offline,
    pcm,
    rss_mib,
    start,
    start_server,
    start_workers,
    stop_server,
    worker_pids,
)
from backchannel.agent import AsyncClient, Client, ServerError, create_app, load_agent_model, serve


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


def test_bad_input_gets_a_coded_error_and_the_server_keeps_serving(
    runs: dict[str, Path], transport: str, tmp_path: Path
) -> None:
    server = Transports(transport, runs["mlp"], tmp_path, max_frame_s=0.5)
    good = pcm(user_audio(runs["wav"], 1.5))
    try:
        fatal = {
            "no_session": [b"\x00\x00" * 160],
            "bad_protocol": [start(protocol="bc/9")],
            "bad_format": [json.dumps({"type": "session.start", "audio": {"encoding": "opus"}})],
            "bad_frame": [start(), b"\x00" * 321],
            "frame_too_large": [start(), b"\x00\x00" * 16000],
            "session_exists": [start(), start()],
        }
        for code, sequence in fatal.items():
            with server.websocket() as ws:
                for item in sequence[:-1]:
                    (ws.send_bytes if isinstance(item, bytes) else ws.send_text)(item)
                    assert ws.receive_json()["type"] == "session.started"
                assert errors_of(ws, sequence[-1]) == [code], code
                if transport == "picows":  # the close frame's code says what kind of error it was
                    assert ws.close_code() == (
                        1008 if code in ("no_session", "session_exists", "bad_protocol") else 1003
                    )
        for rate in (1000, 16001, "16000"):
            with server.websocket() as ws:
                bad = {"type": "session.start", "audio": {"encoding": "pcm_s16le", "sample_rate": rate}}
                assert errors_of(ws, json.dumps(bad)) == ["bad_format"]
        # recoverable: the session goes on and still decides
        with server.websocket() as ws:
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
        metrics = server.get("/metrics").text
        assert 'backchannel_errors_total{code="bad_frame"} 1' in metrics
        assert server.get("/health").json()["status"] == "ok"
        assert server.get("/nothing").status_code == 404
    finally:
        server.close()


def test_a_failing_network_ends_that_session_with_an_internal_error(runs: dict[str, Path]) -> None:
    """The features or the network raising mid-stream: the session gets ``internal`` (1011) and ends,
    its batcher row is given back, and the next session on the same server decides as offline."""
    model = load_agent_model(runs["mlp"])
    good_step = model.backend.step

    def failing_step(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("the network's weights went away")

    samples = pcm(user_audio(runs["wav"], 2.0))
    with TestClient(create_app(model)) as client:
        model.backend.step = failing_step  # type: ignore[method-assign]
        with client.websocket_connect("/ws") as ws:
            assert errors_of(ws, start()) == []
            ws.send_bytes(samples[:16000].tobytes())  # 1 s: the first state, so the network is asked
            message = ws.receive_json()
            assert message["code"] == "internal" and "weights went away" in message["message"]
        model.backend.step = good_step  # type: ignore[method-assign]
        with client.websocket_connect("/ws") as ws:
            ws.send_text(start())
            ws.receive_json()
            ws.send_bytes(samples[:16000].tobytes())
            ws.send_bytes(samples[16000:].tobytes())
            ws.send_text(json.dumps({"type": "session.end"}))
            got = []
            while (message := ws.receive_json())["type"] != "session.ended":
                got.append((message["step"], message["action"], message["onset"]))
        assert got == offline(runs["mlp"], samples.astype(np.float32) / 32768)
        assert client.get("/health").json()["sessions"] == 0


def test_the_websocket_layer_reassembles_fragments_and_closes_on_broken_frames(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    """picows hands the server frames, not messages: a fragmented frame of audio decides as a whole one;
    text that is not UTF-8 closes with 1007, a message beyond 1 MiB with 1009, and the server goes on."""
    from websockets.exceptions import ConnectionClosed

    process, port = start_server(runs["mlp"], tmp_path)
    url = f"ws://127.0.0.1:{port}/ws"
    samples = pcm(user_audio(runs["wav"], 2.0))[:14400]  # 0.9 s: one frame within max_frame_s
    try:
        with RealSocket(url) as ws:
            ws.send_text(start())
            assert ws.receive_json()["type"] == "session.started"
            data = samples.tobytes()
            ws.ws.send([data[i : i + 999] for i in range(0, len(data), 999)])  # one message in 999-byte fragments
            ws.send_text(json.dumps({"type": "session.end"}))
            got = []
            while (message := ws.receive_json())["type"] != "session.ended":
                got.append((message["step"], message["action"], message["onset"]))
        assert got == offline(runs["mlp"], samples.astype(np.float32) / 32768)
        with RealSocket(url) as ws:
            ws.ws.send(b"\xff\xfe{", text=True)
            assert ws.close_code() == 1009 - 2  # 1007: invalid frame payload data
        with RealSocket(url) as ws:
            ws.send_text(start())
            ws.receive_json()
            try:
                ws.send_bytes(bytes(2**20 + 2))
            except ConnectionClosed:
                pass  # closed while the rest was still being sent
            assert ws.close_code() == 1009
        assert httpx.get(f"http://127.0.0.1:{port}/health", timeout=30).json()["status"] == "ok"
    finally:
        stop_server(process)


def test_a_client_that_never_reads_is_held_back_not_buffered(runs: dict[str, Path], tmp_path: Path) -> None:
    """A flood faster than real time from a client that never reads its replies: once its unsent replies
    pass the transport's high-water mark the server stops reading it (TCP back-pressure holds the client),
    its memory stays bounded, and another client is decided exactly as offline meanwhile."""
    import socket
    import time

    from websockets.sync.client import connect

    from backchannel.config import FeatureConfig
    from backchannel.features import frame_feature_names

    process, port = start_server(runs["mlp"], tmp_path)
    url = f"ws://127.0.0.1:{port}/ws"
    samples = pcm(user_audio(runs["wav"], 2.0))
    frame = samples[:16000].tobytes()  # 1 s: 40 decisions of replies per frame
    sent = {"frames": 0}
    # its own keepalive off: the server stops reading it by design, so its pings would go unanswered
    flood = connect(url, compression=None, legacy=True, ping_interval=None)

    def push() -> None:
        try:
            for _ in range(4000):  # 4,000 s of audio, 160,000 decisions: far beyond any buffer
                flood.send(frame)
                sent["frames"] += 1
        except Exception:
            pass  # the test closed the socket under it

    pusher = threading.Thread(target=push, daemon=True)
    try:
        flood.send(start(features=list(frame_feature_names(FeatureConfig()))))  # big replies fill buffers sooner
        before = rss_mib(process.pid)
        pusher.start()
        deadline = time.monotonic() + 120
        while 'backchannel_reading_paused_total{reason="unread"}' not in (
            httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=30).text
        ):
            assert pusher.is_alive(), f"the flood of {sent['frames']} frames was read whole: nothing held it back"
            assert time.monotonic() < deadline, f"the server never held back the client that does not read: {sent}"
            time.sleep(0.05)  # polling the observable state (the server's metrics), not a fixed wait
        with Client(url, pace="free") as c:
            got = c.send(samples)
            rest, _ = c.end()
        assert [(m["step"], m["action"], m["onset"]) for m in got + rest] == offline(
            runs["mlp"], samples.astype(np.float32) / 32768
        )
        assert pusher.is_alive() and sent["frames"] < 4000, "the flood was not held back"
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=30).text
        unsent = int(metrics.split("backchannel_unsent_bytes ")[1].split()[0])
        # the model and the libraries were put out of the collector's sight before the server listened
        assert int(metrics.split("backchannel_gc_frozen_objects ")[1].split()[0]) > 10_000
        assert unsent < 2**18, f"{unsent} bytes of replies wait for the client that does not read: they pile up"
        grown = rss_mib(process.pid) - before
        assert grown < 64, f"the server's memory grew {grown:.0f} MiB under a client that does not read"
    finally:
        flood.socket.shutdown(socket.SHUT_RDWR)  # unblocks the pusher's send
        pusher.join(30)
        stop_server(process)


def test_a_token_is_required_when_set(runs: dict[str, Path], transport: str, tmp_path: Path) -> None:
    server = Transports(transport, runs["mlp"], tmp_path, token="s3cret")
    try:
        with server.websocket("?token=wrong") as ws:
            assert ws.receive_json()["code"] == "unauthorized"
        with server.websocket("?token=s3cret") as ws:
            assert errors_of(ws, start()) == []
    finally:
        server.close()
    with pytest.raises(Exception, match="needs --token"):
        serve(load_agent_model(runs["mlp"]), host="0.0.0.0")


@pytest.fixture
def server(runs: dict[str, Path], tmp_path: Path) -> Any:
    """``agent serve`` in its own process on a free loopback port (its port written to a file once it
    listens), stopped at the end and, whatever happens, after 900 s."""
    import subprocess
    import sys
    import time

    port_file = tmp_path / "port"
    code = (
        "import sys; from pathlib import Path; from backchannel.agent import load_agent_model, serve; "
        "serve(load_agent_model(sys.argv[1]), port=0, lifetime_s=900, "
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

    # Its own keepalive off: the server stops reading a client that does not read, so that client's pings
    # go unanswered, and on a loaded machine (the block below outliving 20 s + 20 s) it would end itself.
    with connect(url, ping_interval=None) as stalled:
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
        workers = worker_pids(process)
        assert len(workers) == 2, f"expected two worker processes, found {workers}"
    finally:
        process.terminate()
        assert process.wait(30) is not None


def test_a_worker_killed_after_it_served_is_replaced_however_often(runs: dict[str, Path], tmp_path: Path) -> None:
    """``--workers 2``: a worker that was serving and dies is replaced each time, however soon; only workers
    that end before they are ready count towards stopping the server (the test below)."""
    import os
    import signal
    import time

    process, port = start_workers(runs["mlp"], tmp_path)
    try:
        deadline = time.monotonic() + 240
        health = f"http://127.0.0.1:{port}/health"
        killed: set[int] = set()
        for _ in range(6):  # more than the five failed starts that stop the server
            pid = httpx.get(health, timeout=60).json()["pid"]  # it answered, so it was ready
            assert pid in worker_pids(process) and pid not in killed
            os.kill(pid, signal.SIGKILL)
            killed.add(pid)
            while len(worker_pids(process) - killed) < 2:
                assert process.poll() is None, f"the server stopped after {len(killed)} killed workers"
                assert time.monotonic() < deadline, "no worker took the killed one's place"
                time.sleep(0.05)
        assert httpx.get(health, timeout=60).json()["pid"] not in killed
        assert process.poll() is None
    finally:
        process.terminate()
        assert process.wait(30) is not None


def test_workers_that_cannot_start_stop_the_server_with_a_clear_error(runs: dict[str, Path], tmp_path: Path) -> None:
    """``--workers``: a dead worker is replaced, but one that cannot start (its model file gone) would be
    replaced forever; after five in a row that end before they are ready the server stops with an error naming
    why (counted by readiness, not by time, so a slow machine's imports do not hide it)."""
    import dataclasses
    import shutil

    from backchannel.errors import BackchannelError

    shutil.copytree(runs["mlp"], tmp_path / "run")
    model = load_agent_model(tmp_path / "run")
    shutil.rmtree(tmp_path / "run")  # the workers load the model from its source, which is gone
    with pytest.raises(BackchannelError, match="ended before it was ready to serve 5 times in a row"):
        serve(dataclasses.replace(model, source=str(tmp_path / "run")), port=0, workers=2, lifetime_s=120)
