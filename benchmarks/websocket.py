"""The WebSocket layer alone: picows (``agent serve``'s transport) against uvicorn's ASGI path, one run.

Why ``agent serve`` runs on picows. The same bare echo server on each — no features, no network: a
text reply the size of a decision for every 25 ms of audio received — in its own process, loopback,
N streams sending 20 ms frames of PCM at real-time pace from one uvloop load process (the load of
``benchmarks/agent.py``). Per layer: the server's CPU over the run (user + system, as a share of one
core, from ``/proc``) and the client's round-trip p50 / p99 (frame sent → its reply received). The
figure is the ratio of the two servers' CPU in the same run; the machines are shared and noisy, so
absolute numbers move between runs.

uvicorn is the peer (a dev dependency, used by nothing else): uvloop, the sans-I/O websockets
implementation, no per-message deflate — the recipe ``shared/agent-anchors.md`` measured equal to
aiohttp and websockets, and ``agent serve``'s layer until 2026-12-17.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from typing import Any

REPLY = (
    '{"type": "decision", "step": 1234, "t_ms": 30875, "action": "none", "onset": false, '
    '"chosen": false, "q": {"none": 0.123456, "laugh": -0.234567}, "compute_ms": 0.1234}'
)
FRAME_BYTES = 640  # 20 ms of 16-bit PCM at 16 kHz
REPLY_EVERY = 5  # four replies per five frames: a decision per 25 ms


def serve_uvicorn(port: int) -> None:
    import uvicorn

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "websocket":
            return
        await receive()
        await send({"type": "websocket.accept"})
        frames = 0
        while True:
            message = await receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("bytes") is not None:
                frames += 1
                if frames % REPLY_EVERY:
                    await send({"type": "websocket.send", "text": REPLY})
            else:
                await send({"type": "websocket.send", "text": '{"type": "ok"}'})

    uvicorn.run(
        app,
        host="127.0.0.1",
        port=port,
        loop="uvloop",
        ws="websockets-sansio",
        ws_per_message_deflate=False,
        lifespan="off",
        log_level="warning",
    )


def serve_picows(port: int) -> None:
    import uvloop
    from picows import WSListener, WSMsgType, ws_create_server

    class Echo(WSListener):
        frames = 0

        def on_ws_frame(self, transport: Any, frame: Any) -> None:
            if frame.msg_type == WSMsgType.BINARY:
                self.frames += 1
                if self.frames % REPLY_EVERY:
                    transport.send(WSMsgType.TEXT, REPLY.encode())
            elif frame.msg_type == WSMsgType.TEXT:
                transport.send(WSMsgType.TEXT, b'{"type": "ok"}')
            elif frame.msg_type == WSMsgType.CLOSE:
                transport.send_close(frame.get_close_code())
                transport.disconnect()

    async def main() -> None:
        server = await ws_create_server(lambda request: Echo(), "127.0.0.1", port, use_aiofastnet=True)
        await server.serve_forever()

    uvloop.run(main())


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        stat = f.read()
    fields = stat.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def load(port: int, streams: int, seconds: float) -> list[float]:
    """N streams at real-time pace; the round trip of every frame that gets a reply, in seconds."""
    from websockets.asyncio.client import connect

    latencies: list[float] = []
    pcm = bytes(FRAME_BYTES)

    async def stream(k: int) -> None:
        async with connect(f"ws://127.0.0.1:{port}/", compression=None) as ws:
            await ws.send(json.dumps({"type": "session.start"}))
            await ws.recv()
            sent: list[float] = []
            frames = int(seconds * 50)
            replies = sum(1 for i in range(frames) if (i + 1) % REPLY_EVERY)

            async def reader() -> None:
                for _ in range(replies):
                    await ws.recv()
                    latencies.append(time.perf_counter() - sent.pop(0))

            task = asyncio.create_task(reader())
            start = time.perf_counter() + (k % 50) * 0.0004  # the streams' phases spread over the 20 ms
            for i in range(frames):
                wait = start + i * 0.02 - time.perf_counter()
                if wait > 0:
                    await asyncio.sleep(wait)
                if (i + 1) % REPLY_EVERY:
                    sent.append(time.perf_counter())
                await ws.send(pcm)
            await asyncio.wait_for(task, 60)

    await asyncio.gather(*(stream(k) for k in range(streams)))
    return latencies


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure(layer: str, streams: int, seconds: float) -> dict[str, float]:
    import numpy as np
    import uvloop

    port = free_port()
    server = subprocess.Popen([sys.executable, __file__, "--serve", layer, "--port", str(port)])
    try:
        deadline = time.monotonic() + 60
        while True:  # until the server accepts connections (observable state, not a fixed wait)
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if server.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the {layer} server did not start") from None
                time.sleep(0.05)
        uvloop.run(load(port, 4, 1.0))  # warm-up
        before, t0 = cpu_seconds(server.pid), time.monotonic()
        latencies = np.array(uvloop.run(load(port, streams, seconds))) * 1e3
        cpu = (cpu_seconds(server.pid) - before) / (time.monotonic() - t0)
    finally:
        server.terminate()
        server.wait(30)
    return {"cpu": cpu, "p50_ms": float(np.median(latencies)), "p99_ms": float(np.percentile(latencies, 99))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--streams", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--serve", choices=["picows", "uvicorn"], help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:
        (serve_picows if args.serve == "picows" else serve_uvicorn)(args.port)
        return
    print(f"a bare echo server, {args.streams} streams of 20 ms frames at real-time pace, {args.seconds:g} s:")
    rows = {layer: measure(layer, args.streams, args.seconds) for layer in ("uvicorn", "picows")}
    for layer, r in rows.items():
        print(
            f"  {layer:8s} server CPU {100 * r['cpu']:5.1f} % of a core; "
            f"round trip p50 {r['p50_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms"
        )
    print(f"uvicorn CPU / picows CPU: {rows['uvicorn']['cpu'] / rows['picows']['cpu']:.2f}x")


if __name__ == "__main__":
    main()
