"""Protocol ``bc/1`` as an ASGI application: for embedding the agent in another ASGI server, and for
in-process tests (Starlette's ``TestClient``). ``agent serve`` carries the same protocol on picows
(``_server.py``); both are :class:`~backchannel.agent._protocol.Connection`.

The app serves ``/ws`` (the protocol), ``/health``, ``/metrics`` and, with ``demo``, the browser
page; it speaks raw ASGI 3 (``http``, ``websocket`` and ``lifespan`` scopes), so it needs no framework.
"""

from __future__ import annotations

import asyncio
from typing import Any
from urllib.parse import parse_qs

from backchannel.agent._model import AgentModel
from backchannel.agent._protocol import Connection, HttpReply, ServerConfig, ServerState, authorised

__all__ = ["create_app"]


class _AsgiTransport:
    """A :class:`~backchannel.agent._protocol.Transport` over ASGI's awaitable ``send``: what the
    connection queues is sent by the endpoint's loop, which reads the next message only once the
    connection is idle (one message at a time, so reading never needs pausing)."""

    def __init__(self) -> None:
        self.outbox: list[str] = []
        self.close_code: int | None = None
        self.wake = asyncio.Event()

    def send(self, text: str) -> None:
        self.outbox.append(text)
        self.wake.set()

    def close(self, code: int) -> None:
        self.close_code = code
        self.wake.set()

    def pause_reading(self) -> None:
        pass

    def resume_reading(self) -> None:
        pass

    def idle(self) -> None:
        self.wake.set()

    async def flush(self, send: Any) -> bool:
        """Send what was queued; True once the connection is closed (its close frame sent)."""
        out, self.outbox = self.outbox, []
        for text in out:
            await send({"type": "websocket.send", "text": text})
        if self.close_code is not None:
            await send({"type": "websocket.close", "code": self.close_code})
            return True
        return False


def create_app(model: AgentModel, config: ServerConfig | None = None) -> Any:
    """The ASGI app: ``/ws`` (bc/1), ``/health``, ``/metrics`` and, with ``config.demo``, ``/``."""
    state = ServerState(model, config)

    def allowed(scope: dict[str, Any]) -> bool:
        """Whether the request gave the server's token (always, without one)."""
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        token = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [None])[0]
        return authorised(state.config.token, token, headers.get("authorization", ""))

    async def websocket(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if (await receive())["type"] != "websocket.connect":
            return
        if scope["path"] != "/ws":
            await send({"type": "websocket.close", "code": 1008})
            return
        await send({"type": "websocket.accept"})
        transport = _AsgiTransport()
        connection = Connection(state, transport, authorised=allowed(scope))
        reading: asyncio.Future[Any] | None = None
        try:
            while True:
                if await transport.flush(send):
                    return
                transport.wake.clear()
                if not connection.idle:
                    await transport.wake.wait()
                    continue
                # the next message, or the connection's own news (a timeout closing it) meanwhile
                reading = reading or asyncio.ensure_future(receive())
                woken = asyncio.ensure_future(transport.wake.wait())
                await asyncio.wait((reading, woken), return_when=asyncio.FIRST_COMPLETED)
                woken.cancel()
                if not reading.done():
                    continue
                message, reading = reading.result(), None
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                connection.receive(data if data is not None else message.get("text") or "")
        except OSError:
            return  # the client went away: that session only
        finally:
            if reading is not None:
                reading.cancel()
            connection.disconnected()

    async def http(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["method"] in ("GET", "HEAD"):
            reply = state.http(scope["path"], authorised=allowed(scope))
        else:
            reply = HttpReply(405, "text/plain; charset=utf-8", b"method not allowed")
        head = [(b"content-type", reply.content_type.encode()), (b"content-length", str(len(reply.body)).encode())]
        await send({"type": "http.response.start", "status": reply.status, "headers": head})
        await send({"type": "http.response.body", "body": b"" if scope["method"] == "HEAD" else reply.body})

    async def lifespan(scope: dict[str, Any], receive: Any, send: Any) -> None:
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await send({"type": "lifespan.shutdown.complete"})
                return

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        handler = {"websocket": websocket, "http": http, "lifespan": lifespan}[scope["type"]]
        await handler(scope, receive, send)

    return app
