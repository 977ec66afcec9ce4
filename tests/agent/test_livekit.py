"""The LiveKit listener inside LiveKit's own types, with no server: its onsets are ``agent run``'s on the same audio
whatever the ``rtc.AudioFrame``\\ s' size, rate and channels, a real ``AgentSession``'s "speaking" state holds the
listening kinds back, the sounds come as ``rtc.AudioFrame``\\ s, a local ``rtc.AudioStream`` is heard as its frames
are, and a bad model fails at construction.

livekit-agents (the extra ``backchannel[livekit]``) installs into .venv beside every pin, so `make test` puts it
there and these tests run with the others."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from livekit import rtc
from livekit.agents import AgentSession

from agent_fixtures import assert_same_onsets
from backchannel import CheckpointError, DataError, ParameterError
from backchannel.agent import Agent
from backchannel.agent._run import onset_sound
from backchannel.agent.livekit import BackchannelEvent, BackchannelListener

LISTENING = {"nod", "head_shake", "verbal"}  # the kinds that start only while the agent listens


def audio_frames(pcm: np.ndarray, rate: int, sizes: Sequence[int]) -> list[rtc.AudioFrame]:
    """``pcm`` (samples, channels) int16 cut into LiveKit frames of ``sizes`` samples per channel in turn."""
    frames, at, k = [], 0, 0
    while at < len(pcm):
        chunk = pcm[at : at + sizes[k % len(sizes)]]
        frames.append(rtc.AudioFrame(chunk.tobytes(), rate, pcm.shape[1], len(chunk)))
        at, k = at + len(chunk), k + 1
    return frames


async def delivered(
    frames: Sequence[rtc.AudioFrame], before: Callable[[int], None] = lambda k: None
) -> AsyncIterator[rtc.AudioFrame | rtc.AudioFrameEvent]:
    """The frames as LiveKit delivers them: every other one in an ``rtc.AudioFrameEvent`` (an ``AudioStream``'s);
    ``before(k)`` is called before frame k comes."""
    for k, frame in enumerate(frames):
        before(k)
        yield rtc.AudioFrameEvent(frame) if k % 2 else frame
        await asyncio.sleep(0)  # a frame at a time, as from a track


def heard(
    listener: BackchannelListener, audio: AsyncIterator[rtc.AudioFrame | rtc.AudioFrameEvent]
) -> list[BackchannelEvent]:
    async def main() -> list[BackchannelEvent]:
        return [event async for event in listener.listen(audio)]

    return asyncio.run(main())


def assert_sounds_are_the_onsets(events: list[BackchannelEvent], rate: int) -> None:
    """Each laugh and "mm-hmm" onset carries its sound in 20 ms mono frames at ``rate``; the silent kinds none."""
    kinds = {e.kind for e in events}
    assert kinds & {"laugh", "verbal"} and kinds - {"laugh", "verbal"}
    for event in events:
        assert all(f.sample_rate == rate and f.num_channels == 1 for f in event.sound)
        assert all(f.samples_per_channel == rate // 50 for f in event.sound[:-1])
        want = onset_sound(event.kind, rate) if event.kind in ("laugh", "verbal") else np.zeros(0)
        got = np.concatenate([np.asarray(f.data, np.int16) for f in event.sound] or [np.zeros(0)]) / 32767
        assert len(got) == len(want) and np.allclose(got, want, atol=1 / 32767)


def test_the_onsets_are_agent_runs_whatever_the_frame_size(
    agent_run_case: tuple[list[dict[str, str]], np.ndarray, int], kinds_model: Path
) -> None:
    rows, pcm, rate = agent_run_case
    irregular = np.random.default_rng(len(pcm)).integers(1, 2000, 64).tolist()
    listener = BackchannelListener(kinds_model, threshold=0.0, sounds=True)
    for sizes in ([160], [480], irregular):  # 10 or 30 ms, and any size; one listener, a stream each
        events = heard(listener, delivered(audio_frames(pcm, rate, sizes)))
        assert_same_onsets(events, rows)
        assert_sounds_are_the_onsets(events, 48000)


@pytest.mark.parametrize(("rate", "channels", "sizes"), [(22050, 2, [441, 37]), (48000, 1, [480]), (48000, 2, [960])])
def test_other_rates_and_channels_are_heard_as_the_agent_hears_them(
    speech_path: Path, kinds_model: Path, rate: int, channels: int, sizes: list[int]
) -> None:
    import soxr

    voice, file_rate = sf.read(speech_path, dtype="float32")
    voice = np.asarray(soxr.resample(voice[: 8 * file_rate], file_rate, rate), np.float32)
    voice = (np.clip(voice, -1, 1) * 32767).astype(np.int16)
    pcm = np.stack([voice, voice[::-1] // 2], axis=1)[:, :channels]  # stereo: the speech and a quieter other voice
    mono = pcm[:, 0] if channels == 1 else pcm.mean(axis=1, dtype=np.float32) / 32768
    want = Agent(kinds_model, threshold=0.0, input_rate=rate).push(mono)
    want_onsets = [(d.step, d.kind_onset, d.q) for d in want if d.kind_onset]
    assert len(want_onsets) > 5
    events = heard(BackchannelListener(kinds_model, threshold=0.0), delivered(audio_frames(pcm, rate, sizes)))
    assert [(e.step, e.kind, e.q) for e in events] == want_onsets


def test_the_sessions_speaking_state_holds_the_listening_kinds_back(speech_wav: Path, kinds_model: Path) -> None:
    """An ``AgentSession`` (no room, no models) steps its agent state as its activity does when its speech plays
    and stops (``_update_agent_state``, which emits "agent_state_changed"); the listener follows it."""
    pcm, rate = sf.read(speech_wav, dtype="int16", always_2d=True)
    frames = audio_frames(pcm, rate, [160])
    speaking = [(k // 120) % 2 == 1 for k in range(len(frames))]  # the agent speaks every other 1.2 s
    listener = BackchannelListener(kinds_model, threshold=0.0)

    async def main() -> list[tuple[int, str, bool]]:
        session: AgentSession[None] = AgentSession()
        listener.follow(session)

        def state_before(k: int) -> None:
            session._update_agent_state("speaking" if speaking[k] else "listening")

        return [(e.step, e.kind, e.speaking) async for e in listener.listen(delivered(frames, state_before))]

    got = asyncio.run(main())
    agent = Agent(kinds_model, threshold=0.0)
    want = [d for f, talk in zip(frames, speaking, strict=True) for d in agent.push(_pcm(f), agent_speaking=talk)]
    assert got == [(d.step, d.kind_onset, d.speaking) for d in want if d.kind_onset]
    while_speaking = {kind for _, kind, talk in got if talk}
    assert while_speaking and not while_speaking & LISTENING  # laughs and smiles only over the agent's voice
    assert {kind for _, kind, talk in got if not talk} & LISTENING


def _pcm(frame: rtc.AudioFrame) -> np.ndarray:
    return np.asarray(frame.data, np.int16)


def test_a_local_audio_stream_is_heard_as_its_frames_are(speech_wav: Path, kinds_model: Path) -> None:
    """LiveKit's own path with no room: an AudioSource's track read back by an AudioStream, the listener given the
    stream; what it heard is the agent on the frames that stream delivered."""
    pcm, rate = sf.read(speech_wav, dtype="int16", always_2d=True)
    pcm = pcm[: 4 * rate]

    async def main() -> tuple[list[BackchannelEvent], list[rtc.AudioFrame]]:
        source = rtc.AudioSource(rate, 1)
        track = rtc.LocalAudioTrack.create_audio_track("user", source)
        stream = rtc.AudioStream.from_track(track=track, sample_rate=rate, num_channels=1)
        came: list[rtc.AudioFrame] = []

        async def tee() -> AsyncIterator[rtc.AudioFrameEvent]:
            async for event in stream:
                came.append(event.frame)
                yield event
                if sum(f.samples_per_channel for f in came) >= len(pcm):
                    return

        async def capture() -> None:
            for frame in audio_frames(pcm, rate, [rate // 100]):
                await source.capture_frame(frame)

        capturing = asyncio.create_task(capture())
        events = [event async for event in BackchannelListener(kinds_model, threshold=0.0).listen(tee())]
        await capturing
        await stream.aclose()
        await source.aclose()
        return events, came

    events, came = asyncio.run(main())
    agent = Agent(kinds_model, threshold=0.0)
    want = [d for f in came for d in agent.push(_pcm(f)) if d.kind_onset]
    assert len(want) >= 3
    assert [(e.step, e.kind, e.q) for e in events] == [(d.step, d.kind_onset, d.q) for d in want]


def test_a_missing_or_broken_model_fails_at_construction(kinds_model: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken" / "model"
    broken.mkdir(parents=True)
    (broken / "model.json").write_text("{not json")
    for source in (tmp_path / "missing", broken.parent):
        with pytest.raises(CheckpointError) as caught:
            BackchannelListener(source)
        assert "\n" not in str(caught.value) and str(source) in str(caught.value)
    with pytest.raises(ParameterError, match="threshold"):
        BackchannelListener(kinds_model, threshold=1.5)
    with pytest.raises(ParameterError, match="'hum'"):
        BackchannelListener(kinds_model, sounds={"hum": tmp_path / "x.wav"})
    with pytest.raises(DataError, match="no such file"):
        BackchannelListener(kinds_model, sounds={"laugh": tmp_path / "x.wav"})
    with pytest.raises(ParameterError, match="sound_rate"):
        BackchannelListener(kinds_model, sound_rate=0)


def test_a_sound_file_is_given_at_the_sound_rate(speech_wav: Path, kinds_model: Path, tmp_path: Path) -> None:
    hum = tmp_path / "hum.wav"
    tone = 0.25 * np.sin(2 * math.pi * 200 * np.arange(8000) / 16000)
    sf.write(hum, tone, 16000, subtype="PCM_16")
    pcm, rate = sf.read(speech_wav, dtype="int16", always_2d=True)
    listener = BackchannelListener(kinds_model, threshold=0.0, sounds={"nod": hum}, sound_rate=8000)
    events = heard(listener, delivered(audio_frames(pcm, rate, [320])))
    nods = [e for e in events if e.kind == "nod"]
    assert nods and all(sum(f.samples_per_channel for f in e.sound) == 4000 for e in nods)  # 0.5 s at 8 kHz
    assert all(f.sample_rate == 8000 for e in nods for f in e.sound)
    assert not any(e.sound for e in events if e.kind != "nod")


def test_the_audios_own_error_ends_the_listening(speech_wav: Path, kinds_model: Path) -> None:
    pcm, rate = sf.read(speech_wav, dtype="int16", always_2d=True)

    async def broken() -> AsyncIterator[rtc.AudioFrame]:
        for frame in audio_frames(pcm[: 3 * rate], rate, [160]):
            yield frame
        raise ConnectionError("the track went away")

    listener = BackchannelListener(kinds_model, threshold=0.0)
    with pytest.raises(ConnectionError, match="went away"):
        heard(listener, broken())
    assert listener.agent.steps == 3 * rate // 400  # every frame that came was heard first
