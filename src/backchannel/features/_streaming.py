"""The streaming extractor: audio in chunks of any size, each state out as soon as its step ends.

A thin stateful wrapper over the functional core: it buffers samples until a step completes, calls
:func:`~backchannel.features._frames.frame_features` on the completed steps (with the history the
core needs), and :func:`~backchannel.features._functionals.window_functionals` on the last window
of frames. The batch extractor calls the same two functions on the whole recording.
"""

from __future__ import annotations

import numpy as np
import soxr

from backchannel.config import FeatureConfig
from backchannel.errors import ParameterError
from backchannel.features._audio import check_finite
from backchannel.features._batch import BatchStreamingExtractor
from backchannel.features._frames import StreamState, frame_features
from backchannel.features._functionals import window_functionals

_STEPWISE = 3
"""pushes that complete at most this many steps go step by step through the fused one-row step (25-45 µs
a step, measured); from four steps on, ``frame_features`` on the whole block costs less per step"""

__all__ = ["StreamingExtractor"]


class StreamingExtractor:
    """Turn a live audio stream into frame features and 209-dim states, step by step.

    Parameters
    ----------
    config : FeatureConfig, optional
        The feature pipeline (validated here, so a bad one fails at start-up).
    input_rate : int, optional
        Hz of the pushed audio; anything but ``config.sample_rate`` goes through libsoxr's
        streaming resampler.

    Examples
    --------
    >>> ex = StreamingExtractor()
    >>> states = [ex.push(np.zeros(400, np.float32)) for _ in range(40)]
    >>> [s.shape for s in states[-2:]]
    [(0, 209), (1, 209)]
    >>> ex.steps
    40
    """

    def __init__(self, config: FeatureConfig | None = None, *, input_rate: int | None = None) -> None:
        self.config = config or FeatureConfig()
        rate = input_rate or self.config.sample_rate
        if rate <= 0:
            raise ParameterError(f"input_rate={input_rate} must be > 0")
        self._resampler = (
            None
            if rate == self.config.sample_rate
            else soxr.ResampleStream(rate, self.config.sample_rate, 1, dtype="float32", quality="HQ")
        )
        self.input_rate = rate
        self.reset()

    @classmethod
    def from_state(cls, state: StreamState, config: FeatureConfig | None = None) -> StreamingExtractor:
        """An extractor that goes on from ``state`` (a batch row's, say: ``batch.state(row)``), at the config's rate."""
        ex = cls(config)
        ex._state = state
        return ex

    def reset(self) -> None:
        """Forget everything: the next sample is the start of a new recording.

        The resampler is cleared too: its filter holds the tail of the last recording, which would
        otherwise leak into the first steps of the next one (and change how many steps it gives).
        """
        c = self.config
        if self._resampler is not None:
            self._resampler.clear()
        self._state = StreamState.start(c)
        self.last_frames = np.empty((0, c.n_frame_features), np.float32)
        """frame features of the steps completed by the last push"""
        self._row: BatchStreamingExtractor | None = None
        """a one-row batch extractor that follows this stream while pushes complete a few steps each"""

    @property
    def state(self) -> StreamState:
        """The stream as it stands (samples still inside the resampler not included)."""
        return self._state

    @property
    def steps(self) -> int:
        """Whole steps seen so far."""
        return self._state.steps

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        state["_row"] = None  # a cache of this state (rebuilt at the next short push): copies stay small
        return state

    def push(self, samples: np.ndarray) -> np.ndarray:
        """Feed audio; return the states of the steps it completed.

        Parameters
        ----------
        samples : np.ndarray [shape=(n,)]
            Finite mono audio at ``input_rate``, any length (0 included).

        Returns
        -------
        np.ndarray [shape=(k, 209)], float32
            One row per step completed by this push that has 1 s of history (often 0 or 1 rows).
        """
        x = np.asarray(samples)
        if x.ndim != 1:
            raise ParameterError(f"samples must be 1-D mono, found shape {x.shape}")
        x = x.astype(np.float32, copy=False)
        check_finite(x, sample_rate=self.input_rate, where="stream")
        if self._resampler is not None:
            x = self._resampler.resample_chunk(x)
        return self._consume(x)

    def _consume(self, x: np.ndarray) -> np.ndarray:
        c = self.config
        was = self._state
        buf = np.concatenate([was.buffer, x]) if x.size else was.buffer
        n = (buf.shape[0] - c.context) // c.hop_length
        if n == 0:
            self._state = StreamState(buffer=buf, history=was.history, carry=was.carry, steps=was.steps)
            self.last_frames = was.history[:0]
            return np.empty((0, c.n_state_features), np.float32)
        if n <= _STEPWISE:
            return self._few_steps(buf, n)
        self._row = None  # its sorted windows no longer follow this stream
        used = c.context + n * c.hop_length
        frames, carry = frame_features(y=buf[:used], config=c, carry=was.carry)
        self.last_frames = frames
        window = c.window_frames
        history = np.concatenate([was.history, frames]) if was.history.size else frames
        states = window_functionals(frames=history, window=window)
        self._state = StreamState(
            buffer=buf[n * c.hop_length :].copy(),
            history=history[-(window - 1) :].copy(),
            carry=carry,
            steps=was.steps + n,
        )
        return states

    def _few_steps(self, buf: np.ndarray, n: int) -> np.ndarray:
        """A push that completes a few steps (one, the live case): step by step through one row of the
        fused batch step, the same bits.

        The row keeps its last window sorted across steps (one swap per feature instead of a sort);
        this extractor's own state is brought up to date from it after the push.
        """
        c = self.config
        row = self._row
        if row is None:  # start the row from this stream's state
            was = self._state
            row = BatchStreamingExtractor.from_states(
                [StreamState(buffer=buf[: c.context], history=was.history, carry=was.carry, steps=was.steps)], c
            )
            self._row = row
        states, frames = [], []
        for k in range(n):
            at = c.context + k * c.hop_length
            state, ready = row.push(buf[None, at : at + c.hop_length])
            frames.append(row.last_frames)
            if ready[0]:
                states.append(state)
        now = row.state(0)
        self._state = StreamState(
            buffer=buf[n * c.hop_length :].copy(), history=now.history, carry=now.carry, steps=now.steps
        )
        self.last_frames = frames[0] if n == 1 else np.concatenate(frames)
        if not states:
            return np.empty((0, c.n_state_features), np.float32)
        return states[0] if len(states) == 1 else np.concatenate(states)
