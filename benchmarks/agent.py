"""The live agent's speed: per-step latency of one stream (ONNX Runtime beside PyTorch), and the server's ramp.

1. **One stream**: a minute of speech pushed 25 ms at a time through ``Agent`` (features + the FC-LSTM
   stepping statefully + the action model), on the ONNX Runtime path and on the PyTorch path, and the
   streaming extractor alone: median and p99 per step.
2. **The server** (``agent serve`` in its own process, loopback): N streams sent at real-time pace in
   20 ms frames by one load process (uvloop), N ramped up; per N the decision latency measured by the
   client (the frame that completes a step sent → its decision received) p50 / p99, steps dropped
   (decisions missing at the end), and the server's resident memory per session. The largest N with
   p99 <= 10 ms and nothing dropped is the figure of the issue.

The network is an untrained FC-LSTM of the paper's size (the cost does not depend on the weights).
Client and server share this machine's cores, so the latency includes the load generator's own
scheduling. Prints a table; ``--json PATH`` also writes the figures; ``--plot PATH`` the ramp figure.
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


async def load(url: str, n: int, seconds: float, audio: np.ndarray) -> dict[str, float]:
    """N streams at real-time pace for ``seconds``; latency from the step-completing frame to its decision."""
    import uvloop  # noqa: F401  (the caller runs this on uvloop)
    from websockets.asyncio.client import connect

    pcm = (np.clip(audio, -1, 1) * 32767).astype("<i2")
    frame = 320  # 20 ms
    frames = int(seconds * 50)
    latencies: list[float] = []
    missing = 0

    async def stream(k: int) -> None:
        nonlocal missing
        sent: dict[int, float] = {}
        got = 0
        offset = (k * 7919) % (len(pcm) - frames * frame - 1)
        async with connect(url, compression=None, max_size=2**20) as ws:
            await ws.send(json.dumps({"type": "session.start", "protocol": "bc/1", "pace": "realtime"}))
            await ws.recv()

            async def reader() -> None:
                nonlocal got
                async for raw in ws:
                    m = json.loads(raw)
                    if m["type"] == "decision":
                        got += 1
                        t = sent.pop(m["step"], None)
                        if t is not None:
                            latencies.append(time.perf_counter() - t)
                    elif m["type"] == "session.ended":
                        return

            task = asyncio.create_task(reader())
            start = time.perf_counter() + (k % 50) * 0.0004  # spread the streams' phases over the 20 ms
            samples = 0
            for i in range(frames):
                wait = start + i * 0.02 - time.perf_counter()
                if wait > 0:
                    await asyncio.sleep(wait)
                samples += frame
                now = time.perf_counter()
                done_steps = samples // 400
                if done_steps and (samples - frame) // 400 < done_steps:
                    sent[done_steps - 1] = now  # this frame completes step done_steps - 1
                await ws.send(pcm[offset + i * frame : offset + (i + 1) * frame].tobytes())
            await ws.send(json.dumps({"type": "session.end"}))
            await asyncio.wait_for(task, 30)
            missing += samples // 400 - got

    await asyncio.gather(*(stream(k) for k in range(n)))
    lat = np.array(latencies) * 1e3 if latencies else np.array([np.nan])
    return {"p50_ms": float(np.median(lat)), "p99_ms": float(np.percentile(lat, 99)), "dropped": missing}


def ramp(run: Path, audio: np.ndarray, counts: list[int], seconds: float) -> list[dict[str, float]]:
    import uvloop

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ready = Path(tmp) / "port"
        code = (
            "import sys; from pathlib import Path; from backchannel.agent import load_agent_model, serve;"
            f"serve(load_agent_model(sys.argv[1]), port=0, lifetime_s={60 + len(counts) * (seconds + 10)},"
            " ready=lambda p, s: Path(sys.argv[2]).write_text(str(p)))"
        )
        server = subprocess.Popen([sys.executable, "-c", code, str(run), str(ready)])
        try:
            deadline = time.time() + 60
            while not (ready.exists() and ready.read_text()):  # the server writes its port once it listens
                if server.poll() is not None or time.time() > deadline:
                    raise RuntimeError("the server did not start")
                time.sleep(0.05)
            url = f"ws://127.0.0.1:{ready.read_text()}/ws"
            uvloop.run(load(url, 2, 3.0, audio))  # warm-up: the first session compiles the extractor's kernels
            base = rss_kib(server.pid)
            for n in counts:
                result = uvloop.run(load(url, n, seconds, audio))
                result["streams"] = n
                result["server_rss_mib"] = rss_kib(server.pid) / 1024
                result["kib_per_session"] = (rss_kib(server.pid) - base) / n
                rows.append(result)
                print(
                    f"  {n:4d} streams: p50 {result['p50_ms']:.2f} ms, p99 {result['p99_ms']:.2f} ms, "
                    f"dropped {result['dropped']}",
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
    args = parser.parse_args()
    from backchannel.agent import export_onnx

    audio = speech(1.0)
    with tempfile.TemporaryDirectory() as tmp:
        run = model_folder(Path(tmp))
        onnx = Path(tmp) / "m.onnx"
        export_onnx(run, onnx, check_steps=200)
        print("one stream, features + policy per 25 ms step (1 thread):")
        single = one_stream(run, onnx, audio)
        for name, r in single.items():
            print(f"  {name:22s} p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  ({r['steps']} steps)")
        ratio = single["agent, PyTorch"]["p99_ms"] / single["agent, ONNX Runtime"]["p99_ms"]
        print(f"  PyTorch p99 / ONNX Runtime p99: {ratio:.1f}x")
        print("the server, streams at real-time pace (decision latency at the client):")
        rows = ramp(onnx, audio, [int(x) for x in args.streams.split(",")], args.seconds)
    held = [r["streams"] for r in rows if r["p99_ms"] <= 10 and r["dropped"] == 0]
    print(f"most streams with p99 <= 10 ms and nothing dropped: {max(held) if held else 0}")
    if args.json:
        args.json.write_text(json.dumps({"one_stream": single, "ramp": rows}, indent=1) + "\n")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([r["streams"] for r in rows], [r["p99_ms"] for r in rows], "o-", label="p99")
        ax.plot([r["streams"] for r in rows], [r["p50_ms"] for r in rows], "s-", label="p50")
        ax.axhline(10, color="grey", lw=0.8, ls="--")
        ax.set(xlabel="concurrent streams (real-time pace)", ylabel="decision latency (ms)", yscale="log")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
