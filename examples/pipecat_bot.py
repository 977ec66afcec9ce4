"""A Pipecat bot that backchannels, offline: a WAV file is the user's audio, run by Pipecat's pipeline runner.

The file's frames (20 ms, at its own rate) go through ``BackchannelProcessor`` as a transport's input
audio frames would; each backchannel it decides is printed and written to a CSV, and its sound (a
laugh, an "mm-hmm") is mixed into a stereo WAV: the user on the left, the bot's backchannels on the
right, each at its onset's stream time. In a live bot the same processor sits after the transport's
input and the sounds go on to its output (docs/agent.md).

    .venv-pipecat/bin/python examples/pipecat_bot.py RUN --audio user.wav --out decisions.csv --mix mix.wav
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import sys
from pathlib import Path

import numpy as np
import soundfile as sf
from loguru import logger
from pipecat.frames.frames import EndFrame, Frame, InputAudioRawFrame, OutputAudioRawFrame
from pipecat.pipeline.pipeline import Pipeline
from pipecat.pipeline.worker import PipelineWorker
from pipecat.processors.frame_processor import FrameDirection, FrameProcessor
from pipecat.workers.runner import WorkerRunner

from backchannel.agent.pipecat import BackchannelFrame, BackchannelProcessor


class Bot(FrameProcessor):
    """What the rest of a bot would do with the backchannels: print them and play their sounds (here: keep them)."""

    def __init__(self) -> None:
        super().__init__()
        self.backchannels: list[BackchannelFrame] = []
        self.sounds: dict[int, list[bytes]] = {}

    async def process_frame(self, frame: Frame, direction: FrameDirection) -> None:
        await super().process_frame(frame, direction)
        if isinstance(frame, BackchannelFrame):
            q = " ".join(f"{k} {v:+.3f}" for k, v in frame.q.items())
            print(f"{frame.time_s:8.3f} s  {frame.kind:<10}  Q: {q}")
            self.backchannels.append(frame)
            self.sounds[frame.step] = []
        elif isinstance(frame, OutputAudioRawFrame) and self.backchannels:
            self.sounds[self.backchannels[-1].step].append(frame.audio)  # the sound of the last backchannel
        await self.push_frame(frame, direction)


def user_frames(pcm: np.ndarray, rate: int, frame_s: float = 0.020) -> list[InputAudioRawFrame]:
    """The user's audio as a transport delivers it: 16-bit frames of ``frame_s``."""
    n = int(round(frame_s * rate))
    return [
        InputAudioRawFrame(audio=pcm[at : at + n].tobytes(), sample_rate=rate, num_channels=pcm.shape[1])
        for at in range(0, len(pcm), n)
    ]


async def run_bot(processor: BackchannelProcessor, frames: list[InputAudioRawFrame]) -> Bot:
    bot = Bot()
    worker = PipelineWorker(Pipeline([processor, bot]), enable_rtvi=False, idle_timeout_secs=None)
    await worker.queue_frames([*frames, EndFrame()])  # the whole file, then the end of the session
    runner = WorkerRunner(handle_sigint=False)
    await runner.add_workers(worker)
    await runner.run()
    return bot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a RUN folder, a model folder or an exported .onnx file")
    parser.add_argument("--audio", type=Path, required=True, help="WAV of the user (mono, or --channel)")
    parser.add_argument("--channel", type=int, help="the user's channel of a multichannel file")
    parser.add_argument("--out", type=Path, required=True, help="the backchannels' CSV")
    parser.add_argument("--mix", type=Path, help="also a stereo WAV: the user | the bot's backchannel sounds")
    parser.add_argument("--threshold", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    logger.remove()
    logger.add(sys.stderr, level="WARNING")

    pcm, rate = sf.read(args.audio, dtype="int16", always_2d=True)
    if args.channel is not None:
        pcm = pcm[:, [args.channel]]
    processor = BackchannelProcessor(args.model, threshold=args.threshold, seed=args.seed, sounds=True, sound_rate=rate)
    bot = asyncio.run(run_bot(processor, user_frames(pcm, rate)))

    names = list(processor.model.action_names)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "step", "kind", "bot_speaking", *(f"q_{n}" for n in names)])
        for b in bot.backchannels:
            w.writerow([f"{b.time_s:.3f}", b.step, b.kind, int(b.speaking), *(f"{b.q[n]:.6g}" for n in names)])
    print(f"{args.out}: {len(bot.backchannels)} backchannels over {len(pcm) / rate:.1f} s")
    if args.mix:
        user = pcm.mean(axis=1) / 32768
        track = np.zeros_like(user)
        for b in bot.backchannels:
            sound = np.frombuffer(b"".join(bot.sounds[b.step]), np.int16) / 32768
            at = int(round(b.time_s * rate))
            end = min(len(track), at + len(sound))
            track[at:end] += sound[: end - at]
        sf.write(args.mix, np.stack([user, track], axis=1), rate, subtype="PCM_16")
        print(f"{args.mix}: the user (left) and the bot's laughs and mm-hmms (right)")


if __name__ == "__main__":
    main()
