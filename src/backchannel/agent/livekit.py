"""Backchannel in a LiveKit agent: :class:`BackchannelListener` (``backchannel[livekit]``).

The listener reads the user's audio as LiveKit delivers it (an ``rtc.AudioStream``'s frame events, or any
async iterable of ``rtc.AudioFrame``), steps an :class:`~backchannel.agent.Agent` on it beside the audio
path (a task takes the frames as they come, a worker thread decides them), and yields a
:class:`BackchannelEvent` at each onset, with the onset's sound as ``rtc.AudioFrame``\\ s if asked. The
agent's own speech is the ``AgentSession``'s state "speaking" (:meth:`BackchannelListener.follow`) or
whatever its host sets in :attr:`BackchannelListener.agent_speaking`. docs/agent.md says how to wire it.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterable, AsyncIterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from livekit import rtc

from backchannel.agent._agent import Agent, Decision
from backchannel.agent._listen import Listener, Sounds
from backchannel.agent._model import AgentModel
from backchannel.errors import ParameterError

if TYPE_CHECKING:
    from livekit.agents import AgentSession, AgentStateChangedEvent

__all__ = ["BackchannelEvent", "BackchannelListener"]

Heard = tuple[rtc.AudioFrame, bool] | None
"""a frame and whether the agent spoke when it came; None: the audio ended"""


@dataclass(frozen=True)
class BackchannelEvent:
    """The agent starts a backchannel: yielded by :meth:`BackchannelListener.listen` at each onset."""

    kind: str
    """the kind starting ("laugh", "nod", "head_shake", "smile", "verbal")"""
    time_s: float
    """stream time of the onset: the end of its 25 ms step, from the first user audio the listener heard"""
    step: int
    """index of the onset's step in the stream (0-based)"""
    q: dict[str, float]
    """Q(s, a) per action name ("none", then each kind) at the onset's state"""
    speaking: bool = False
    """the agent was speaking at the onset (as :attr:`BackchannelListener.agent_speaking` said)"""
    sound: tuple[rtc.AudioFrame, ...] = ()
    """the onset's sound in 20 ms mono frames at the listener's ``sound_rate``, for an ``rtc.AudioSource``"""


class BackchannelListener:
    """A learned backchannel policy listening to the user in a LiveKit agent.

    Give :meth:`listen` the user's audio track as an ``rtc.AudioStream`` (or any async iterable of
    ``rtc.AudioFrame``: any rate and channel count; the channels are averaged, other rates resampled as
    :class:`Agent` resamples; a change of rate starts a new stream). The model is loaded when it is
    built, so a missing or broken model fails there, with the toolkit's one-line error.

    Parameters
    ----------
    model : AgentModel | path
        A RUN folder, a model folder or an exported ``.onnx`` file (:func:`load_agent_model`).
    threshold, min_gap_s, seed, backend
        As :class:`Agent`'s (the same model, seed and audio act as ``backchannel agent run``).
    sounds : bool | mapping
        Give each onset its sound (:attr:`BackchannelEvent.sound`): ``True`` the built-in ones (a short
        laugh, an "mm-hmm" for ``verbal``), or a mapping from a kind to a mono WAV/FLAC file of its
        sound; ``False`` (default) none.
    sound_rate : int
        Hz of the sound frames (default 48000, an ``rtc.AudioSource(48000, 1)``'s).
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
        sound_rate: int = 48000,
    ) -> None:
        options: dict[str, Any] = {"threshold": threshold, "min_gap_s": min_gap_s, "seed": seed, "backend": backend}
        self._listener = Listener(model, sounds=sounds, sound_rate=sound_rate, **options)
        self.model = self._listener.model
        self.sound_rate = sound_rate
        self._sounds = self._listener.sound_chunks()
        self.agent_speaking = False
        """the agent speaks now: the audio that comes meanwhile is heard as ``agent_speaking``"""
        self._listening = False

    @property
    def agent(self) -> Agent:
        """the agent of the current stream (its rate the frames')"""
        return self._listener.agent

    def follow(self, session: AgentSession[Any]) -> None:
        """Take :attr:`agent_speaking` from the session's agent state: speaking while it is "speaking"."""
        session.on("agent_state_changed", self._on_agent_state)

    def _on_agent_state(self, event: AgentStateChangedEvent) -> None:
        self.agent_speaking = event.new_state == "speaking"

    async def listen(
        self, audio: AsyncIterable[rtc.AudioFrame | rtc.AudioFrameEvent]
    ) -> AsyncIterator[BackchannelEvent]:
        """The backchannels of one stream of the user's audio, as they are decided, until the audio ends."""
        if self._listening:
            raise ParameterError("the listener is listening to a stream already (one stream at a time)")
        self._listening = True
        self.agent.reset()
        heard: asyncio.Queue[Heard] = asyncio.Queue()
        reading = asyncio.create_task(self._read(audio, heard))
        try:
            ended = False
            while not ended:
                batch = [await heard.get()]
                while not heard.empty():
                    batch.append(heard.get_nowait())
                ended = batch[-1] is None
                for decision in await asyncio.to_thread(self._hear, [b for b in batch if b is not None]):
                    yield self._event(decision)
            await reading  # the audio's own error, if it ended in one
        finally:
            reading.cancel()
            self._listening = False

    async def _read(
        self, audio: AsyncIterable[rtc.AudioFrame | rtc.AudioFrameEvent], heard: asyncio.Queue[Heard]
    ) -> None:
        """Each frame as it comes, with the agent's speaking state at that moment."""
        try:
            async for item in audio:
                heard.put_nowait((item.frame if isinstance(item, rtc.AudioFrameEvent) else item, self.agent_speaking))
        finally:
            heard.put_nowait(None)

    def _hear(self, batch: list[tuple[rtc.AudioFrame, bool]]) -> list[Decision]:
        """The onsets of the steps these frames complete (in the worker thread)."""
        return [
            onset
            for frame, speaking in batch
            for onset in self._listener.onsets(
                frame.data[: frame.samples_per_channel * frame.num_channels],
                frame.sample_rate,
                frame.num_channels,
                speaking=speaking,
            )
        ]

    def _event(self, decision: Decision) -> BackchannelEvent:
        kind = str(decision.kind_onset)
        sound = tuple(rtc.AudioFrame(c, self.sound_rate, 1, len(c) // 2) for c in self._sounds.get(kind, ()))
        return BackchannelEvent(kind, decision.time_s, decision.step, decision.q, decision.speaking, sound)
