"""``agent serve``: the live agent behind a WebSocket on picows, protocol ``bc/1`` (``docs/agent.md``).

picows is a WebSocket library written in Cython: it parses frames and writes replies in C and calls
a listener per frame, with no coroutine, queue or ASGI message per message. Measured on this 2-core
machine at 200 streams sending 20 ms frames at real-time pace, a bare echo server cost 2.3–2.4×
less CPU on picows than on uvicorn's ASGI path (``benchmarks/websocket.py``; ``benchmarks/agent.py``
measures the agent's server). The same port serves ``/health``, ``/metrics`` and, with ``demo``, the browser page, as
small HTTP replies to GET (``Connection: close``).

The protocol itself is :class:`~backchannel.agent._protocol.Connection`, shared with the ASGI app of
``_asgi.py``; this module is its transport: whole messages from fragments, UTF-8 text, close and
ping frames, and back-pressure — reading a client stops while its connection's inbox is full or
while its replies wait unsent (a client that does not read), so no buffer grows without bound.
``--workers`` runs several such servers on one listening socket (:func:`serve`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import itertools
import multiprocessing
import os
import signal
import socket
import struct
import threading
import time
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qs

from backchannel.agent._model import AgentModel
from backchannel.agent._protocol import (
    LATENCY_BUCKETS_MS,
    PROTOCOL,
    Connection,
    HttpReply,
    ServerConfig,
    ServerState,
    authorised,
)
from backchannel.errors import BackchannelError, ParameterError

__all__ = ["LATENCY_BUCKETS_MS", "PROTOCOL", "ServerConfig", "serve"]

_MAX_MESSAGE = 1 << 20
"""the largest WebSocket message read (bytes, fragments together): beyond it the connection is closed
with 1009; the protocol's own limit (``max_frame_s``, a coded ``frame_too_large``) is far below it"""
_SUPERVISE_S = 0.5
_FAILED_STARTS = 5
"""a worker that ends before it was ready to serve, _FAILED_STARTS times in a row, stops the server"""


def _listener_class() -> type:
    from picows import WSCloseCode, WSFrame, WSListener, WSMsgType, WSTransport

    class Listener(WSListener):
        """One client's WebSocket: whole messages to its :class:`Connection`, which answers through it."""

        def __init__(self, state: ServerState, live: set[Any], allowed: bool, handover: _Handover | None) -> None:
            self.state, self.live, self.allowed, self.handover = state, live, allowed, handover
            self.ws: WSTransport | None = None
            self.connection: Connection | None = None
            self.fragments: tuple[WSMsgType, list[bytes], int] | None = None
            self.holds = 0

        def on_ws_connected(self, transport: WSTransport) -> None:
            self.ws = transport
            self.live.add(self)
            if self.handover is not None:
                self.handover.hold(self, transport.underlying_transport.get_extra_info("socket").fileno())
            self.connection = Connection(self.state, self, authorised=self.allowed)

        def on_ws_disconnected(self, transport: WSTransport) -> None:
            self.live.discard(self)
            if self.handover is not None:
                self.handover.release(self)
            if self.connection is not None:
                self.connection.disconnected()

        def on_ws_frame(self, transport: WSTransport, frame: WSFrame) -> None:
            kind = frame.msg_type
            if kind == WSMsgType.CLOSE:
                self.connection.disconnected()  # type: ignore[union-attr]
                transport.send_close(frame.get_close_code())
                transport.disconnect()
                return
            if kind in (WSMsgType.PING, WSMsgType.PONG):
                return  # pings are answered by picows itself
            if frame.rsv1 or frame.rsv2 or frame.rsv3:  # no extension was negotiated (RFC 6455 5.2)
                self.close(WSCloseCode.PROTOCOL_ERROR.value)
                return
            payload = frame.get_payload_as_bytes()
            if kind == WSMsgType.CONTINUATION:
                if self.fragments is None:
                    self.close(WSCloseCode.PROTOCOL_ERROR.value)
                    return
                kind, parts, size = self.fragments
                parts.append(payload)
                self.fragments = (kind, parts, size + len(payload))
                if size + len(payload) > _MAX_MESSAGE:
                    self.close(WSCloseCode.MESSAGE_TOO_BIG.value)
                    return
                if not frame.fin:
                    return
                payload, self.fragments = b"".join(parts), None
            elif self.fragments is not None:  # a new message inside a fragmented one
                self.close(WSCloseCode.PROTOCOL_ERROR.value)
                return
            elif not frame.fin:
                self.fragments = (kind, [payload], len(payload))
                return
            if kind == WSMsgType.TEXT:
                try:
                    text = payload.decode("utf-8")
                except UnicodeDecodeError:
                    self.close(WSCloseCode.INVALID_TEXT.value)
                    return
                self.connection.receive(text)  # type: ignore[union-attr]
            else:
                self.connection.receive(payload)  # type: ignore[union-attr]

        # the Transport of the connection
        def send(self, text: str) -> None:
            if self.ws is not None and not self.ws.is_close_frame_sent:
                self.ws.send(WSMsgType.TEXT, text.encode())

        def close(self, code: int) -> None:
            if self.ws is not None and not self.ws.is_close_frame_sent:
                self.ws.send_close(WSCloseCode(code))
                self.ws.disconnect()
                if self.handover is not None:  # closed by this worker: nothing for the supervisor to say
                    self.handover.release(self)

        def pause_reading(self) -> None:
            self._hold(+1)

        def resume_reading(self) -> None:
            self._hold(-1)

        def idle(self) -> None:
            pass

        # picows: the transport's write buffer is above (below) its high (low) water mark
        def pause_writing(self) -> None:
            self.state.metrics.paused["unread"] += 1
            self._hold(+1)
            if self.connection is not None:
                self.connection.pause_sending()

        def resume_writing(self) -> None:
            self._hold(-1)
            if self.connection is not None:
                self.connection.resume_sending()

        def _hold(self, by: int) -> None:
            before, self.holds = self.holds, self.holds + by
            underlying = self.ws.underlying_transport if self.ws is not None else None
            if underlying is None or underlying.is_closing():
                return
            if before == 0 and self.holds > 0:
                underlying.pause_reading()
            elif before > 0 and self.holds == 0:
                underlying.resume_reading()

    return Listener


def _router(state: ServerState, live: set[Any], handover: _Handover | None) -> Callable[[Any], Any]:
    """picows's listener factory: ``/ws`` upgrades to the protocol, GET elsewhere gets its HTTP reply."""
    from picows import WSUpgradeResponse, WSUpgradeResponseWithListener

    listener = _listener_class()

    def route(request: Any) -> Any:
        path, _, query = request.path.decode("latin-1").partition("?")
        token = parse_qs(query).get("token", [None])[0]
        allowed = authorised(state.config.token, token, request.headers.get("authorization", ""))
        if path == "/ws" and request.headers.get("sec-websocket-version") == "13":
            return listener(state, live, allowed, handover)
        headers = {}
        if path == "/ws":  # RFC 6455 4.4: a version this server does not speak is answered 426, naming its own
            reply = HttpReply(426, "text/plain; charset=utf-8", b"this server speaks WebSocket version 13")
            headers["Sec-WebSocket-Version"] = "13"
        else:
            reply = state.http(path, authorised=allowed)
        headers["Content-Type"] = reply.content_type
        if reply.status == 200:
            response = WSUpgradeResponse.create_ok_response(reply.body, headers)
        else:
            response = WSUpgradeResponse.create_error_response(reply.status, reply.body, headers)
        return WSUpgradeResponseWithListener(response, None)

    return route


async def _serve_here(
    state: ServerState,
    *,
    host: str | None,
    port: int | None,
    sock: socket.socket | None,
    lifetime_s: float | None,
    ready: Any,
    handover: _Handover | None = None,
) -> None:
    """One server process: listen (or take ``sock``), then serve until stopped, signalled or out of time."""
    from picows import WSCloseCode, ws_create_server

    loop = asyncio.get_running_loop()
    state.warm_up()  # before the server listens (or accepts from a shared socket) and says it is ready
    # The model, its run-time and the libraries are millions of objects that live as long as the server: out of
    # the collector's sight, a full collection no longer stops every session for 100+ ms (p99 at 150 streams:
    # 64-242 ms with them in sight, under 10 ms without; docs/agent.md)
    gc.collect()
    gc.freeze()
    stopped = asyncio.Event()
    live: set[Any] = set()
    state.unsent = lambda: sum(
        listener.ws.underlying_transport.get_write_buffer_size() for listener in live if listener.ws is not None
    )
    where: dict[str, Any] = {"sock": sock} if sock is not None else {"host": host, "port": port}
    server = await ws_create_server(
        _router(state, live, handover),
        max_frame_size=_MAX_MESSAGE,
        websocket_handshake_timeout=10,
        use_aiofastnet=True,  # its transport, not uvloop's: 200 streams p99 5 ms against 168 ms (benchmarks/agent.py)
        **where,
    )
    if threading.current_thread() is threading.main_thread():
        for number in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(number, stopped.set)
    if ready is not None:
        ready(server.sockets[0].getsockname()[1], lambda: loop.call_soon_threadsafe(stopped.set))
    try:
        await asyncio.wait_for(stopped.wait(), lifetime_s)
    except TimeoutError:
        pass
    server.close()
    for listener in list(live):  # every session hears that the server is going away
        listener.close(WSCloseCode.GOING_AWAY.value)
    await server.wait_closed()


def serve(
    model: AgentModel,
    *,
    host: str = "127.0.0.1",
    port: int = 8765,
    config: ServerConfig | None = None,
    lifetime_s: float | None = None,
    ready: Any = None,
    workers: int = 1,
) -> None:
    """Run the server (picows, uvloop) until interrupted, or for ``lifetime_s`` seconds.

    A host other than loopback needs a token. ``ready``, if given, is called with the bound port and a
    ``stop()`` function once the server listens (for tests and benchmarks that start it on port 0 in a
    thread; ``stop`` may be called from any thread).

    ``workers`` > 1 runs that many spawned server processes on one listening socket, restarting one
    that dies; the kernel spreads new connections over them. Each worker loads the model itself and
    has its own sessions, batcher, ``/health`` and ``/metrics``.
    """
    import uvloop

    c = config or ServerConfig()
    if host not in ("127.0.0.1", "localhost", "::1") and not c.token:
        raise ParameterError(f"--host {host}: serving beyond this machine needs --token")
    if workers < 1:
        raise ParameterError(f"--workers {workers}: expected at least 1")
    if workers > 1:
        _serve_workers(model, host, port, c, lifetime_s, ready, workers)
        return
    state = ServerState(model, c)
    uvloop.run(_serve_here(state, host=host, port=port, sock=None, lifetime_s=lifetime_s, ready=ready))


def _worker(job: dict[str, Any], sock: socket.socket, parent: int, ready: Any, channel: socket.socket) -> None:
    """One ``--workers`` process: the model and config of ``job``, serving on the shared ``sock``;
    it sets the event ``ready`` once its model is loaded and warmed up, and ends with its parent."""
    import uvloop

    from backchannel._workers import pool_worker
    from backchannel.agent._model import load_agent_model

    pool_worker(parent)
    config = dict(job["config"], sample_rates=tuple(job["config"]["sample_rates"]))
    state = ServerState(load_agent_model(job["source"], backend=job["backend"]), ServerConfig(**config))

    def warm(*_: object) -> None:
        ready.set()

    handover = _Handover(channel)
    uvloop.run(_serve_here(state, host=None, port=None, sock=sock, lifetime_s=None, ready=warm, handover=handover))


def _serve_workers(
    model: AgentModel, host: str, port: int, c: ServerConfig, lifetime_s: float | None, ready: Any, workers: int
) -> None:
    from backchannel.agent._model import OnnxBackend

    backend = "onnx" if isinstance(model.backend, OnnxBackend) else "torch"
    job = {"source": str(model.source), "backend": backend, "config": dataclasses.asdict(c)}
    sock = socket.create_server((host, port), backlog=2048)  # listening at once: early clients wait in the backlog
    context = multiprocessing.get_context("spawn")
    stop = threading.Event()
    guardian = _Guardian()

    def start() -> tuple[Any, Any]:
        ready = context.Event()
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        args = (job, sock, os.getpid(), ready, theirs)
        process = context.Process(target=_worker, args=args, name="backchannel-agent-worker")
        process.start()
        theirs.close()  # the worker holds it: its end of the channel closes when the worker does
        guardian.watch(mine)
        return process, ready

    started = [start() for _ in range(workers)]
    processes, readies = [p for p, _ in started], [r for _, r in started]
    failed = 0
    if threading.current_thread() is threading.main_thread():
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, lambda *_: stop.set())
    try:
        deadline = None if lifetime_s is None else time.monotonic() + lifetime_s
        while not stop.wait(_SUPERVISE_S) and (deadline is None or time.monotonic() < deadline):
            if ready is not None and all(r.is_set() for r in readies):  # every worker warm: say so, once
                ready(sock.getsockname()[1], stop.set)
                ready = None
            for i, process in enumerate(processes):
                if process.is_alive():
                    continue
                # Counted by readiness, not by time: a slow machine may take seconds just to import.
                failed = 0 if readies[i].is_set() else failed + 1
                if failed >= _FAILED_STARTS:  # it cannot start (its model gone, say): restarting would loop forever
                    raise BackchannelError(
                        f"agent serve --workers {workers}: a worker ended before it was ready to serve {failed} "
                        f"times in a row (last exit code {process.exitcode}); its output above says why"
                    )
                processes[i], readies[i] = start()  # a worker died: another takes its place
    finally:
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(10)
            if process.is_alive():
                process.kill()
        guardian.stop()
        sock.close()


_SERVER_FRAME = struct.Struct("!BB")
_LOST = ("worker_lost", "the server process serving this session ended; reconnect", 1012)
"""what a dead worker's clients are told by the supervisor: the error code, its message, the close code"""


def _server_frame(opcode: int, payload: bytes) -> bytes:
    """An unmasked WebSocket frame, FIN set (RFC 6455 5.2): what a server sends."""
    if len(payload) < 126:
        return _SERVER_FRAME.pack(0x80 | opcode, len(payload)) + payload
    return _SERVER_FRAME.pack(0x80 | opcode, 126) + struct.pack("!H", len(payload)) + payload


class _Handover:
    """A worker's side of its channel to the supervisor: each upgraded client's socket is lent to the
    supervisor (a duplicate of its descriptor) while this worker serves it, so that if the worker dies
    the supervisor can still close it with a coded reason (:class:`_Guardian`)."""

    def __init__(self, channel: socket.socket) -> None:
        self.channel = channel
        self.held: dict[int, bytes] = {}
        self.count = itertools.count()

    def hold(self, listener: object, fd: int) -> None:
        ident = struct.pack("!Q", next(self.count))
        try:
            socket.send_fds(self.channel, [b"+" + ident], [fd])
        except OSError:  # the supervisor is gone or refused it: this client is simply not covered
            return
        self.held[id(listener)] = ident

    def release(self, listener: object) -> None:
        ident = self.held.pop(id(listener), None)
        if ident is not None:
            try:
                self.channel.send(b"-" + ident)
            except OSError:
                pass


class _Guardian:
    """The supervisor's side of every worker's channel, on a thread: it keeps the duplicated sockets a
    worker lends (closing each when the worker gives it back) and, when a worker's channel ends (the
    worker died: SIGKILL, a crash), sends each of its clients an ``error`` message and a close frame
    (``worker_lost``, 1012: the service restarts, reconnect) instead of a bare TCP close."""

    def __init__(self) -> None:
        import selectors

        self.selector = selectors.DefaultSelector()
        self.held: dict[socket.socket, dict[bytes, int]] = {}
        """per worker's channel, its clients' duplicated descriptors by the worker's name for each"""
        self.new: list[socket.socket] = []
        self.wake_r, self.wake_w = socket.socketpair()
        self.selector.register(self.wake_r, selectors.EVENT_READ)
        self.stopping = False
        self.thread = threading.Thread(target=self._run, name="backchannel-agent-guardian", daemon=True)
        self.thread.start()

    def watch(self, channel: socket.socket) -> None:
        """Keep what the worker at the other end of ``channel`` lends (registered by the guardian's thread)."""
        self.new.append(channel)
        self.wake_w.send(b"w")

    def stop(self) -> None:
        self.stopping = True
        self.wake_w.send(b"s")
        self.thread.join(30)

    def _run(self) -> None:
        import selectors

        while not self.stopping:
            for key, _ in self.selector.select():
                if key.fileobj is self.wake_r:
                    self.wake_r.recv(64)
                    while self.new:
                        added = self.new.pop()
                        self.held[added] = {}
                        self.selector.register(added, selectors.EVENT_READ)
                    continue
                channel = key.fileobj
                assert isinstance(channel, socket.socket)
                try:
                    message, fds, _, _ = socket.recv_fds(channel, 64, 1)
                except OSError:
                    message, fds = b"", []
                held = self.held[channel]
                if message[:1] == b"+" and fds:
                    held[message[1:]] = fds[0]
                elif message[:1] == b"-":
                    fd = held.pop(message[1:], None)
                    if fd is not None:
                        os.close(fd)
                elif not message:  # the worker is gone: its clients hear why (on a thread: it waits for them)
                    self.selector.unregister(channel)
                    del self.held[channel]
                    channel.close()
                    threading.Thread(target=_tell_lost, args=(list(held.values()),), daemon=True).start()
        for channel, held in self.held.items():
            channel.close()
            for fd in held.values():
                os.close(fd)
        self.selector.close()
        self.wake_r.close()
        self.wake_w.close()


def _tell_lost(fds: list[int], grace_s: float = 5.0) -> None:
    """A dead worker's clients: an ``error`` message and a close frame each, then (their reply read, or
    ``grace_s`` passed) the socket closed; unread input is drained first, so the close is no reset."""
    import json
    import select

    code, message, close = _LOST
    frames = _server_frame(0x1, json.dumps({"type": "error", "code": code, "message": message}).encode())
    frames += _server_frame(0x8, struct.pack("!H", close))
    open_ = []
    for fd in fds:
        sock = socket.socket(fileno=fd)
        sock.setblocking(False)
        try:
            sock.send(frames)  # a few dozen bytes: the socket's buffer takes them
            sock.shutdown(socket.SHUT_WR)
            open_.append(sock)
        except OSError:
            sock.close()
    deadline = time.monotonic() + grace_s
    while open_ and time.monotonic() < deadline:
        readable, _, _ = select.select(open_, [], [], max(0.0, deadline - time.monotonic()))
        for sock in readable:
            try:
                more = sock.recv(65536)
            except OSError:
                more = b""
            if not more:
                open_.remove(sock)
                sock.close()
    for sock in open_:
        sock.close()
