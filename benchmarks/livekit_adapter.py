"""The LiveKit listener's cost on the audio path: the time per audio frame to reach the agent's own audio input,
with and without ``BackchannelListener`` beside it, side by side in one run.

Speech comes at real-time pace as LiveKit's ``rtc.AudioStream`` delivers a track by default (10 ms
``rtc.AudioFrame``\\ s, 48 kHz mono), and each frame goes to a probe that stands for the
``AgentSession``'s audio input (it notes when each frame reaches it: the time from the frame's arrival
to then is its time on the audio path) and, in the rounds with the listener, to
``BackchannelListener.listen`` as well, which steps the agent (resampling, features, the FC-LSTM, the
gate) in a worker thread while the frames flow. Rounds without and with it alternate. The goal (issue
32, as for Pipecat): the p99 added per frame under 1 ms. Also shown: that the decisions kept up (every
step decided by the end) and how far behind the audio the last decision came.

Run it where livekit-agents is installed: ``.venv/bin/python benchmarks/livekit_adapter.py`` (``make test``
installs the extra there; ``make bench`` runs it). The network is an untrained FC-LSTM of the paper's size (the
cost does not depend on the weights). ``--json PATH`` also writes the figures.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"

import asyncio  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import AsyncIterator  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import soxr  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _frame_latency import arguments, report, round_figures  # noqa: E402
from agent import model_folder  # noqa: E402

from _speech import speech  # noqa: E402

FRAME_S = 0.010
RATE = 48000


async def one_round(pcm: np.ndarray, listener: Any | None) -> dict[str, float]:
    """One pass of ``pcm`` (48 kHz int16) at real-time pace; with the listener beside the probe if given."""
    from livekit import rtc

    to_probe: asyncio.Queue[tuple[rtc.AudioFrame, float] | None] = asyncio.Queue()
    to_listener: asyncio.Queue[rtc.AudioFrame | None] = asyncio.Queue()
    latency_s: list[float] = []
    ended = {}

    async def probe() -> None:
        while (item := await to_probe.get()) is not None:
            latency_s.append(time.perf_counter() - item[1])

    async def track() -> AsyncIterator[rtc.AudioFrame]:
        while (frame := await to_listener.get()) is not None:
            yield frame

    async def listen() -> None:
        async for _ in listener.listen(track()):
            pass

    async def feed() -> None:
        n = int(FRAME_S * RATE)
        start = time.perf_counter()
        for k, at in enumerate(range(0, len(pcm) - n + 1, n)):
            wait = start + k * FRAME_S - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
            frame = rtc.AudioFrame(pcm[at : at + n].tobytes(), RATE, 1, n)
            to_probe.put_nowait((frame, time.perf_counter()))
            if listener is not None:
                to_listener.put_nowait(frame)
        ended["audio"] = time.perf_counter()
        to_probe.put_nowait(None)
        to_listener.put_nowait(None)

    await asyncio.gather(probe(), feed(), *([listen()] if listener is not None else []))
    return round_figures(latency_s, listener, ended["audio"])


def main() -> None:
    from backchannel.agent.livekit import BackchannelListener

    args = arguments(__doc__)
    voice = soxr.resample(speech(1.0)[: int(args.seconds * 16000)], 16000, RATE)
    pcm = (np.clip(voice, -1, 1) * 32767).astype(np.int16)
    with tempfile.TemporaryDirectory() as tmp:
        listener = BackchannelListener(model_folder(Path(tmp)))
        rounds: dict[str, list[dict[str, float]]] = {"without": [], "with": []}
        for _ in range(args.rounds):
            rounds["without"].append(asyncio.run(one_round(pcm, None)))
            rounds["with"].append(asyncio.run(one_round(pcm, listener)))
    print(f"{args.rounds} x {args.seconds:g} s of speech in {FRAME_S * 1e3:g} ms frames at {RATE} Hz, real-time pace")
    labels = {"without": "probe", "with": "probe + BackchannelListener"}
    report(rounds, labels, args.seconds, args.json)


if __name__ == "__main__":
    main()
