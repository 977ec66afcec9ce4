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
from backchannel.features._fft import irfft_rows, rfft_rows
from backchannel.features._filters import kernels
from backchannel.features._frames import FrameCarry, StreamState
from backchannel.features._functionals import step_sorted_row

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
def _front(
    buffer: np.ndarray,  # (R, context) float32: each row's last samples; row rows[i] moves on by one hop
    rows: np.ndarray,  # (n,) int64: the rows stepped
    x: np.ndarray,  # (n, hop) float32: their new samples
    y: np.ndarray,  # (n, context + hop) float32 scratch: each row's frame, laid end to end
    mfcc_window: np.ndarray,
    window_sq: np.ndarray,
    windowed: np.ndarray,  # (n, n_fft) out
    dc: np.ndarray,  # (n,) out
    decimator: np.ndarray,
    factor: int,
    first_end: int,  # stride // factor: where row 0's decimated frame ends
    z: np.ndarray,  # (n * stride // factor,) scratch: the decimated block
    pitch_window: np.ndarray,
    peak_half_width: int,
    pitch_windows: np.ndarray,  # (n, pitch_nfft) out
    local_peak: np.ndarray,  # (n,) out
) -> None:  # pragma: no cover - compiled
    """The step's frames as one block (row i's frame ends where row i ends), windowed for the FFTs.

    The same kernels as the batch extractor's, in the same order: the MFCC window, the decimation of
    the whole block (each frame's filter reaches only into its own row) and the pitch window.
    """
    n, stride = y.shape
    context = buffer.shape[1]
    for i in range(n):
        r = rows[i]
        y[i, :context] = buffer[r]
        y[i, context:] = x[i]
        buffer[r] = y[i, stride - context :]
    flat = y.reshape(-1)
    windowed_frames(flat, stride, stride, mfcc_window, window_sq, windowed, dc)
    if factor > 1:
        z[:] = 0.0
        decimate(flat, decimator, factor, first_end - pitch_window.shape[0], z)
        centred_frames(z, first_end, stride // factor, pitch_window, peak_half_width, pitch_windows, local_peak)
    else:
        centred_frames(flat, stride, stride, pitch_window, peak_half_width, pitch_windows, local_peak)


@numba.njit(cache=True, nogil=True)
def _middle(
    spectrum: np.ndarray,
    bin_filter: np.ndarray,
    bin_weights: np.ndarray,
    dct: np.ndarray,
    parseval: np.ndarray,
    log_floor: float,
    coefficients: np.ndarray,  # (n, n_mfcc) out
    energy: np.ndarray,  # (n,) scratch
    dc: np.ndarray,
    window_sq_sum: float,
    reference: float,
    intensity: np.ndarray,  # (n,) out
    pitch_spectrum: np.ndarray,
    power: np.ndarray,  # (n, bins) float32 scratch
    power_complex: np.ndarray,  # (n, bins) complex64 out: the power as the inverse FFT takes it
) -> None:  # pragma: no cover - compiled
    """MFCCs and intensity from the frame's spectrum; the pitch window's power spectrum."""
    cepstrum(spectrum, bin_filter, bin_weights, dct, parseval, log_floor, coefficients, energy)
    intensity_db(energy, dc, window_sq_sum, log_floor, reference, intensity)
    power_spectrum(pitch_spectrum, power)
    n, bins = power.shape
    for i in range(n):
        for j in range(bins):
            power_complex[i, j] = power[i, j]  # as scipy.fft.irfft makes a real input complex (x + 0j)


@numba.njit(cache=True, nogil=True)
def _back(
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
    f0: np.ndarray,  # (n,) scratch
    confidence: np.ndarray,  # (n,) scratch
    coefficients: np.ndarray,
    intensity: np.ndarray,
    rows: np.ndarray,
    peak: np.ndarray,  # (R,) each row's running peak; the rows stepped are updated
    previous: np.ndarray,  # (R, 3) each row's last prosody (intensity, F0, confidence); updated
    has_previous: np.ndarray,  # (R,) bool; set
    history: np.ndarray,  # (R, window - 1, F) each row's last frames, oldest first; moved on by one
    leaving: np.ndarray,  # (R, F) the frame that leaves each row's window at its next step; set
    frames_seen: np.ndarray,  # (R,) int64; incremented
    sorted_windows: np.ndarray,  # (R, F, window) float64: each row's last window, sorted per feature
    sorted_valid: np.ndarray,  # (R,) bool
    frames: np.ndarray,  # (n, F) out: the step's frame features
    states: np.ndarray,  # (n, 11 F) out, zeros where not ready
    ready: np.ndarray,  # (n,) bool out: the row has 1 s of history
) -> None:  # pragma: no cover - compiled
    """Per row: its pitch (its own running peak), its frame, its window's functionals, its state moved on.

    The functionals are :func:`~backchannel.features._functionals.step_sorted_row`'s: the sorted
    window updated by one swap per feature (or sorted afresh where the last one is not at hand).
    """
    n = rows.shape[0]
    m = coefficients.shape[1]
    past = history.shape[1]
    window = past + 1
    for i in range(n):
        r = rows[i]
        peak[r] = pick_pitch(  # by keyword: resolved when compiled, free
            ac=ac[i : i + 1],
            window_ac=window_ac,
            lag_lo=lag_lo,
            lag_hi=lag_hi,
            sample_rate=rate,
            f0_min=f0_min,
            f0_max=f0_max,
            octave_cost=octave_cost,
            voicing_threshold=voicing,
            silence_threshold=silence,
            local_peak=local_peak[i : i + 1],
            running_peak=peak[r],
            f0=f0[i : i + 1],
            confidence=confidence[i : i + 1],
        )
        frame = frames[i]
        frame[:m] = coefficients[i]
        frame[m] = intensity[i]
        frame[m + 1] = f0[i]
        frame[m + 2] = confidence[i]
        for j in range(3):
            frame[m + 3 + j] = frame[m + j] - previous[r, j] if has_previous[r] else np.float32(0.0)
            previous[r, j] = frame[m + j]
        has_previous[r] = True
        frames_seen[r] += 1
        ready[i] = frames_seen[r] >= window
        if ready[i]:
            step_sorted_row(sorted_windows[r], sorted_valid[r], leaving[r], history[r], frame, states[i])
            sorted_valid[r] = True
        leaving[r] = history[r, 0]
        for t in range(past - 1):
            history[r, t] = history[r, t + 1]
        history[r, past - 1] = frame


class _Scratch:
    """The step's intermediate arrays, kept between pushes (grown, never shrunk): no allocation per step.

    :meth:`rows` points the attributes at the first ``n`` rows of each array (C-contiguous views).
    """

    def __init__(self, config: FeatureConfig) -> None:
        c, k = config, kernels(config)
        self._shapes: dict[str, tuple[tuple[int, ...], type]] = {
            "y": ((c.context + c.hop_length,), np.float32),
            "windowed": ((c.n_fft,), np.float32),
            "dc": ((), np.float64),
            "z": (((c.context + c.hop_length) // c.pitch_decimation,), np.float32),
            "pitch_windows": ((k.pitch_nfft,), np.float32),
            "local_peak": ((), np.float64),
            "spectrum": ((c.n_fft // 2 + 1,), np.complex64),
            "pitch_spectrum": ((k.pitch_nfft // 2 + 1,), np.complex64),
            "coefficients": ((c.n_mfcc,), np.float32),
            "energy": ((), np.float64),
            "intensity": ((), np.float32),
            "power": ((k.pitch_nfft // 2 + 1,), np.float32),
            "power_complex": ((k.pitch_nfft // 2 + 1,), np.complex64),
            "ac": ((k.pitch_nfft,), np.float32),
            "f0": ((), np.float32),
            "confidence": ((), np.float32),
        }
        self._full: dict[str, np.ndarray] = {}
        self.capacity = 0
        self.viewed = -1
        self.rows(1)

    def rows(self, n: int) -> _Scratch:
        """This scratch with its attributes viewing the first ``n`` rows (grown to ``n`` where smaller)."""
        if n > self.capacity:
            self._full = {name: np.zeros((n, *shape), dtype) for name, (shape, dtype) in self._shapes.items()}
            self.capacity, self.viewed = n, -1
        if n != self.viewed:
            v = {name: array[:n] for name, array in self._full.items()}
            self.y, self.windowed, self.dc, self.pitch_windows = v["y"], v["windowed"], v["dc"], v["pitch_windows"]
            self.z = v["z"].reshape(-1)  # the decimated block, rows end to end
            self.local_peak, self.spectrum, self.pitch_spectrum = v["local_peak"], v["spectrum"], v["pitch_spectrum"]
            self.coefficients, self.energy, self.intensity = v["coefficients"], v["energy"], v["intensity"]
            self.power, self.power_complex, self.ac = v["power"], v["power_complex"], v["ac"]
            self.f0, self.confidence = v["f0"], v["confidence"]
            self.viewed = n
        return self


class BatchStreamingExtractor:
    """R audio streams at ``config.sample_rate``, each pushed one step (``hop_length`` samples) at a time.

    ``push(samples (R, hop))`` returns the (R, 209) states of the step and a mask of the rows that
    have 1 s of history (the others' rows are 0). Start fresh (``rows``) or from streams' states
    (:meth:`from_states`, a :class:`~backchannel.features.StreamState` each), which must hold no partial step.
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
        self._kernels = kernels(c)
        self._scratch = _Scratch(c)
        self._all_rows = np.arange(rows, dtype=np.int64)

    @classmethod
    def from_states(cls, states: Sequence[StreamState], config: FeatureConfig | None = None) -> BatchStreamingExtractor:
        """The rows continue these streams (each exactly at a step boundary): row r goes on from ``states[r]``."""
        if not states:
            raise ParameterError("from_states needs at least one stream state")
        out = cls(config, len(states))
        for r, s in enumerate(states):
            out.set_state(r, s)
        return out

    def state(self, row: int) -> StreamState:
        """Row ``row``'s stream as it stands (a copy): :meth:`set_state` or a streaming extractor goes on from it."""
        previous = self._previous[row].tolist() if self._has_previous[row] else None
        seen = int(min(self._frames_seen[row], self.config.window_frames - 1))
        return StreamState(
            buffer=self._buffer[row].copy(),
            history=self._history[row, self._history.shape[1] - seen :].copy(),
            carry=FrameCarry(
                running_peak=float(self._peak[row]),
                previous=None if previous is None else (previous[0], previous[1], previous[2]),
            ),
            steps=int(self._frames_seen[row]),
        )

    def set_state(self, row: int, state: StreamState) -> None:
        """Row ``row`` goes on from ``state``, which must hold no partial step (a buffer of ``context`` samples)."""
        c = self.config
        past = c.window_frames - 1
        if state.buffer.shape != (c.context,) or state.history.ndim != 2:
            raise ParameterError(
                f"a stream state for a batch row needs a buffer of context={c.context} samples (no partial step), "
                f"found {state.buffer.shape[0]}"
            )
        if state.history.shape[0] > past or state.history.shape[1] != c.n_frame_features:
            raise ParameterError(
                f"a stream state's history must be at most ({past}, {c.n_frame_features}), found {state.history.shape}"
            )
        self._buffer[row] = state.buffer
        self._peak[row] = state.carry.running_peak
        self._has_previous[row] = state.carry.previous is not None
        self._previous[row] = 0.0 if state.carry.previous is None else state.carry.previous
        self._history[row] = 0.0
        if len(state.history):
            self._history[row, past - len(state.history) :] = state.history
        self._frames_seen[row] = state.steps
        self._sorted_valid[row] = False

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
        rows = np.ascontiguousarray(rows, np.int64)
        if rows.ndim != 1:
            raise ParameterError(f"rows must be 1-D, found shape {rows.shape}")
        if len(rows):  # the compiled step indexes without bounds checks: a bad row must not reach it
            if rows.min() < 0 or rows.max() >= self.rows:
                raise ParameterError(f"rows must lie in [0, {self.rows}), found {rows.min()}..{rows.max()}")
            if np.bincount(rows, minlength=self.rows).max() > 1:
                raise ParameterError("rows must be distinct: a row steps once per push")
        if len(rows) == self.rows and np.array_equal(rows, self._every_row()):
            return self._step(None, samples)
        return self._step(rows, samples)

    def push(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of every row: ``samples`` (R, hop_length) float32 -> (states (R, 209), ready (R,))."""
        return self._step(None, samples)

    def _step(self, index: np.ndarray | None, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        k = self._kernels
        n = self.rows if index is None else len(index)
        x = np.asarray(samples, np.float32)
        if x.shape != (n, c.hop_length):
            raise ParameterError(f"samples must be (rows, hop) = ({n}, {c.hop_length}), found {x.shape}")
        rows = self._every_row() if index is None else index
        s = self._scratch.rows(n)
        d = c.pitch_decimation
        stride = c.context + c.hop_length  # row r's frame ends where row r ends
        _front(
            self._buffer,
            rows,
            x,
            s.y,
            k.mfcc_window,
            k.window_sq,
            s.windowed,
            s.dc,
            k.decimator,
            d,
            stride // d,
            s.z,
            k.pitch_window,
            k.peak_half_width,
            s.pitch_windows,
            s.local_peak,
        )
        rfft_rows(s.windowed, s.spectrum)
        rfft_rows(s.pitch_windows, s.pitch_spectrum)
        _middle(
            s.spectrum,
            k.bin_filter,
            k.bin_weights,
            k.dct,
            k.parseval,
            c.log_floor,
            s.coefficients,
            s.energy,
            s.dc,
            k.window_sq_sum,
            c.intensity_reference,
            s.intensity,
            s.pitch_spectrum,
            s.power,
            s.power_complex,
        )
        irfft_rows(s.power_complex, k.pitch_nfft, s.ac)
        frames = np.empty((n, c.n_frame_features), np.float32)
        states = np.zeros((n, c.n_state_features), np.float32)
        ready = np.empty(n, bool)
        _back(
            s.ac,
            k.window_ac,
            k.lag_lo,
            k.lag_hi,
            c.pitch_rate,
            c.f0_min,
            c.f0_max,
            c.octave_cost,
            c.voicing_threshold,
            c.silence_threshold,
            s.local_peak,
            s.f0,
            s.confidence,
            s.coefficients,
            s.intensity,
            rows,
            self._peak,
            self._previous,
            self._has_previous,
            self._history,
            self._leaving,
            self._frames_seen,
            self._sorted,
            self._sorted_valid,
            frames,
            states,
            ready,
        )
        self.last_frames = frames
        return states, ready

    def _every_row(self) -> np.ndarray:
        if len(self._all_rows) != self.rows:
            self._all_rows = np.arange(self.rows, dtype=np.int64)
        return self._all_rows
