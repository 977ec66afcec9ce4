"""The live agent's speed: per-step latency of one stream (ONNX Runtime beside PyTorch), and the server's ramp.

1. **One stream**: a minute of speech pushed 25 ms at a time through ``Agent`` (features + the FC-LSTM
   stepping statefully + the action model), on the ONNX Runtime path and on the PyTorch path, and the
   streaming extractor alone: median and p99 per step.
2. **The servers** (``agent serve`` in its own process, loopback), side by side in one run: ONNX Runtime
   and PyTorch, one worker and two (``--servers``), one after the other on the same speech. For each, N
   streams sent at real-time pace in 20 ms frames by one load process (uvloop; picows clients driven by
   one 1 ms ticker, so that the generator costs far less than the server), N ramped up. Per N: the
   decision latency as the issue defines it, measured by the server (the frame holding a step's last
   sample received → its decision sent; the histograms of every worker's ``/metrics``, summed) and as
   the client sees it (that frame sent → the decision received: it includes the load generator's own
   scheduling on the shared cores); the steps dropped (decisions missing at the end); how far the load
   generator fell behind real-time pace (if it did, the load was lighter than N streams); the server's
   CPU per stream and the load generator's own CPU; the rows per network batch; the server's resident
   memory per session. The largest N with a server p99 <= 10 ms and nothing dropped is the
   figure of the issue.
3. **Fair shares** (``--fair 20,4``): on each server, 20 real-time streams alone, then beside 4
   free-paced clients that send 200 ms frames as fast as the server takes them and read every answer.

The network is an untrained FC-LSTM of the paper's size by default (the cost does not depend on the
weights); ``--network history`` or ``leaky`` serves the onestep learner's networks instead.
Prints a table; ``--json PATH`` also writes the figures; ``--plot PATH`` the ramp figure.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import asyncio  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _speech import speech  # noqa: E402


def model_folder(root: Path, network: str = "fc-lstm") -> Path:
    """An untrained network (the FC-LSTM by default) saved as a self-sufficient model folder (the agent spec
    inside): the cost of a step does not depend on the weights."""
    import torch

    from backchannel.actions import ActionModel
    from backchannel.config import FeatureConfig, config_hash, config_to_dict
    from backchannel.learn import make_network, save_network

    torch.manual_seed(0)
    net = make_network(network)
    spec = {
        "features": config_to_dict(FeatureConfig()),
        "feature_config_hash": config_hash(FeatureConfig()),
        "step_s": 0.025,
        "action_model": ActionModel().to_dict(),
    }
    save_network(net, root / "run" / "model", extra={"agent": spec})
    return root / "run"


def one_stream(run: Path, onnx: Path, audio: np.ndarray) -> dict[str, dict[str, float]]:
    from backchannel import StreamingExtractor
    from backchannel.agent import Agent

    out = {}
    hop = 400
    for name, make in (
        ("extractor alone", lambda: StreamingExtractor()),
        ("agent, ONNX Runtime", lambda: Agent(onnx)),
        ("agent, PyTorch", lambda: Agent(run, backend="torch")),
    ):
        agent = make()
        agent.push(audio[: 16000 * 2])  # warm-up
        times = []
        for at in range(16000 * 2, len(audio) - hop, hop):
            t0 = time.perf_counter()
            agent.push(audio[at : at + hop])
            times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1e3
        out[name] = {"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "steps": len(ms)}
    return out


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


_DECISION = '{"type": "decision", "step": '


def _realtime_client(latencies: list[float]) -> Any:
    """A picows listener of one real-time stream: the decisions' step numbers read off the text (no JSON
    parse per decision: the load generator must cost far less than the server it measures)."""
    from picows import WSListener, WSMsgType

    class Client(WSListener):
        def __init__(self) -> None:
            loop = asyncio.get_running_loop()
            self.sent: dict[int, float] = {}
            self.got = 0
            self.steps = 0
            self.started, self.ended = loop.create_future(), loop.create_future()

        def on_ws_frame(self, transport: Any, frame: Any) -> None:
            if frame.msg_type != WSMsgType.TEXT:
                return
            text = frame.get_payload_as_utf8_text()
            if text.startswith(_DECISION):
                at = len(_DECISION)
                t = self.sent.pop(int(text[at : text.index(",", at)]), None)
                if t is not None:
                    latencies.append(time.perf_counter() - t)
                self.got += 1
                return
            m = json.loads(text)
            if m["type"] == "session.started" and not self.started.done():
                self.started.set_result(None)
            elif m["type"] == "session.ended" and not self.ended.done():
                self.steps = m["steps"]
                self.ended.set_result(None)

        def on_ws_disconnected(self, transport: Any) -> None:
            for f in (self.started, self.ended):
                if not f.done():
                    f.set_exception(ConnectionError("the server closed the stream"))

    return Client


async def load(
    url: str, n: int, seconds: float, audio: np.ndarray, emit: str = "all", free: int = 0
) -> dict[str, float]:
    """N streams at real-time pace for ``seconds`` (latency: the step-completing frame sent -> its decision),
    and beside them ``free`` free-paced streams that send 200 ms frames as fast as the server takes them and
    read every answer as it comes (their latencies are not counted: they are the load).

    The real-time streams are picows clients driven by one ticker: each millisecond, the twentieth of the
    streams whose 20 ms frame is due send it (one timer for all, not one per stream), so the generator's
    own lateness stays small beside the server's; it is reported ("behind")."""
    from picows import WSMsgType, ws_connect
    from websockets.asyncio.client import connect

    pcm = (np.clip(audio, -1, 1) * 32767).astype("<i2")
    frame = 320  # 20 ms
    frames = int(seconds * 50)
    latencies: list[float] = []
    free_steps = 0
    start_text = json.dumps({"type": "session.start", "protocol": "bc/1", "pace": "realtime", "emit": emit})
    client = _realtime_client(latencies)
    streams = []
    for _ in range(n):
        transport, listener = await ws_connect(client, url, websocket_handshake_timeout=None)
        transport.send(WSMsgType.TEXT, start_text.encode())
        streams.append((transport, listener))
    await asyncio.gather(*(listener.started for _, listener in streams))
    go = asyncio.Event()  # every session started before any sends: no handshake storm measured
    free_ready: list[int] = []
    all_free_ready = asyncio.Event()

    async def greedy(k: int) -> None:
        nonlocal free_steps
        chunk = 3200  # 200 ms
        async with connect(url, compression=None, max_size=2**20, open_timeout=None) as ws:
            await ws.send(json.dumps({"type": "session.start", "protocol": "bc/1", "pace": "free", "emit": emit}))
            await ws.recv()
            free_ready.append(k)
            if len(free_ready) == free:
                all_free_ready.set()
            await go.wait()
            until = time.perf_counter() + seconds

            async def reader() -> None:
                nonlocal free_steps
                async for raw in ws:
                    if raw.startswith(_DECISION):
                        free_steps += 1
                    elif '"session.ended"' in raw[:40]:
                        return

            task = asyncio.create_task(reader())
            at = (k * 104729) % (len(pcm) - chunk - 1)
            while time.perf_counter() < until:
                await ws.send(pcm[at : at + chunk].tobytes())  # waits while the server holds back reading
                at = (at + chunk) % (len(pcm) - chunk - 1)
            await ws.send(json.dumps({"type": "session.end"}))
            await asyncio.wait_for(task, 120)

    async def ticker() -> float:
        offsets = [(k * 7919) % (len(pcm) - frames * frame - 1) for k in range(n)]
        behind, t0 = 0.0, time.perf_counter() + 0.01
        for tick in range(frames * 20):
            wait = t0 + tick * 0.001 - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
            else:
                behind = max(behind, -wait)
            i, phase = divmod(tick, 20)
            now = time.perf_counter()
            done_steps = (i + 1) * frame // 400
            completes = done_steps and i * frame // 400 < done_steps  # this frame completes step done_steps - 1
            for k in range(phase, n, 20):
                transport, listener = streams[k]
                if completes:
                    listener.sent[done_steps - 1] = now
                at = offsets[k] + i * frame
                transport.send(WSMsgType.BINARY, pcm[at : at + frame].tobytes())
        end = json.dumps({"type": "session.end"}).encode()
        for transport, _ in streams:
            transport.send(WSMsgType.TEXT, end)
        await asyncio.wait_for(asyncio.gather(*(listener.ended for _, listener in streams)), 60)
        return behind

    tasks = [asyncio.create_task(greedy(k)) for k in range(free)]
    if free:
        await all_free_ready.wait()
    go.set()
    behind = await ticker()
    await asyncio.gather(*tasks)
    for transport, _ in streams:
        transport.disconnect()
    missing = sum(
        frames * frame // 400 - (listener.got if emit == "all" else listener.steps) for _, listener in streams
    )
    lat = np.array(latencies) * 1e3 if latencies else np.array([np.nan])
    return {
        "client_p50_ms": float(np.median(lat)),
        "client_p99_ms": float(np.percentile(lat, 99)),
        "dropped": missing,
        "client_behind_ms": 1000 * behind,
        "free_steps_per_s": free_steps / seconds,
    }


def scrape(port: int, workers: int) -> np.ndarray:
    """The server's cumulative decision-latency histogram (received -> sent), then its network batches and
    the rows in them, summed over its workers' ``/metrics`` (each worker answers for itself: asked until
    every worker's pid has answered)."""
    import urllib.request

    seen: dict[str, np.ndarray] = {}
    for attempt in range(200 * workers):
        if attempt:  # workers share one listening socket: the same idle one may win every accept, so vary when
            time.sleep(0.001 * (attempt % 7))
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=30).read().decode()
        lines = text.splitlines()
        pid = next(line.split()[1] for line in lines if line.startswith("backchannel_worker_pid"))
        buckets = [line for line in lines if line.startswith("backchannel_decision_latency_hist")][:-2]
        counters = [
            next(line for line in lines if line.startswith(name + " "))
            for name in ("backchannel_network_batches_total", "backchannel_network_rows_total")
        ]
        seen[pid] = np.array([float(line.rsplit(" ", 1)[1]) for line in buckets + counters])
        if len(seen) == workers:
            return sum(seen.values())
    raise RuntimeError(f"only {len(seen)} of {workers} workers answered /metrics")


def quantile(cumulative: np.ndarray, q: float) -> float:
    """A quantile from a Prometheus-style histogram, linear within its bucket (as histogram_quantile does)."""
    from backchannel.agent._server import LATENCY_BUCKETS_MS

    edges = np.array([0.0, *LATENCY_BUCKETS_MS])
    total = cumulative[-1]
    if total == 0:
        return float("nan")
    rank = q * total
    i = int(np.searchsorted(cumulative, rank))
    if i >= len(edges) - 1:
        return float(edges[-1])  # beyond the last bound: at least this
    below = cumulative[i - 1] if i else 0.0
    inside = cumulative[i] - below
    return float(edges[i] + (edges[i + 1] - edges[i]) * (rank - below) / max(inside, 1))


class Server:
    """``agent serve MODEL --workers N`` in its own process on a free port, for ``lifetime`` seconds at most."""

    def __init__(self, model: Path, workers: int, lifetime: float, tmp: Path) -> None:
        ready = tmp / f"port-{time.monotonic_ns()}"
        self.workers = workers
        self.process = subprocess.Popen(
            [sys.executable, "-m", "backchannel", "agent", "serve", str(model), "--port", "0"]
            + ["--port-file", str(ready), "--lifetime", str(lifetime), "--workers", str(workers)]
        )
        deadline = time.time() + 120
        while not (ready.exists() and ready.read_text()):  # the server writes its port once it listens
            if self.process.poll() is not None or time.time() > deadline:
                raise RuntimeError("the server did not start")
            time.sleep(0.05)
        self.port = int(ready.read_text())
        self.url = f"ws://127.0.0.1:{self.port}/ws"

    def pids(self) -> list[int]:
        """The server's process and its workers (children)."""
        pids = [self.process.pid]
        children = Path(f"/proc/{self.process.pid}/task/{self.process.pid}/children")
        if children.exists():
            pids += [int(x) for x in children.read_text().split()]
        return pids

    def rss_kib(self) -> int:
        """The server's resident memory: its own and its workers'."""
        return sum(rss_kib(pid) for pid in self.pids())

    def cpu_s(self) -> float:
        """CPU seconds the server and its workers have used (user + system, from /proc/PID/stat)."""
        tick = os.sysconf("SC_CLK_TCK")
        total = 0
        for pid in self.pids():
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime, stime
        return total / tick

    def measure(self, n: int, seconds: float, audio: np.ndarray, emit: str, free: int = 0) -> dict[str, float]:
        import uvloop

        from backchannel.agent._server import LATENCY_BUCKETS_MS

        before = scrape(self.port, self.workers)
        cpu, mine = self.cpu_s(), time.process_time()
        result = uvloop.run(load(self.url, n, seconds, audio, emit, free))
        h = scrape(self.port, self.workers) - before
        h, (batches, rows) = h[:-2], h[-2:]
        result["rows_per_batch"] = float(rows / max(batches, 1))
        # CPU per stream-second: what a stream costs, whoever else shares the cores (contention moves it little)
        result["server_cpu_per_stream_pct"] = 100 * (self.cpu_s() - cpu) / ((n + free) * seconds)
        result["load_cpu_pct"] = 100 * (time.process_time() - mine) / seconds
        result |= {"streams": n, "free": free, "server_p50_ms": quantile(h, 0.5), "server_p99_ms": quantile(h, 0.99)}
        result["server_within_10ms"] = float(h[LATENCY_BUCKETS_MS.index(10.0)] / max(h[-1], 1))
        return result

    def close(self) -> None:
        self.process.terminate()
        self.process.wait(30)


def _line(r: dict[str, float]) -> str:
    return (
        f"server p50 {r['server_p50_ms']:.2f} ms, p99 {r['server_p99_ms']:.2f} ms; client p50 "
        f"{r['client_p50_ms']:.2f} ms, p99 {r['client_p99_ms']:.2f} ms; dropped {r['dropped']}; "
        f"load generator behind its pace by up to {r['client_behind_ms']:.0f} ms; server CPU "
        f"{r['server_cpu_per_stream_pct']:.2f} % of a core per stream, load generator {r['load_cpu_pct']:.0f} %; "
        f"{r['rows_per_batch']:.1f} rows per network batch"
    )


def ramp(server: Server, audio: np.ndarray, counts: list[int], seconds: float, emit: str) -> list[dict[str, float]]:
    import uvloop

    uvloop.run(load(server.url, 4, 3.0, audio))  # warm-up beyond the server's own
    base = server.rss_kib()
    rows = []
    for n in counts:
        result = server.measure(n, seconds, audio, emit)
        result["kib_per_session"] = (server.rss_kib() - base) / n
        rows.append(result)
        print(f"  {n:4d} streams: {_line(result)}; {result['kib_per_session']:.0f} KiB per session", flush=True)
    return rows


def fairness(server: Server, audio: np.ndarray, seconds: float, realtime: int, free: int) -> dict[str, dict]:
    """``realtime`` real-time streams alone, then beside ``free`` free-paced ones, on the same server."""
    out = {}
    for label, greedy in (("alone", 0), (f"beside {free} free-paced", free)):
        r = server.measure(realtime, seconds, audio, "all", greedy)
        out[label] = r
        extra = f"; the free-paced took {r['free_steps_per_s']:.0f} steps/s" if greedy else ""
        print(f"  {realtime} real-time streams {label}: {_line(r)}{extra}", flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--streams", default="50,100,150,200,250,300", help="the ramp, comma-separated")
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds of audio per stream per step of the ramp")
    parser.add_argument(
        "--servers", default="onnx:1,torch:1,onnx:2,torch:2", help="backend:workers of each server, in turn"
    )
    parser.add_argument("--fair", default="20,4", help="REALTIME,FREE: real-time streams alone, then beside free")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--emit", choices=["all", "changes"], default="all", help="what the sessions ask to be sent")
    parser.add_argument("--skip-single", action="store_true", help="only the servers")
    parser.add_argument(
        "--network", default="fc-lstm", help="the served network: fc-lstm, lstm2, mlp, history or leaky (onestep's)"
    )
    args = parser.parse_args()
    from backchannel.agent import export_onnx

    audio = speech(1.0)
    counts = [int(x) for x in args.streams.split(",")]
    realtime, free = (int(x) for x in args.fair.split(","))
    servers: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        run = model_folder(Path(tmp), args.network)
        onnx = Path(tmp) / "m.onnx"
        export_onnx(run, onnx, check_steps=200)
        single: dict[str, dict[str, float]] = {}
        if not args.skip_single:
            print("one stream, features + policy per 25 ms step (1 thread):")
            single = one_stream(run, onnx, audio)
            for name, r in single.items():
                print(f"  {name:22s} p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  ({r['steps']} steps)")
            ratio = single["agent, PyTorch"]["p99_ms"] / single["agent, ONNX Runtime"]["p99_ms"]
            print(f"  PyTorch p99 / ONNX Runtime p99: {ratio:.1f}x")
        for spec in args.servers.split(","):
            backend, workers = spec.split(":")
            print(f"the server ({backend}, {workers} worker(s), emit {args.emit}), real-time streams:", flush=True)
            lifetime = 300 + len(counts) * (args.seconds + 60)
            server = Server(onnx if backend == "onnx" else run, int(workers), lifetime, Path(tmp))
            try:
                rows = ramp(server, audio, counts, args.seconds, args.emit)
                fair = fairness(server, audio, args.seconds, realtime, free) if free else {}
            finally:
                server.close()
            held = [r["streams"] for r in rows if r["server_p99_ms"] <= 10 and r["dropped"] == 0]
            print(f"  most streams with server p99 <= 10 ms and nothing dropped: {max(held) if held else 0}")
            servers[spec] = {"ramp": rows, "fairness": fair, "held": max(held) if held else 0}
    print("side by side: most real-time streams at server p99 <= 10 ms; 20 real-time clients' p99 beside free-paced")
    for spec, r in servers.items():
        beside = next((v for k, v in r["fairness"].items() if k != "alone"), None)
        fair = (
            f"; beside free-paced: server p99 {beside['server_p99_ms']:.2f} ms, client {beside['client_p99_ms']:.2f} ms"
            if beside
            else ""
        )
        print(f"  {spec:8s} {r['held']:4d} streams{fair}")
    if args.json:
        args.json.write_text(json.dumps({"one_stream": single, "servers": servers}, indent=1) + "\n")
    if args.plot:
        plot(servers, args.plot)


def plot(servers: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for spec, r in servers.items():
        rows = r["ramp"]
        ax.plot([x["streams"] for x in rows], [x["server_p99_ms"] for x in rows], "o-", label=f"{spec} server p99")
    ax.axhline(10, color="grey", lw=0.8, ls="--")
    ax.set(xlabel="concurrent streams (real-time pace)", ylabel="decision latency p99 (ms)", yscale="log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
