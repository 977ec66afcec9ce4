"""Many streams in lock step: the streaming extractor's numbers for R rows at once, one 25 ms step per push.

The simulator's ground truth listens to thousands of rollouts at a time, each its own user
microphone. Pushing each through its own :class:`StreamingExtractor` costs a Python round trip per
row per step. Here the rows' buffers are laid end to end, so that the same compiled kernels and
FFTs of :mod:`backchannel.features._frames` see row r's frame as frame r of one block (a stride of
``context + hop`` samples puts each frame's end at its row's end); only the running peak of the
voicing rule, which each stream keeps for itself, is stepped row by row. The numbers are those of
the rows' own streaming extractors (a test compares them bit for bit).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np
import scipy.fft

from backchannel.config import FeatureConfig
from backchannel.errors import ParameterError
from backchannel.features._compiled import (
    centred_frames,
    cepstrum,
    decimate,
    intensity_db,
    pick_pitch,
    power_spectrum,
    windowed_frames,
)
from backchannel.features._filters import kernels
from backchannel.features._functionals import step_sorted
from backchannel.features._streaming import StreamingExtractor

__all__ = ["BatchStreamingExtractor"]

_STATE = (
    "_buffer",
    "_peak",
    "_previous",
    "_has_previous",
    "_history",
    "_frames_seen",
    "_sorted",
    "_sorted_valid",
    "_leaving",
)
"""the per-row arrays that carry a stream from one step to the next"""


@numba.njit(cache=True, nogil=True)
def _pitch_rows(
    ac: np.ndarray,
    window_ac: np.ndarray,
    lag_lo: int,
    lag_hi: int,
    rate: float,
    f0_min: float,
    f0_max: float,
    octave_cost: float,
    voicing: float,
    silence: float,
    local_peak: np.ndarray,
    running: np.ndarray,
    f0: np.ndarray,
    confidence: np.ndarray,
) -> None:  # pragma: no cover - compiled
    for r in range(ac.shape[0]):
        running[r] = pick_pitch(
            ac[r : r + 1],
            window_ac,
            lag_lo,
            lag_hi,
            rate,
            f0_min,
            f0_max,
            octave_cost,
            voicing,
            silence,
            local_peak[r : r + 1],
            running[r],
            f0[r : r + 1],
            confidence[r : r + 1],
        )


class BatchStreamingExtractor:
    """R audio streams at ``config.sample_rate``, each pushed one step (``hop_length`` samples) at a time.

    ``push(samples (R, hop))`` returns the (R, 209) states of the step and a mask of the rows that
    have 1 s of history (the others' rows are 0). Start fresh (``rows``) or from the state of
    streaming extractors (:meth:`from_extractors`), which must hold no partial step.
    """

    def __init__(self, config: FeatureConfig | None = None, rows: int = 0) -> None:
        self.config = c = config or FeatureConfig()
        self.rows = rows
        self._buffer = np.zeros((rows, c.context), np.float32)
        self._peak = np.zeros(rows, np.float64)
        self._previous = np.zeros((rows, 3), np.float32)
        self._has_previous = np.zeros(rows, bool)
        self._history = np.zeros((rows, c.window_frames - 1, c.n_frame_features), np.float32)
        self._frames_seen = np.zeros(rows, np.int64)
        # each row's last window, sorted per feature, and the frame that leaves it at the next step:
        # the next window's functionals then cost one swap per feature instead of a sort
        self._sorted = np.zeros((rows, c.n_frame_features, c.window_frames), np.float64)
        self._sorted_valid = np.zeros(rows, bool)
        self._leaving = np.zeros((rows, c.n_frame_features), np.float32)
        self.last_frames = np.zeros((0, c.n_frame_features), np.float32)
        """the frame features (R, 19) of the rows stepped by the last push"""

    @classmethod
    def from_extractors(cls, extractors: Sequence[StreamingExtractor]) -> BatchStreamingExtractor:
        """The rows continue these extractors' streams (each exactly at a step boundary, no resampler)."""
        if not extractors:
            raise ParameterError("from_extractors needs at least one extractor")
        c = extractors[0].config
        out = cls(c, len(extractors))
        w = c.window_frames - 1
        for r, ex in enumerate(extractors):
            if ex.config != c or ex._resampler is not None or ex._buffer.shape[0] != c.context:
                raise ParameterError(
                    "from_extractors: every extractor needs the same config, no resampler and no partial step"
                )
            out._buffer[r] = ex._buffer
            out._peak[r] = ex._carry.running_peak
            if ex._carry.previous is not None:
                out._previous[r] = ex._carry.previous
                out._has_previous[r] = True
            h = ex._history[-w:]
            if len(h):
                out._history[r, w - len(h) :] = h
            out._frames_seen[r] = ex.steps
        return out

    def to_extractor(self, row: int) -> StreamingExtractor:
        """A streaming extractor that continues row ``row``'s stream exactly (inverse of :meth:`from_extractors`)."""
        from backchannel.features._frames import FrameCarry

        ex = StreamingExtractor(self.config)
        ex._buffer = self._buffer[row].copy()
        previous = tuple(float(v) for v in self._previous[row]) if self._has_previous[row] else None
        ex._carry = FrameCarry(running_peak=float(self._peak[row]), previous=previous)  # type: ignore[arg-type]
        seen = int(min(self._frames_seen[row], self.config.window_frames - 1))
        ex._history = self._history[row, self._history.shape[1] - seen :].copy()
        ex.steps = int(self._frames_seen[row])
        return ex

    def ensure(self, rows: int) -> None:
        """Grow to at least ``rows`` rows; the new ones start fresh streams."""
        if rows <= self.rows:
            return
        fresh = BatchStreamingExtractor(self.config, rows - self.rows)
        for name in _STATE:
            setattr(self, name, np.concatenate([getattr(self, name), getattr(fresh, name)]))
        self.rows = rows

    def fork(self, parents: np.ndarray) -> None:
        """Append one row per entry of ``parents``: a copy of that row's stream, to go on from here
        (the truth's rollouts share a stream until their actions differ)."""
        parents = np.asarray(parents, np.int64)
        for name in _STATE:
            value = getattr(self, name)
            setattr(self, name, np.concatenate([value, value[parents]]))
        self.rows += len(parents)

    def clear(self, row: int) -> None:
        """Row ``row`` starts a fresh stream (a new session reusing the row of one that ended)."""
        fresh = BatchStreamingExtractor(self.config, 1)
        for name in _STATE:
            getattr(self, name)[row] = getattr(fresh, name)[0]

    def push_rows(self, rows: np.ndarray, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of the given rows only (distinct indices), the others untouched: as :meth:`push`.

        The live server steps whichever sessions have a whole step of audio at that moment, so the
        set of rows changes from one call to the next. Only these rows' state is read and written
        (each row's sorted windows are updated where they lie).
        """
        rows = np.asarray(rows, np.int64)
        if len(rows) == self.rows and np.array_equal(rows, np.arange(self.rows)):
            return self._step(None, samples)
        return self._step(rows, samples)

    def push(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of every row: ``samples`` (R, hop_length) float32 -> (states (R, 209), ready (R,))."""
        return self._step(None, samples)

    def _step(self, index: np.ndarray | None, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        k = kernels(c)
        n = self.rows if index is None else len(index)
        x = np.asarray(samples, np.float32)
        if x.shape != (n, c.hop_length):
            raise ParameterError(f"samples must be (rows, hop) = ({n}, {c.hop_length}), found {x.shape}")

        def take(a: np.ndarray) -> np.ndarray:
            return a if index is None else a[index]

        y = np.ascontiguousarray(np.concatenate([take(self._buffer), x], axis=1))
        stride = y.shape[1]  # context + hop: row r's frame ends where row r ends
        flat = y.reshape(-1)
        # MFCC and intensity, as frames of one block
        windowed = np.empty((n, c.n_fft), np.float32)
        dc = np.empty(n, np.float64)
        windowed_frames(flat, stride, stride, k.mfcc_window, k.window_sq, windowed, dc)
        spectrum = scipy.fft.rfft(windowed, axis=1)
        coefficients = np.empty((n, c.n_mfcc), np.float32)
        energy = np.empty(n, np.float64)
        cepstrum(spectrum, k.bin_filter, k.bin_weights, k.dct, k.parseval, c.log_floor, coefficients, energy)
        intensity = np.empty(n, np.float32)
        intensity_db(energy, dc, k.window_sq_sum, c.log_floor, c.intensity_reference, intensity)
        # pitch: decimated end to end (each frame's filter reaches only into its own row), running peak per row
        d = c.pitch_decimation
        first_end = stride // d
        if d > 1:
            z = np.zeros(flat.shape[0] // d, np.float32)
            decimate(flat, k.decimator, d, first_end - c.pitch_window, z)
        else:
            z = flat
        pitch_windows = np.empty((n, k.pitch_nfft), np.float32)
        local_peak = np.empty(n, np.float64)
        centred_frames(z, first_end, stride // d, k.pitch_window, k.peak_half_width, pitch_windows, local_peak)
        spectrum = scipy.fft.rfft(pitch_windows, axis=1)
        power = np.empty(spectrum.shape, np.float32)
        power_spectrum(spectrum, power)
        ac = scipy.fft.irfft(power, n=k.pitch_nfft, axis=1)
        f0 = np.empty(n, np.float32)
        confidence = np.empty(n, np.float32)
        peak = self._peak if index is None else self._peak[index]  # stepped in place, row by row
        _pitch_rows(
            ac,
            k.window_ac,
            k.lag_lo,
            k.lag_hi,
            c.pitch_rate,
            c.f0_min,
            c.f0_max,
            c.octave_cost,
            c.voicing_threshold,
            c.silence_threshold,
            local_peak,
            peak,
            f0,
            confidence,
        )
        m = c.n_mfcc
        frames = np.empty((n, m + 6), np.float32)
        frames[:, :m] = coefficients
        frames[:, m] = intensity
        frames[:, m + 1] = f0
        frames[:, m + 2] = confidence
        prosody = frames[:, m : m + 3]
        frames[:, m + 3 :] = np.where(
            take(self._has_previous)[:, None], prosody - take(self._previous), np.float32(0.0)
        )
        self.last_frames = frames
        # the functionals of the last second, for the rows that have one
        window = np.concatenate([take(self._history), frames[:, None, :]], axis=1)
        seen = take(self._frames_seen) + 1
        ready = seen >= c.window_frames
        states = np.zeros((n, c.n_state_features), np.float32)
        if ready.any():
            local = np.flatnonzero(ready)
            out = np.empty((len(local), c.n_state_features), np.float32)
            where = local if index is None else index[local]
            if len(local) == n:
                step_sorted(self._sorted, self._sorted_valid, where, window, take(self._leaving), out)
            else:
                leaving = take(self._leaving)[local]
                step_sorted(self._sorted, self._sorted_valid, where, np.ascontiguousarray(window[local]), leaving, out)
            states[local] = out
        if index is None:
            self._buffer = y[:, c.hop_length :].copy()
            self._previous = prosody.copy()
            self._has_previous[:] = True
            self._leaving = window[:, 0].copy()
            self._history = window[:, 1:].copy()
            self._frames_seen = seen
        else:
            self._buffer[index] = y[:, c.hop_length :]
            self._peak[index] = peak
            self._previous[index] = prosody
            self._has_previous[index] = True
            self._leaving[index] = window[:, 0]
            self._history[index] = window[:, 1:]
            self._frames_seen[index] = seen
        return states, ready
