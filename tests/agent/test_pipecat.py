"""The Pipecat processor inside Pipecat's own pipeline, worker and runner: its onsets are ``agent run``'s on the
same audio whatever the frames' size, rate and channels, bot-speaking frames hold the listening kinds back,
every frame goes on unchanged, the sounds follow their onsets, and a bad model fails at construction.

It runs where pipecat-ai is installed (.venv-pipecat, made by `make test`; from .venv through
test_pipecat_env.py)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

pytest.importorskip("pipecat", reason="runs in .venv-pipecat, from .venv through test_pipecat_env.py")

from pipecat.frames.frames import (  # noqa: E402
    BotStartedSpeakingFrame,
    BotStoppedSpeakingFrame,
    EndFrame,
    Frame,
    InputAudioRawFrame,
    OutputAudioRawFrame,
)
from pipecat.pipeline.pipeline import Pipeline  # noqa: E402
from pipecat.pipeline.worker import PipelineParams, PipelineWorker  # noqa: E402
from pipecat.processors.frame_processor import FrameDirection, FrameProcessor  # noqa: E402
from pipecat.workers.runner import WorkerRunner  # noqa: E402

from agent_fixtures import assert_same_onsets  # noqa: E402
from backchannel import CheckpointError, DataError, ParameterError  # noqa: E402
from backchannel.agent import Agent  # noqa: E402
from backchannel.agent._run import onset_sound  # noqa: E402
from backchannel.agent.pipecat import BackchannelFrame, BackchannelProcessor  # noqa: E402

LISTENING = {"nod", "head_shake", "verbal"}  # the kinds that start only while the bot listens
OUT_RATE = 24000  # Pipecat's default output rate: the sounds' frames are at it


class Collect(FrameProcessor):
    """The pipeline's last processor: keeps every frame that reaches it, in order."""

    def __init__(self) -> None:
        super().__init__()
        self.frames: list[Frame] = []

    async def process_frame(self, frame: Frame, direction: FrameDirection) -> None:
        await super().process_frame(frame, direction)
        self.frames.append(frame)
        await self.push_frame(frame, direction)


def through_pipecat(processor: BackchannelProcessor, frames: Iterable[Frame]) -> list[Frame]:
    """Every frame that reached the end of Pipeline([processor, Collect()]), run by Pipecat's worker and
    runner on ``frames`` then an EndFrame."""
    collect = Collect()

    async def main() -> None:
        params = PipelineParams(audio_out_sample_rate=OUT_RATE)
        worker = PipelineWorker(
            Pipeline([processor, collect]), params=params, enable_rtvi=False, idle_timeout_secs=None
        )
        await worker.queue_frames([*frames, EndFrame()])
        runner = WorkerRunner(handle_sigint=False)
        await runner.add_workers(worker)
        await runner.run()

    asyncio.run(main())
    assert isinstance(collect.frames[-1], EndFrame)  # the run ended as asked, after everything else
    return collect.frames


def audio_frames(pcm: np.ndarray, rate: int, sizes: Sequence[int]) -> list[InputAudioRawFrame]:
    """``pcm`` (samples, channels) int16 cut into input frames of ``sizes`` samples in turn."""
    frames, at, k = [], 0, 0
    while at < len(pcm):
        n = sizes[k % len(sizes)]
        frames.append(InputAudioRawFrame(audio=pcm[at : at + n].tobytes(), sample_rate=rate, num_channels=pcm.shape[1]))
        at, k = at + n, k + 1
    return frames


def onsets(frames: list[Frame]) -> list[BackchannelFrame]:
    return [f for f in frames if isinstance(f, BackchannelFrame)]


def assert_passed_unchanged(frames: list[Frame], sent: list[InputAudioRawFrame]) -> None:
    passed = [f for f in frames if isinstance(f, InputAudioRawFrame)]
    assert len(passed) == len(sent) and all(a is b for a, b in zip(passed, sent, strict=True))
    assert [f.audio for f in passed] == [f.audio for f in sent]


def assert_sounds_follow_onsets(frames: list[Frame]) -> None:
    """After each laugh and "mm-hmm" onset, its sound at the output rate; after the silent kinds, none."""
    heard: list[tuple[str, bytes]] = []
    for f in frames:
        if isinstance(f, BackchannelFrame):
            heard.append((f.kind, b""))
        elif isinstance(f, OutputAudioRawFrame):
            assert f.sample_rate == OUT_RATE and f.num_channels == 1
            heard[-1] = (heard[-1][0], heard[-1][1] + f.audio)
    assert {k for k, _ in heard} & {"laugh", "verbal"} and {k for k, _ in heard} - {"laugh", "verbal"}
    for kind, audio in heard:
        want = onset_sound(kind, OUT_RATE) if kind in ("laugh", "verbal") else np.zeros(0)
        got = np.frombuffer(audio, np.int16) / 32767
        assert len(got) == len(want) and np.allclose(got, want, atol=1 / 32767)


def test_the_onsets_through_pipecat_are_agent_runs_whatever_the_frame_size(
    agent_run_case: tuple[list[dict[str, str]], np.ndarray, int], kinds_model: Path
) -> None:
    rows, pcm, rate = agent_run_case
    irregular = np.random.default_rng(len(pcm)).integers(1, 2000, 64).tolist()
    for sizes in ([160], [320], irregular):  # 10 or 20 ms (Pipecat's transports), and any size
        sent = audio_frames(pcm, rate, sizes)
        frames = through_pipecat(BackchannelProcessor(kinds_model, threshold=0.0, sounds=True), sent)
        assert_same_onsets(onsets(frames), rows)
        assert_passed_unchanged(frames, sent)
        assert_sounds_follow_onsets(frames)


def test_other_rates_and_channels_are_heard_as_the_agent_hears_them(speech_path: Path, kinds_model: Path) -> None:
    voice, rate = sf.read(speech_path, dtype="int16")
    assert rate == 22050
    voice = voice[: 8 * rate]
    pcm = np.stack([voice, voice[::-1] // 2], axis=1)  # stereo: the speech and a quieter other voice
    want = Agent(kinds_model, threshold=0.0, input_rate=rate).push(pcm.mean(axis=1, dtype=np.float32) / 32768)
    want_onsets = [(d.step, d.kind_onset, d.q) for d in want if d.kind_onset]
    assert len(want_onsets) > 5
    for sizes in ([441], [882, 37]):
        frames = through_pipecat(BackchannelProcessor(kinds_model, threshold=0.0), audio_frames(pcm, rate, sizes))
        assert [(f.step, f.kind, f.q) for f in onsets(frames)] == want_onsets


def test_bot_speaking_frames_hold_the_listening_kinds_back(speech_wav: Path, kinds_model: Path) -> None:
    pcm, rate = sf.read(speech_wav, dtype="int16", always_2d=True)
    sent = audio_frames(pcm, rate, [320])
    speaking = [(k // 60) % 2 == 1 for k in range(len(sent))]  # the bot speaks every other 1.2 s
    frames: list[Frame] = []
    for k, frame in enumerate(sent):
        if speaking[k] != (k > 0 and speaking[k - 1]):
            frames.append(BotStartedSpeakingFrame() if speaking[k] else BotStoppedSpeakingFrame())
        frames.append(frame)
    agent = Agent(kinds_model, threshold=0.0)
    want = [d for f, talk in zip(sent, speaking, strict=True) for d in agent.push(_pcm(f), agent_speaking=talk)]
    want_onsets = [(d.step, d.kind_onset, d.speaking) for d in want if d.kind_onset]
    heard = through_pipecat(BackchannelProcessor(kinds_model, threshold=0.0), frames)
    got = [(f.step, f.kind, f.speaking) for f in onsets(heard)]
    assert got == want_onsets
    while_speaking = {kind for _, kind, talk in got if talk}
    assert while_speaking and not while_speaking & LISTENING  # laughs and smiles only over the bot's voice
    assert {kind for _, kind, talk in got if not talk} & LISTENING


def _pcm(frame: InputAudioRawFrame) -> np.ndarray:
    return np.frombuffer(frame.audio, np.int16)


def test_a_missing_or_broken_model_fails_at_construction(kinds_model: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken" / "model"
    broken.mkdir(parents=True)
    (broken / "model.json").write_text("{not json")
    for source, error in ((tmp_path / "missing", CheckpointError), (broken.parent, CheckpointError)):
        with pytest.raises(error) as caught:
            BackchannelProcessor(source)
        assert "\n" not in str(caught.value) and str(source) in str(caught.value)
    with pytest.raises(ParameterError, match="threshold"):
        BackchannelProcessor(kinds_model, threshold=1.5)
    with pytest.raises(ParameterError, match="'hum'"):
        BackchannelProcessor(kinds_model, sounds={"hum": tmp_path / "x.wav"})
    with pytest.raises(DataError, match="no such file"):
        BackchannelProcessor(kinds_model, sounds={"laugh": tmp_path / "x.wav"})


def test_a_sound_file_is_played_at_the_output_rate(speech_wav: Path, kinds_model: Path, tmp_path: Path) -> None:
    hum = tmp_path / "hum.wav"
    tone = 0.25 * np.sin(2 * math.pi * 200 * np.arange(8000) / 16000)
    sf.write(hum, tone, 16000, subtype="PCM_16")
    pcm, rate = sf.read(speech_wav, dtype="int16", always_2d=True)
    frames = through_pipecat(
        BackchannelProcessor(kinds_model, threshold=0.0, sounds={"nod": hum}, sound_rate=8000),
        audio_frames(pcm, rate, [320]),
    )
    played: dict[int, int] = {}
    last, kind = -1, ""
    for f in frames:
        if isinstance(f, BackchannelFrame):
            played[f.id] = 0
            last, kind = f.id, f.kind
        elif isinstance(f, OutputAudioRawFrame):
            assert kind == "nod" and f.sample_rate == 8000
            played[last] += f.num_frames
    nods = [f.id for f in onsets(frames) if f.kind == "nod"]
    assert nods and all(played[i] == 4000 for i in nods)  # 0.5 s at 8 kHz after each nod
    assert sum(played.values()) == 4000 * len(nods)  # and nothing after the other kinds
