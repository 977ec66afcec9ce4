"""The bc/1 server under abuse: refused starts hold nothing, JSON is bounded, idle sockets are closed and
counted, and the WebSocket layer answers what RFC 6455 wants (issue 31)."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

import httpx2 as httpx
import pytest
from starlette.testclient import TestClient

import agent_servers as servers
from agent_fixtures import user_audio
from agent_servers import Transports, errors_of, pcm, rss_mib, start
from backchannel.agent import create_app, load_agent_model


def metric(text: str, name: str) -> float:
    """The value of the unlabelled Prometheus sample ``name`` in ``text``."""
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"no {name} in the metrics")


def start_with(policy: Any = None, **fields: Any) -> str:
    """A session.start with ``policy`` and ``fields`` (``audio`` merged into the default audio object)."""
    message: dict[str, Any] = json.loads(start())
    message["audio"].update(fields.pop("audio", {}))
    if policy is not None:
        message["policy"] = policy
    message.update(fields)
    return json.dumps(message)


BAD_STARTS = [
    start_with({"seed": -1}),
    start_with({"seed": 2**64}),
    start_with({"seed": "1"}),
    start_with({"seed": True}),
    start_with({"seed": 1.5}),
    start_with({"threshold": "0.5"}),
    start_with({"threshold": True}),
    start_with({"threshold": 2}),
    start_with({"min_gap_ms": -1}),
    start_with({"min_gap_ms": "100"}),
    start_with([1]),
    start_with(audio={"channels": True}),
    start_with(audio={"channels": 2}),
    start_with(audio={"sample_rate": 16000.0}),
    start_with(session_id=5),
    start_with(emit=1),
    start_with(pace=["free"]),
]
"""session.start messages with one field of a wrong type or value each (``bad_format``)"""


def test_every_field_of_session_start_is_checked_before_a_row_is_taken(
    runs: dict[str, Path], transport: str, tmp_path: Path
) -> None:
    """Each bad field is a ``bad_format`` (close 1003), and no refused start holds a batcher row."""
    server = Transports(transport, runs["mlp"], tmp_path)
    try:
        for bad in BAD_STARTS:
            with server.websocket() as ws:
                assert errors_of(ws, bad) == ["bad_format"], bad
                if transport == "picows":
                    assert ws.close_code() == 1003
        metrics = server.get("/metrics").text
        assert metric(metrics, "backchannel_batcher_rows_held") == 0
        assert metric(metrics, "backchannel_connections") == 0
        with server.websocket() as ws:  # the limits of a good start are accepted
            assert errors_of(ws, start_with({"seed": 2**64 - 1, "threshold": 1, "min_gap_ms": 0})) == []
    finally:
        server.close()


def test_a_thousand_refused_starts_leave_no_row_and_no_memory(runs: dict[str, Path], tmp_path: Path) -> None:
    """1,000 refused starts (``seed: -1`` and the other bad fields) against ``serve``: every one answered
    ``bad_format`` with close 1003, none holds a batcher row, and the server's memory stays within 5 MiB."""
    from websockets.asyncio.client import connect

    process, port = servers.start_server(runs["mlp"], tmp_path)
    url = f"ws://127.0.0.1:{port}/ws"

    async def refused(k: int) -> int:
        async with connect(url, compression=None) as ws:
            await ws.send(BAD_STARTS[k % len(BAD_STARTS)])
            assert json.loads(await ws.recv())["code"] == "bad_format"
            await ws.wait_closed()
            assert ws.close_code is not None
            return ws.close_code

    async def many(first: int, count: int, at_once: int = 16) -> list[int]:
        codes: list[int] = []
        for at in range(first, first + count, at_once):
            codes += await asyncio.gather(*(refused(k) for k in range(at, min(first + count, at + at_once))))
        return codes

    try:
        warm = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=30).text
        asyncio.run(many(0, 200))  # the server's own allocations settle first
        before = rss_mib(process.pid)
        codes = asyncio.run(many(200, 1000))
        grown = rss_mib(process.pid) - before
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=30).text
        assert set(codes) == {1003}
        assert metric(metrics, "backchannel_batcher_rows_held") == 0
        rows = metric(metrics, "backchannel_batcher_rows")
        assert rows == metric(warm, "backchannel_batcher_rows"), "a refused start took a row"
        assert 'backchannel_errors_total{code="bad_format"} 1200' in metrics
        assert grown < 5, f"the server's memory grew {grown:.1f} MiB over 1,000 refused starts"
    finally:
        servers.stop_server(process)


def test_the_server_is_warm_before_it_says_it_is_ready(runs: dict[str, Path], tmp_path: Path) -> None:
    """The port file appears once the features and the network have stepped (rows made for the warm-up,
    given back), before any client: the first sessions do not pay for first calls."""
    process, port = servers.start_server(runs["mlp"], tmp_path)
    try:
        metrics = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=30).text
        assert metric(metrics, "backchannel_batcher_rows") == 4 and metric(metrics, "backchannel_sessions_total") == 0
        assert metric(metrics, "backchannel_batcher_rows_held") == 0
        assert metric(metrics, "backchannel_network_batches_total") == 0, "the warm-up was counted as serving"
    finally:
        servers.stop_server(process)


def test_a_session_whose_stream_cannot_be_made_gives_its_row_back(
    runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Whatever fails once the row is taken (here the stream's constructor): an ``internal`` error, close
    1011, and the row free again for the next session, which decides."""
    import backchannel.agent._protocol as protocol

    good_stream = protocol.Stream

    def failing_stream(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("no stream today")

    samples = pcm(user_audio(runs["wav"], 1.2))[:14400]  # 0.9 s: one frame within max_frame_s
    with TestClient(create_app(load_agent_model(runs["mlp"]))) as client:
        monkeypatch.setattr(protocol, "Stream", failing_stream)
        with client.websocket_connect("/ws") as ws:
            ws.send_text(start())
            message = ws.receive_json()
            assert message["code"] == "internal" and "no stream today" in message["message"]
        metrics = client.get("/metrics").text
        assert metric(metrics, "backchannel_batcher_rows_held") == 0
        assert metric(metrics, "backchannel_batcher_rows") == 1
        monkeypatch.setattr(protocol, "Stream", good_stream)
        with client.websocket_connect("/ws") as ws:
            assert errors_of(ws, start(), samples.tobytes()) == []
        metrics = client.get("/metrics").text
        assert metric(metrics, "backchannel_batcher_rows") == 1, "the failed session's row was not reused"
        assert metric(metrics, "backchannel_sessions") == 0


def test_json_beyond_its_bounds_is_bad_json_and_the_session_goes_on(
    runs: dict[str, Path], transport: str, tmp_path: Path
) -> None:
    """Nesting 1,000 deep, an integer of 5,000 digits, a text of 20,000 characters, NaN: each ``bad_json``
    (where Python's parser alone would raise RecursionError or ValueError), and the session still decides."""
    server = Transports(transport, runs["mlp"], tmp_path)
    samples = pcm(user_audio(runs["wav"], 1.2))[:14400]  # 0.9 s: one frame within max_frame_s
    try:
        with server.websocket() as ws:
            assert errors_of(ws, start()) == []
            bad = [
                "[" * 1000 + "]" * 1000,
                '{"a": ' * 1000 + "1" + "}" * 1000,
                '{"type": "ping", "t": ' + "9" * 5000 + "}",
                json.dumps({"type": "ping", "t": "x" * 20000}),
                '{"type": "ping", "t": NaN}',
            ]
            assert errors_of(ws, *bad) == ["bad_json"] * len(bad)
            deep_in_a_string = json.dumps({"type": "ping", "t": "[" * 100})  # brackets in a string are text
            ws.send_text(deep_in_a_string)
            assert ws.receive_json() == {"type": "pong", "t": "[" * 100}
            ws.send_bytes(samples.tobytes())
            assert ws.receive_json()["type"] == "decision"
    finally:
        server.close()


def test_a_socket_without_a_session_times_out_and_counts_towards_max_sessions(
    runs: dict[str, Path], transport: str, tmp_path: Path
) -> None:
    """``max_sessions`` counts connections with or without a session (a third is ``busy``, 1013, until one
    goes); one that sends no session.start within ``start_timeout_s`` is closed (``start_timeout``, 1008),
    one that did is not. Waits on what the server says, never on a clock."""
    held = Transports(transport, runs["mlp"], tmp_path, max_sessions=2, start_timeout_s=600)
    try:
        with held.websocket(), held.websocket() as second:  # the first never starts a session
            assert errors_of(second, start()) == []
            with held.websocket() as third:
                assert third.receive_json()["code"] == "busy"
                if transport == "picows":
                    assert third.close_code() == 1013
        deadline = time.monotonic() + 120
        while metric(held.get("/metrics").text, "backchannel_connections") > 0:
            assert time.monotonic() < deadline, "the server still counts connections that went away"
            time.sleep(0.05)  # polling the observable state (the server's count), not a fixed wait
        with held.websocket() as again:
            assert errors_of(again, start()) == []
    finally:
        held.close()
    timed = Transports(transport, runs["mlp"], tmp_path, start_timeout_s=0.5)
    try:
        with timed.websocket() as started:
            assert errors_of(started, start()) == []
            with timed.websocket() as idle:  # opened later: its timeout falls after the started one's would
                message = idle.receive_json()
                assert message["code"] == "start_timeout"
                if transport == "picows":
                    assert idle.close_code() == 1008
            started.send_text(json.dumps({"type": "ping", "t": 1}))
            assert started.receive_json() == {"type": "pong", "t": 1}
        metrics = timed.get("/metrics").text
        assert 'backchannel_errors_total{code="start_timeout"} 1' in metrics
    finally:
        timed.close()


def test_fields_are_typed_strictly_and_metrics_need_the_token(
    runs: dict[str, Path], transport: str, tmp_path: Path
) -> None:
    """``speaking: "no"`` is a ``bad_message`` (the session goes on, not speaking); ``/metrics`` answers
    401 without the token, ``/health`` answers anyone."""
    server = Transports(transport, runs["mlp"], tmp_path, token="s3cret")
    try:
        with server.websocket("?token=s3cret") as ws:
            assert errors_of(ws, start()) == []
            assert errors_of(ws, json.dumps({"type": "agent.state", "speaking": "no"})) == ["bad_message"]
            ws.send_text(json.dumps({"type": "agent.state", "speaking": True}))
            ws.send_text(json.dumps({"type": "ping", "t": 2}))
            assert ws.receive_json() == {"type": "pong", "t": 2}
        assert server.get("/metrics").status_code == 401
        assert server.get("/metrics?token=wrong").status_code == 401
        assert server.get("/metrics?token=s3cret").status_code == 200
        assert server.get("/health").json()["status"] == "ok"
    finally:
        server.close()


def raw_upgrade(port: int, version: str = "13") -> tuple[socket.socket, bytes]:
    """A WebSocket handshake by hand (``Sec-WebSocket-Version: version``): the socket and the reply's head."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: {version}\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(4096)
        if not chunk:
            break
        head += chunk
    return sock, head


def client_frame(opcode: int, payload: bytes, *, rsv1: bool = False) -> bytes:
    """One masked client frame (RFC 6455 5.2), payload under 126 bytes."""
    mask = os.urandom(4)
    first = 0x80 | (0x40 if rsv1 else 0) | opcode
    return bytes([first, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def close_code_of(sock: socket.socket) -> int:
    """The code of the first close frame the server sends (server frames are unmasked)."""
    data = b""
    while True:
        chunk = sock.recv(4096)
        assert chunk, "the server closed without a close frame"
        data += chunk
        while len(data) >= 2:
            opcode, size = data[0] & 0x0F, data[1] & 0x7F
            at = 2 + (2 if size == 126 else 8 if size == 127 else 0)
            if size >= 126:
                size = int.from_bytes(data[2:at], "big")
            if len(data) < at + size:
                break
            if opcode == 0x8:
                return int.from_bytes(data[at : at + 2], "big")
            data = data[at + size :]


def test_the_websocket_layer_answers_as_rfc_6455_wants(runs: dict[str, Path], tmp_path: Path) -> None:
    """picows: a frame with RSV1 set and no extension negotiated closes with 1002 (protocol error); a
    handshake of version 8 is answered 426 naming version 13; version 13 upgrades."""
    process, port = servers.start_server(runs["mlp"], tmp_path)
    try:
        sock, head = raw_upgrade(port)
        assert head.startswith(b"HTTP/1.1 101")
        sock.sendall(client_frame(0x1, b'{"type": "ping"}', rsv1=True))
        assert close_code_of(sock) == 1002
        sock.close()
        sock, head = raw_upgrade(port)
        sock.sendall(client_frame(0x1, b'{"type": "ping", "t": 3}'))
        assert close_code_of_or_pong(sock) == "pong"
        sock.close()
        sock, head = raw_upgrade(port, version="8")
        assert head.startswith(b"HTTP/1.1 426"), head
        assert b"sec-websocket-version: 13" in head.lower()
        sock.close()
    finally:
        servers.stop_server(process)


def close_code_of_or_pong(sock: socket.socket) -> str:
    """``pong`` once the server's first text frame is a pong message (it is the whole reply, unmasked)."""
    data = b""
    while len(data) < 2 or len(data) < 2 + (data[1] & 0x7F):
        chunk = sock.recv(4096)
        assert chunk, "the server closed instead of answering"
        data += chunk
    assert data[0] & 0x0F == 0x1, f"expected a text frame, found opcode {data[0] & 0x0F}"
    return str(json.loads(data[2 : 2 + (data[1] & 0x7F)])["type"])


def test_the_clients_of_a_killed_worker_hear_why(runs: dict[str, Path], tmp_path: Path) -> None:
    """``--workers 2``, sessions open on both, both workers SIGKILLed: every client gets an ``error``
    (``worker_lost``) and a close frame of 1012 (service restart: reconnect) from the supervisor, which
    held a duplicate of each client's socket, rather than a bare TCP close."""
    import signal

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    process, port = servers.start_workers(runs["mlp"], tmp_path)
    clients = []
    try:
        url = f"ws://127.0.0.1:{port}/ws"
        for _ in range(6):
            ws = connect(url, compression=None, ping_interval=None, legacy=True)
            clients.append(ws)
            ws.send(start())
            assert json.loads(ws.recv(timeout=60))["type"] == "session.started"
        for pid in servers.worker_pids(process):
            os.kill(pid, signal.SIGKILL)
        for ws in clients:
            message = json.loads(ws.recv(timeout=60))
            assert message["type"] == "error" and message["code"] == "worker_lost", message
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=60)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1012
    finally:
        for ws in clients:
            ws.close()
        process.terminate()
        assert process.wait(30) is not None
