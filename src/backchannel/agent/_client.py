"""A client of the ``bc/1`` server for robots and voice-agent pipelines: send the user's audio, get decisions.

Synchronous (a robot's control loop)::

    from backchannel.agent import Client

    with Client("ws://127.0.0.1:8765/ws", sample_rate=16000) as agent:
        print(agent.started["actions"])     # ["none", "laugh"], or ["none", "laugh", "nod", ...]
        for chunk in microphone():          # int16 or float samples, any length
            for decision in agent.send(chunk, agent_speaking=robot.talking()):
                if decision["onset"]:
                    robot.backchannel(decision["action"])   # "laugh", "nod", "smile", ...

Asynchronous (a voice-agent pipeline): :class:`AsyncClient`, ``async with`` and ``await send(...)``.
Audio is sent in whole 10 ms frames (the remainder is kept for the next call); ``end()`` flushes the
stream and returns the last decisions. ``agent_speaking`` says whether the agent itself speaks during
the samples sent: where it changes, the client sends an ``agent.state`` message before their frames
(the binary frames themselves are unchanged), so the steps those frames complete decide as speaking.
"""

from __future__ import annotations

import json
from types import TracebackType
from typing import Any

import numpy as np

from backchannel.errors import BackchannelError

__all__ = ["AsyncClient", "Client", "ServerError"]

KEEPALIVE_TIMEOUT_S = 120.0
"""how long the clients wait for the answer to their keepalive ping before they give the connection up"""


class ServerError(BackchannelError):
    """The server answered with an ``error`` message (its ``code`` is kept)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"server error {code}: {message}")
        self.code = code


def _start(sample_rate: int, emit: str, policy: dict[str, Any] | None, pace: str, session_id: str) -> str:
    return json.dumps(
        {
            "type": "session.start",
            "protocol": "bc/1",
            "session_id": session_id,
            "audio": {"encoding": "pcm_s16le", "sample_rate": sample_rate, "channels": 1},
            "emit": emit,
            "pace": pace,
            "policy": policy or {},
        }
    )


class _Framer:
    """Turns samples of any length into messages of whole 10 ms frames of 16-bit PCM, at most 0.5 s each
    (the server refuses a message longer than its ``max_frame_s``, 1 s by default)."""

    def __init__(self, sample_rate: int, longest_s: float = 0.5) -> None:
        self.frame = sample_rate // 100
        self.longest = self.frame * max(1, int(longest_s * 100))
        self.rest = np.zeros(0, np.int16)

    def frames(self, samples: np.ndarray) -> list[bytes]:
        x = np.asarray(samples)
        if x.dtype != np.int16:
            x = (np.clip(np.asarray(x, np.float32), -1, 1) * 32767).astype(np.int16)
        x = np.concatenate([self.rest, x])
        whole = len(x) // self.frame * self.frame
        self.rest = x[whole:]
        data = x[:whole].astype("<i2")
        return [data[at : at + self.longest].tobytes() for at in range(0, whole, self.longest)]


def _decode(raw: str | bytes) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(raw)
    if message.get("type") == "error":
        raise ServerError(str(message.get("code")), str(message.get("message")))
    return message


class _Session:
    """What both clients hold: where to connect, the session.start message, the framer."""

    def __init__(
        self,
        url: str = "ws://127.0.0.1:8765/ws",
        *,
        sample_rate: int = 16000,
        token: str | None = None,
        emit: str = "all",
        policy: dict[str, Any] | None = None,
        pace: str = "realtime",
        session_id: str = "",
    ) -> None:
        self.url, self.token = url, token
        self.hello = _start(sample_rate, emit, policy, pace, session_id)
        self.framer = _Framer(sample_rate)
        self.started: dict[str, Any] = {}
        self.agent_speaking = False
        """what the server was last told of the agent's own speech (it starts listening)"""

    def state_change(self, agent_speaking: bool | None) -> str | None:
        """The ``agent.state`` message to send before the next frames, if ``agent_speaking`` changes the state."""
        if agent_speaking is None or bool(agent_speaking) == self.agent_speaking:
            return None
        self.agent_speaking = bool(agent_speaking)
        return json.dumps({"type": "agent.state", "speaking": self.agent_speaking})

    @property
    def options(self) -> dict[str, Any]:
        """``websockets``' connect options: the token, no compression, and a keepalive that outlasts
        back-pressure (the server stops reading a client that sends faster than it is decided, pings
        included, so a short ping timeout would end a busy server's fast clients)."""
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        return {
            "additional_headers": headers,
            "compression": None,
            "max_size": 2**20,
            "ping_interval": 20,
            "ping_timeout": KEEPALIVE_TIMEOUT_S,
        }


class Client(_Session):
    """The synchronous client (``websockets.sync``): ``send`` returns the decisions that have arrived."""

    def __enter__(self) -> Client:
        from websockets.sync.client import connect

        self._connection = connect(self.url, **self.options)
        self.ws = self._connection.__enter__()
        try:
            self.ws.send(self.hello)
            self.started = _decode(self.ws.recv(timeout=30))
        except BaseException as exc:
            self._connection.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        self._connection.__exit__(kind, value, tb)

    def send(self, samples: np.ndarray, agent_speaking: bool | None = None) -> list[dict[str, Any]]:
        """Send audio; the decisions received so far (never waits for more).

        ``agent_speaking``: the agent itself speaks during these samples (None: as last said). The
        steps their frames complete decide as speaking; a remainder under 10 ms goes with the next call.
        """
        change = self.state_change(agent_speaking)
        if change is not None:
            self.ws.send(change)
        for data in self.framer.frames(samples):
            self.ws.send(data)
        return self._drain(0)

    def speaking(self, speaking: bool) -> None:
        """Tell the server that the agent itself speaks (only the kinds allowed while speaking start
        meanwhile; of a laugh-only model, none) or has stopped."""
        self.agent_speaking = bool(speaking)
        self.ws.send(json.dumps({"type": "agent.state", "speaking": self.agent_speaking}))

    def end(self) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """End the session: (the decisions not yet received, the ``session.ended`` summary)."""
        self.ws.send(json.dumps({"type": "session.end"}))
        decisions: list[dict[str, Any]] = []
        while True:
            message = _decode(self.ws.recv(timeout=30))
            if message["type"] == "session.ended":
                return decisions, message
            if message["type"] == "decision":
                decisions.append(message)

    def _drain(self, timeout: float) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        while True:
            try:
                message = _decode(self.ws.recv(timeout=timeout))
            except TimeoutError:
                return out
            if message["type"] == "decision":
                out.append(message)


class AsyncClient(_Session):
    """The asyncio client (``websockets``): ``await send(...)`` returns the decisions that have arrived."""

    async def __aenter__(self) -> AsyncClient:
        import asyncio

        from websockets.asyncio.client import connect

        self._connection = connect(self.url, **self.options)
        self.ws = await self._connection.__aenter__()
        try:
            await self.ws.send(self.hello)
            self.started = _decode(await self.ws.recv())
        except BaseException as exc:
            await self._connection.__aexit__(type(exc), exc, exc.__traceback__)
            raise
        self._inbox: asyncio.Queue[dict[str, Any] | BaseException] = asyncio.Queue()
        self._reader = asyncio.create_task(self._read())
        return self

    async def _read(self) -> None:
        """Every message from the server into the inbox, as it arrives (an error as an exception)."""
        try:
            async for raw in self.ws:
                try:
                    self._inbox.put_nowait(_decode(raw))
                except ServerError as exc:
                    self._inbox.put_nowait(exc)
        except Exception as exc:  # the connection failed: the next call says so
            self._inbox.put_nowait(exc)

    def _take(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        while not self._inbox.empty():
            item = self._inbox.get_nowait()
            if isinstance(item, BaseException):
                raise item
            if item["type"] == "decision":
                out.append(item)
        return out

    async def __aexit__(
        self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._reader.cancel()
        await self._connection.__aexit__(kind, value, tb)

    async def send(self, samples: np.ndarray, agent_speaking: bool | None = None) -> list[dict[str, Any]]:
        """Send audio; the decisions received so far (never waits for more). ``agent_speaking``: as
        :meth:`Client.send`."""
        change = self.state_change(agent_speaking)
        if change is not None:
            await self.ws.send(change)
        for data in self.framer.frames(samples):
            await self.ws.send(data)
        return self._take()

    async def speaking(self, speaking: bool) -> None:
        """Tell the server that the agent itself speaks or has stopped (as :meth:`Client.speaking`)."""
        self.agent_speaking = bool(speaking)
        await self.ws.send(json.dumps({"type": "agent.state", "speaking": self.agent_speaking}))

    async def end(self) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        """End the session: (the decisions not yet received, the ``session.ended`` summary)."""
        await self.ws.send(json.dumps({"type": "session.end"}))
        decisions: list[dict[str, Any]] = []
        while True:
            item = await self._inbox.get()
            if isinstance(item, BaseException):
                raise item
            if item["type"] == "session.ended":
                return decisions, item
            if item["type"] == "decision":
                decisions.append(item)
