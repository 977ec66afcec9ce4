"""The live agent's speed: per-step latency of one stream (ONNX Runtime beside PyTorch), and the server's ramp.

1. **One stream**: a minute of speech pushed 25 ms at a time through ``Agent`` (features + the FC-LSTM
   stepping statefully + the action model), on the ONNX Runtime path and on the PyTorch path, and the
   streaming extractor alone: median and p99 per step.
2. **The server** (``agent serve`` in its own process, loopback): N streams sent at real-time pace in
   20 ms frames by one load process (uvloop), N ramped up. Per N: the decision latency as the issue
   defines it, measured by the server (the frame holding a step's last sample received → its decision
   sent; from the histogram of ``/metrics``, one worker) and as the client sees it (that frame sent →
   the decision received: it includes the load generator's own scheduling on the shared cores); the
   steps dropped (decisions missing at the end); how far the client fell behind real-time pace (if
   it did, the load was lighter than N streams); the server's resident memory per session. The
   largest N with p99 <= 10 ms and nothing dropped is the figure of the issue.

The network is an untrained FC-LSTM of the paper's size (the cost does not depend on the weights).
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

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _speech import speech  # noqa: E402


def model_folder(root: Path) -> Path:
    """An untrained FC-LSTM saved as a self-sufficient model folder (the agent spec inside)."""
    import torch

    from backchannel.actions import ActionModel
    from backchannel.config import FeatureConfig, config_hash, config_to_dict
    from backchannel.learn import make_network, save_network

    torch.manual_seed(0)
    net = make_network("fc-lstm")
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


async def load(url: str, n: int, seconds: float, audio: np.ndarray, emit: str = "all") -> dict[str, float]:
    """N streams at real-time pace for ``seconds``; latency from the step-completing frame sent to its decision."""
    from websockets.asyncio.client import connect

    pcm = (np.clip(audio, -1, 1) * 32767).astype("<i2")
    frame = 320  # 20 ms
    frames = int(seconds * 50)
    latencies: list[float] = []
    missing = 0
    behind = 0.0

    async def stream(k: int) -> None:
        nonlocal missing, behind
        sent: dict[int, float] = {}
        got = 0
        offset = (k * 7919) % (len(pcm) - frames * frame - 1)
        async with connect(url, compression=None, max_size=2**20) as ws:
            start_message = {"type": "session.start", "protocol": "bc/1", "pace": "realtime", "emit": emit}
            await ws.send(json.dumps(start_message))
            await ws.recv()

            async def reader() -> None:
                nonlocal got
                async for raw in ws:
                    m = json.loads(raw)
                    if m["type"] == "decision":
                        got += emit == "all"
                        t = sent.pop(m["step"], None)
                        if t is not None:
                            latencies.append(time.perf_counter() - t)
                    elif m["type"] == "session.ended":
                        got += m["steps"] if emit == "changes" else 0  # every step decided, changes sent
                        return

            task = asyncio.create_task(reader())
            start = time.perf_counter() + (k % 50) * 0.0004  # spread the streams' phases over the 20 ms
            samples = 0
            for i in range(frames):
                wait = start + i * 0.02 - time.perf_counter()
                if wait > 0:
                    await asyncio.sleep(wait)
                else:
                    behind = max(behind, -wait)
                samples += frame
                now = time.perf_counter()
                done_steps = samples // 400
                if done_steps and (samples - frame) // 400 < done_steps:
                    sent[done_steps - 1] = now  # this frame completes step done_steps - 1
                await ws.send(pcm[offset + i * frame : offset + (i + 1) * frame].tobytes())
            await ws.send(json.dumps({"type": "session.end"}))
            await asyncio.wait_for(task, 60)
            missing += samples // 400 - got

    await asyncio.gather(*(stream(k) for k in range(n)))
    lat = np.array(latencies) * 1e3 if latencies else np.array([np.nan])
    return {
        "client_p50_ms": float(np.median(lat)),
        "client_p99_ms": float(np.percentile(lat, 99)),
        "dropped": missing,
        "client_behind_ms": 1000 * behind,
    }


def histogram(port: int) -> np.ndarray:
    """The server's cumulative decision-latency histogram (received -> sent), from /metrics."""
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=30).read().decode()
    return np.array(
        [
            float(line.rsplit(" ", 1)[1])
            for line in text.splitlines()
            if line.startswith("backchannel_decision_latency_hist_ms_bucket")
        ]
    )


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


def ramp(
    run: Path, audio: np.ndarray, counts: list[int], seconds: float, workers: int, emit: str
) -> list[dict[str, float]]:
    import uvloop

    from backchannel.agent._server import LATENCY_BUCKETS_MS

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ready = Path(tmp) / "port"
        lifetime = 120 + len(counts) * (seconds + 30)
        server = subprocess.Popen(
            [sys.executable, "-m", "backchannel", "agent", "serve", str(run), "--port", "0", "--port-file", str(ready)]
            + ["--lifetime", str(lifetime), "--workers", str(workers)]
        )
        try:
            deadline = time.time() + 60
            while not (ready.exists() and ready.read_text()):  # the server writes its port once it listens
                if server.poll() is not None or time.time() > deadline:
                    raise RuntimeError("the server did not start")
                time.sleep(0.05)
            port = int(ready.read_text())
            url = f"ws://127.0.0.1:{port}/ws"
            uvloop.run(load(url, 4, 3.0, audio))  # warm-up: the first sessions compile the extractor's kernels
            base = rss_kib(server.pid)
            within = LATENCY_BUCKETS_MS.index(10.0)
            for n in counts:
                before = histogram(port) if workers == 1 else None
                result = uvloop.run(load(url, n, seconds, audio, emit))
                result["streams"] = n
                if before is not None:  # one worker: its /metrics are the server's
                    h = histogram(port) - before
                    result["server_p50_ms"] = quantile(h, 0.5)
                    result["server_p99_ms"] = quantile(h, 0.99)
                    result["server_within_10ms"] = float(h[within] / max(h[-1], 1))
                result["server_rss_mib"] = rss_kib(server.pid) / 1024
                result["kib_per_session"] = (rss_kib(server.pid) - base) / n
                rows.append(result)
                server_part = (
                    f"server p50 {result['server_p50_ms']:.2f} ms, p99 {result['server_p99_ms']:.2f} ms; "
                    if before is not None
                    else ""
                )
                print(
                    f"  {n:4d} streams: {server_part}client p50 {result['client_p50_ms']:.2f} ms, "
                    f"p99 {result['client_p99_ms']:.2f} ms; dropped {result['dropped']}; "
                    f"client behind its pace by up to {result['client_behind_ms']:.0f} ms; "
                    f"{result['kib_per_session']:.0f} KiB per session",
                    flush=True,
                )
        finally:
            server.terminate()
            server.wait(30)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--streams", default="10,25,50,100,150,200,300", help="the ramp, comma-separated")
    parser.add_argument("--seconds", type=float, default=10.0, help="seconds of audio per stream per step of the ramp")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--workers", type=int, default=1, help="agent serve --workers")
    parser.add_argument("--emit", choices=["all", "changes"], default="all", help="what the sessions ask to be sent")
    parser.add_argument("--skip-single", action="store_true", help="only the server's ramp")
    args = parser.parse_args()
    from backchannel.agent import export_onnx

    audio = speech(1.0)
    with tempfile.TemporaryDirectory() as tmp:
        run = model_folder(Path(tmp))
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
        print(f"the server ({args.workers} worker(s), emit {args.emit}), streams at real-time pace, decision latency:")
        rows = ramp(onnx, audio, [int(x) for x in args.streams.split(",")], args.seconds, args.workers, args.emit)
    key = "server_p99_ms" if args.workers == 1 else "client_p99_ms"
    held = [r["streams"] for r in rows if r[key] <= 10 and r["dropped"] == 0]
    print(f"most streams with {key.replace('_', ' ')} <= 10 ms and nothing dropped: {max(held) if held else 0}")
    if args.json:
        args.json.write_text(json.dumps({"one_stream": single, "ramp": rows}, indent=1) + "\n")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        for field, style in (("server_p99_ms", "o-"), ("server_p50_ms", "s-"), ("client_p99_ms", "^--")):
            if field in rows[0]:
                ax.plot(
                    [r["streams"] for r in rows], [r[field] for r in rows], style, label=field[:-3].replace("_", " ")
                )
        ax.axhline(10, color="grey", lw=0.8, ls="--")
        ax.set(xlabel="concurrent streams (real-time pace)", ylabel="decision latency (ms)", yscale="log")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
