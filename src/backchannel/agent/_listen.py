"""What the framework adapters share (``pipecat.py``, ``livekit.py``): :class:`Listener`, an :class:`Agent` hearing
16-bit PCM frames of any rate and channel count, and the sounds of its onsets as 16-bit PCM chunks."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import soxr

from backchannel.agent._agent import Agent, Decision
from backchannel.agent._model import AgentModel, load_agent_model
from backchannel.agent._run import SOUNDED, onset_sound
from backchannel.errors import ParameterError
from backchannel.features import read_audio

__all__ = ["Listener"]

_FILE_RATE = 48000
"""the rate a sound file is read at when the listener is built (resampled to the sounds' rate later)"""
_SOUND_FRAME_S = 0.020
"""the length of each chunk of a sound"""

Sounds = bool | Mapping[str, str | os.PathLike[str]]
"""True: the built-in sounds; a mapping: each kind's sound file; False: none"""


class Listener:
    """A model's agent hearing the user's 16-bit PCM frames; a change of rate starts a new stream.

    The model is loaded and the agent compiled and warmed up here, so a missing or broken model fails at
    construction (the toolkit's one-line error) and the first frame heard never waits for a compile.
    ``sounds``: True (the built-in laugh and "mm-hmm"), a mapping from a kind to a mono WAV/FLAC file
    (read here), or False; ``sound_rate``: their Hz (None: the host's, set before :meth:`sound_chunks`).
    """

    def __init__(
        self,
        model: AgentModel | str | os.PathLike[str],
        *,
        threshold: float,
        min_gap_s: float | None,
        seed: int,
        backend: str,
        sounds: Sounds,
        sound_rate: int | None,
    ) -> None:
        self.model = model if isinstance(model, AgentModel) else load_agent_model(model, backend=backend)
        self._options: dict[str, Any] = {"threshold": threshold, "min_gap_s": min_gap_s, "seed": seed}
        self.agent = Agent(self.model, **self._options)
        """the agent of the current stream (its rate the frames')"""
        self.agent.push(np.zeros(2 * self.model.features.sample_rate, np.float32))  # compiled and warm, so that a
        self.agent.reset()  # worker thread never holds the interpreter for a compile
        if sound_rate is not None and sound_rate <= 0:
            raise ParameterError(f"sound_rate={sound_rate} must be > 0")
        self.sound_rate = sound_rate
        self._sound_files = _sound_files(sounds, self.model.action_names)

    def onsets(self, pcm: bytes | memoryview, rate: int, channels: int, *, speaking: bool) -> list[Decision]:
        """The onsets of the steps these interleaved 16-bit samples complete (``speaking``: the host's own voice)."""
        if rate != self.agent.stream.input_rate:
            self.agent = Agent(self.model, input_rate=rate, **self._options)
        return [d for d in self.agent.push(_mono(pcm, channels), agent_speaking=speaking) if d.kind_onset]

    def sound_chunks(self) -> dict[str, list[bytes]]:
        """Each sounded kind's sound at :attr:`sound_rate`: 16-bit mono PCM in chunks of :data:`_SOUND_FRAME_S`."""
        rate = self.sound_rate
        if rate is None:
            raise ParameterError("the sounds' rate is not set")
        return {kind: _chunks(_sound(kind, x, rate), rate) for kind, x in self._sound_files.items()}


def _mono(pcm: bytes | memoryview, channels: int) -> np.ndarray:
    """16-bit PCM as one channel: as it is for mono, else the mean of the channels in [-1, 1]."""
    samples = np.frombuffer(pcm, np.int16)
    if channels == 1:
        return samples
    return np.asarray(samples.reshape(-1, channels).mean(axis=1, dtype=np.float32) / np.float32(32768.0))


def _sound_files(sounds: Sounds, names: tuple[str, ...]) -> dict[str, Any]:
    """Each sounded kind's source: a mono file's samples at :data:`_FILE_RATE`, or None for the built-in sound."""
    if sounds is True:
        return {kind: None for kind in SOUNDED if kind in names}
    if sounds is False:
        return {}
    unknown = sorted(set(sounds) - set(names[1:]))
    if unknown:
        raise ParameterError(f"sounds: {unknown} are not kinds of the model (its kinds: {list(names[1:])})")
    return {kind: read_audio(path, sample_rate=_FILE_RATE).samples for kind, path in sounds.items()}


def _sound(kind: str, samples: np.ndarray | None, rate: int) -> np.ndarray:
    """The sound of ``kind`` at ``rate``: the built-in one (None) or a file's samples, resampled."""
    if samples is None:
        return onset_sound(kind, rate)
    return np.asarray(soxr.resample(samples, _FILE_RATE, rate, quality="HQ"), np.float32)


def _chunks(sound: np.ndarray, rate: int) -> list[bytes]:
    """16-bit PCM of ``sound`` in chunks of :data:`_SOUND_FRAME_S`."""
    pcm = (np.clip(sound, -1.0, 1.0) * 32767).astype("<i2")
    n = max(1, int(round(_SOUND_FRAME_S * rate)))
    return [pcm[at : at + n].tobytes() for at in range(0, len(pcm), n)]
