"""The Pipecat processor's cost on the audio path: the time per input audio frame through a Pipecat pipeline,
with and without ``BackchannelProcessor``, side by side in one run.

Speech is queued into Pipecat's pipeline worker at real-time pace in 20 ms frames (16 kHz mono, as a
transport delivers them), and the last processor of the pipeline notes when each frame reaches it:
the time from queueing to arrival is the frame's time through the pipeline. The pipeline is
``[probe]`` without the processor and ``[BackchannelProcessor, probe]`` with it, in alternating rounds;
the processor steps the agent (features + the FC-LSTM + the gate) beside the audio path while the
frames flow. The issue's goal: the p99 added per frame under 1 ms. Also shown: that the decisions kept
up (every step decided by the end) and how far behind the audio the last decision came.

Run it in the Pipecat environment: ``.venv-pipecat/bin/python benchmarks/pipecat_processor.py``
(``make pipecat`` makes it). The network is an untrained FC-LSTM of the paper's size (the cost does not
depend on the weights). ``--json PATH`` also writes the figures.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"

import asyncio  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _frame_latency import arguments, report, round_figures  # noqa: E402
from agent import model_folder  # noqa: E402

from _speech import speech  # noqa: E402

FRAME_S = 0.020


def _probe() -> object:
    """The pipeline's last processor: the time each input audio frame took from queueing to reaching it."""
    from pipecat.frames.frames import Frame, InputAudioRawFrame, StartFrame
    from pipecat.processors.frame_processor import FrameDirection, FrameProcessor

    class Probe(FrameProcessor):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__()
            self.started = asyncio.Event()
            self.latency_s: list[float] = []

        async def process_frame(self, frame: Frame, direction: FrameDirection) -> None:
            await super().process_frame(frame, direction)
            if isinstance(frame, InputAudioRawFrame):
                self.latency_s.append(time.perf_counter() - frame.metadata["queued"])
            elif isinstance(frame, StartFrame):
                self.started.set()
            await self.push_frame(frame, direction)

    return Probe()


async def one_round(pcm: np.ndarray, model: Path | None) -> dict[str, float]:
    """One pass of ``pcm`` at real-time pace; with the processor if ``model`` is given."""
    from pipecat.frames.frames import EndFrame, InputAudioRawFrame
    from pipecat.pipeline.pipeline import Pipeline
    from pipecat.pipeline.worker import PipelineWorker
    from pipecat.workers.runner import WorkerRunner

    from backchannel.agent.pipecat import BackchannelProcessor

    probe = _probe()
    processor = BackchannelProcessor(model) if model is not None else None
    worker = PipelineWorker(
        Pipeline([p for p in (processor, probe) if p is not None]), enable_rtvi=False, idle_timeout_secs=None
    )
    runner = WorkerRunner(handle_sigint=False)
    await runner.add_workers(worker)
    n = int(FRAME_S * 16000)
    ended = {}

    async def feed() -> None:
        await probe.started.wait()  # type: ignore[attr-defined]
        start = time.perf_counter()
        for k, at in enumerate(range(0, len(pcm) - n + 1, n)):
            wait = start + k * FRAME_S - time.perf_counter()
            if wait > 0:
                await asyncio.sleep(wait)
            frame = InputAudioRawFrame(audio=pcm[at : at + n].tobytes(), sample_rate=16000, num_channels=1)
            frame.metadata["queued"] = time.perf_counter()
            await worker.queue_frame(frame)
        ended["audio"] = time.perf_counter()
        await worker.queue_frame(EndFrame())

    await asyncio.gather(runner.run(), feed())
    return round_figures(probe.latency_s, processor, ended["audio"])  # type: ignore[attr-defined]


def main() -> None:
    from loguru import logger

    args = arguments(__doc__)
    logger.remove()
    logger.add(sys.stderr, level="WARNING")
    pcm = (np.clip(speech(1.0)[: int(args.seconds * 16000)], -1, 1) * 32767).astype(np.int16)
    with tempfile.TemporaryDirectory() as tmp:
        model = model_folder(Path(tmp))
        rounds: dict[str, list[dict[str, float]]] = {"without": [], "with": []}
        for _ in range(args.rounds):
            rounds["without"].append(asyncio.run(one_round(pcm, None)))
            rounds["with"].append(asyncio.run(one_round(pcm, model)))
    print(f"{args.rounds} x {args.seconds:g} s of speech in {FRAME_S * 1e3:g} ms frames, at real-time pace")
    labels = {"without": "[probe]", "with": "[BackchannelProcessor, probe]"}
    report(rounds, labels, args.seconds, args.json)


if __name__ == "__main__":
    main()
