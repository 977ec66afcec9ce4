"""Backchannel in a Pipecat bot: :class:`BackchannelProcessor`, one line in the pipeline (``backchannel[pipecat]``).

The processor reads the user's audio from the input audio frames passing through it, steps an
:class:`~backchannel.agent.Agent` on them beside the audio path (the agent's work runs in a worker
thread, fed by a queue, so the frames go on at once), and passes every frame on unchanged. The bot's
own speech, told by Pipecat's bot-speaking frames, is the agent's ``agent_speaking``. On each onset it
pushes a :class:`BackchannelFrame` downstream and, if asked, the onset's sound as output audio frames.
docs/agent.md says where it goes in a bot.
"""

from __future__ import annotations

import asyncio
import os
from dataclasses import dataclass
from typing import Any

from pipecat.frames.frames import (
    BotStartedSpeakingFrame,
    BotStoppedSpeakingFrame,
    CancelFrame,
    DataFrame,
    EndFrame,
    Frame,
    InputAudioRawFrame,
    OutputAudioRawFrame,
    StartFrame,
    StopFrame,
)
from pipecat.processors.frame_processor import FrameDirection, FrameProcessor, FrameProcessorSetup

from backchannel.agent._agent import Agent, Decision
from backchannel.agent._listen import Listener, Sounds
from backchannel.agent._model import AgentModel

__all__ = ["BackchannelFrame", "BackchannelProcessor"]


@dataclass
class BackchannelFrame(DataFrame):
    """The agent starts a backchannel: pushed downstream by :class:`BackchannelProcessor` at each onset."""

    kind: str
    """the kind starting ("laugh", "nod", "head_shake", "smile", "verbal")"""
    time_s: float
    """stream time of the onset: the end of its 25 ms step, from the first user audio the processor heard"""
    step: int
    """index of the onset's step in the stream (0-based)"""
    q: dict[str, float]
    """Q(s, a) per action name ("none", then each kind) at the onset's state"""
    speaking: bool = False
    """the bot was speaking at the onset (as its bot-speaking frames said)"""

    def __str__(self) -> str:
        return f"{self.name}(kind: {self.kind}, time_s: {self.time_s:.3f}, step: {self.step})"


class BackchannelProcessor(FrameProcessor):
    """A learned backchannel policy listening to the user in a Pipecat pipeline.

    Put it right after the transport's input: it hears the user's input audio frames (any rate and
    channel count: the channels are averaged, other rates resampled as :class:`Agent` resamples; a
    change of rate starts a new stream) and Pipecat's bot-speaking frames, and passes every frame on
    unchanged. The model is loaded when it is built, so a missing or broken model fails there, with
    the toolkit's one-line error.

    Parameters
    ----------
    model : AgentModel | path
        A RUN folder, a model folder or an exported ``.onnx`` file (:func:`load_agent_model`).
    threshold, min_gap_s, seed, backend
        As :class:`Agent`'s (the same model, seed and audio act as ``backchannel agent run``).
    sounds : bool | mapping
        Push the sound of each onset downstream as output audio frames: ``True`` the built-in ones (a
        short laugh, an "mm-hmm" for ``verbal``: those of ``agent serve --demo``), or a mapping from a
        kind to a mono WAV/FLAC file of its sound; ``False`` (default) none.
    sound_rate : int, optional
        Hz of the sound frames (default: the pipeline's ``audio_out_sample_rate``).
    **kwargs
        Passed to :class:`FrameProcessor` (``name``, ...).

    Its event ``on_backchannel`` is called with each :class:`BackchannelFrame` before it is pushed.
    """

    def __init__(
        self,
        model: AgentModel | str | os.PathLike[str],
        *,
        threshold: float = 0.5,
        min_gap_s: float | None = None,
        seed: int = 0,
        backend: str = "auto",
        sounds: Sounds = False,
        sound_rate: int | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self._listener = Listener(
            model,
            threshold=threshold,
            min_gap_s=min_gap_s,
            seed=seed,
            backend=backend,
            sounds=sounds,
            sound_rate=sound_rate,
        )
        self.model = self._listener.model
        self._sounds: dict[str, list[bytes]] = {}
        self._heard: asyncio.Queue[tuple[InputAudioRawFrame, bool]] = asyncio.Queue()
        self._deciding: asyncio.Task[None] | None = None
        self.bot_speaking = False
        """the bot speaks now (between a BotStartedSpeakingFrame and a BotStoppedSpeakingFrame)"""
        self._register_event_handler("on_backchannel")

    async def setup(self, setup: FrameProcessorSetup) -> None:
        await super().setup(setup)
        self._listener.sound_rate = self._listener.sound_rate or setup.audio_out_sample_rate
        self._sounds = self._listener.sound_chunks()

    @property
    def agent(self) -> Agent:
        """the agent of the current stream (its rate the input frames')"""
        return self._listener.agent

    async def cleanup(self) -> None:
        await self._stop_deciding()
        await super().cleanup()

    async def process_frame(self, frame: Frame, direction: FrameDirection) -> None:
        await super().process_frame(frame, direction)
        if isinstance(frame, InputAudioRawFrame):
            self._heard.put_nowait((frame, self.bot_speaking))
        elif isinstance(frame, BotStartedSpeakingFrame | BotStoppedSpeakingFrame):
            self.bot_speaking = isinstance(frame, BotStartedSpeakingFrame)
        elif isinstance(frame, StartFrame):
            self.agent.reset()
            self._heard = asyncio.Queue()  # of this run's event loop
            self._deciding = self.create_task(self._decide(), name=f"{self}::decide")
        elif isinstance(frame, EndFrame | StopFrame):
            await self._heard.join()  # every onset of the audio heard is pushed before the end
        elif isinstance(frame, CancelFrame):
            await self._stop_deciding()
        await self.push_frame(frame, direction)

    async def _stop_deciding(self) -> None:
        if self._deciding is not None:
            await self.cancel_task(self._deciding)
            self._deciding = None

    async def _decide(self) -> None:
        """Beside the audio path: the frames heard so far, stepped in a worker thread; their onsets pushed."""
        while True:
            batch = [await self._heard.get()]
            while not self._heard.empty():
                batch.append(self._heard.get_nowait())
            try:
                for decision in await asyncio.to_thread(self._hear, batch):
                    await self._push_onset(decision)
            except Exception as exc:  # a frame the agent refuses: said in the pipeline, the next ones heard
                await self.push_error(f"{self}: {exc}", exception=exc)
            finally:
                for _ in batch:
                    self._heard.task_done()

    def _hear(self, batch: list[tuple[InputAudioRawFrame, bool]]) -> list[Decision]:
        """The onsets of the steps these frames complete (in the worker thread)."""
        return [
            onset
            for frame, speaking in batch
            for onset in self._listener.onsets(frame.audio, frame.sample_rate, frame.num_channels, speaking=speaking)
        ]

    async def _push_onset(self, decision: Decision) -> None:
        kind = str(decision.kind_onset)
        frame = BackchannelFrame(kind, decision.time_s, decision.step, decision.q, decision.speaking)
        await self._call_event_handler("on_backchannel", frame)
        await self.push_frame(frame)
        for chunk in self._sounds.get(kind, ()):
            await self.push_frame(
                OutputAudioRawFrame(audio=chunk, sample_rate=self._listener.sound_rate, num_channels=1)
            )
