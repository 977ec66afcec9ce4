"""Compiled loops of the frame features (numba): the per-frame work that numpy would do in many passes.

Each function fills preallocated outputs row by row, so a block of one frame (streaming) and a
block of a million frames (batch) run the same instructions per row. The FFTs stay in scipy.
"""

from __future__ import annotations

import numba
import numpy as np

# Reassociation lets LLVM vectorise the sums; the result is still a fixed function of each row.
_FAST = {"reassoc", "contract"}

__all__ = ["cepstrum", "centred_frames", "decimate", "intensity_db", "pick_pitch", "power_spectrum", "windowed_frames"]


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def windowed_frames(
    y: np.ndarray,
    first_end: int,
    hop: int,
    window: np.ndarray,
    window_sq: np.ndarray,
    out: np.ndarray,
    weighted_sum: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Row i of ``out`` = y[e - L : e] * window, e = first_end + i * hop, zero-padded to the row width.

    Also gives per row ``sum(window^2 * y)``, with which a frame's DC is taken out of its energy.
    """
    n = out.shape[0]
    length = window.shape[0]
    for i in range(n):
        frame = y[first_end + i * hop - length : first_end + i * hop]
        row = out[i]
        acc = 0.0
        for j in range(length):
            acc += window_sq[j] * frame[j]
            row[j] = frame[j] * window[j]
        row[length:] = 0.0
        weighted_sum[i] = acc


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def centred_frames(
    y: np.ndarray,
    first_end: int,
    hop: int,
    window: np.ndarray,
    peak_half_width: int,
    out: np.ndarray,
    local_peak: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Row i of ``out`` = (y[e - L : e] - its mean) * window, zero-padded; and the peak |y - mean|
    within ``peak_half_width`` samples of the window's centre (Praat looks half a longest period
    to either side, so a window that only brushes a loud onset does not count as loud)."""
    n = out.shape[0]
    length = window.shape[0]
    lo = max(0, length // 2 - peak_half_width)
    hi = min(length, length // 2 + peak_half_width + 1)
    for i in range(n):
        frame = y[first_end + i * hop - length : first_end + i * hop]
        row = out[i]
        total = 0.0
        for j in range(length):
            total += frame[j]
        mean = np.float32(total / length)
        peak = np.float32(0.0)
        for j in range(length):
            row[j] = (frame[j] - mean) * window[j]
        for j in range(lo, hi):
            peak = max(peak, abs(frame[j] - mean))
        row[length:] = 0.0
        local_peak[i] = peak


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def decimate(y: np.ndarray, taps: np.ndarray, factor: int, first: int, out: np.ndarray) -> None:
    """Causal FIR, then every ``factor``-th sample: ``out[m] = sum_j taps[j] * y[factor * (m + 1) - 1 - j]``.

    Computed in polyphase form: with ``j = factor * q + p`` the sum runs over the contiguous phases
    ``y[r::factor]``, so each tap is one vectorised pass over a cache-sized block of outputs, and
    zero taps (every other one of a half-band filter) are skipped. Every output adds its taps in the
    same order whatever the block, so streaming and batch agree bit for bit. Entries before
    ``first`` (whose filter would reach before the block) are left untouched.
    """  # pragma: no cover - compiled
    n_taps = taps.shape[0]
    n_out = out.shape[0]
    phases = np.empty((factor, n_out), np.float32)
    for r in range(factor):
        phases[r] = y[r : r + factor * n_out : factor]
    block = 1024
    for start in range(first, n_out, block):
        stop = min(start + block, n_out)
        target = out[start:stop]
        target[:] = 0.0
        for p in range(factor):
            phase = phases[factor - 1 - p]
            for q in range((n_taps - p + factor - 1) // factor):
                h = taps[factor * q + p]
                if h == 0.0:
                    continue
                source = phase[start - q : stop - q]  # slices, so the inner loop vectorises
                for k in range(stop - start):
                    target[k] += h * source[k]


@numba.njit(cache=True, nogil=True)
def cepstrum(
    spectrum: np.ndarray,
    bin_filter: np.ndarray,
    bin_weights: np.ndarray,
    dct: np.ndarray,
    parseval: np.ndarray,
    log_floor: float,
    mfcc_out: np.ndarray,
    energy_out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per row of a complex spectrum: mel power, 10 log10, DCT (the MFCCs); and Parseval's energy.

    Adjacent mel triangles overlap by half, so every FFT bin feeds at most two filters: bin ``b``
    adds ``bin_weights[b, 0]`` of its power to filter ``bin_filter[b]`` and ``bin_weights[b, 1]``
    to the next (``bin_filter[b] == -1``: none). One pass over the bins replaces a matrix product,
    and, unlike BLAS, sums every row in the same order whatever the number of rows, so a streamed
    frame equals the same frame in a batch bit for bit.
    """
    n, n_bins = spectrum.shape
    n_mels, n_out = dct.shape
    mel = np.empty(n_mels + 1, np.float32)  # one spare slot for the last filter's missing neighbour
    for i in range(n):
        mel[:] = 0.0
        total = 0.0
        for b in range(n_bins):
            z = spectrum[i, b]
            p = z.real * z.real + z.imag * z.imag
            total += p * parseval[b]
            m = bin_filter[b]
            if m >= 0:
                mel[m] += p * bin_weights[b, 0]
                mel[m + 1] += p * bin_weights[b, 1]
        for m in range(n_mels):
            mel[m] = np.float32(10.0) * np.log10(max(mel[m], np.float32(log_floor)))
        for c in range(n_out):
            acc = np.float32(0.0)
            for m in range(n_mels):
                acc += mel[m] * dct[m, c]
            mfcc_out[i, c] = acc
        energy_out[i] = total


@numba.njit(cache=True, nogil=True)
def intensity_db(
    energy: np.ndarray, weighted_sum: np.ndarray, window_sq_sum: float, floor: float, reference: float, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """dB of ``(energy - weighted_sum^2 / sum(w^2)) / sum(w^2)``: a frame's windowed power, DC removed."""
    ref2 = reference * reference
    for i in range(out.shape[0]):
        mean_square = (energy[i] - weighted_sum[i] * weighted_sum[i] / window_sq_sum) / window_sq_sum
        out[i] = 10.0 * np.log10(max(mean_square, floor) / ref2)


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def power_spectrum(spectrum: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out = |spectrum|^2`` for a complex64 (n, bins) array, without temporaries."""
    n, bins = spectrum.shape
    for i in range(n):
        for j in range(bins):
            z = spectrum[i, j]
            out[i, j] = z.real * z.real + z.imag * z.imag


@numba.njit(cache=True, nogil=True)
def pick_pitch(
    ac: np.ndarray,
    window_ac: np.ndarray,
    lag_lo: int,
    lag_hi: int,
    sample_rate: float,
    f0_min: float,
    f0_max: float,
    octave_cost: float,
    voicing_threshold: float,
    silence_threshold: float,
    local_peak: np.ndarray,
    running_peak: float,
    f0: np.ndarray,
    confidence: np.ndarray,
) -> float:  # pragma: no cover - compiled
    """Choose each frame's F0 candidate from its autocorrelation and decide voicing.

    Returns the running peak after the last frame. See ``_frames.pitch`` for the method.
    """
    n = ac.shape[0]
    log2_fmin = np.log2(f0_min)
    r = np.empty(lag_hi + 2, np.float64)
    inverse_window_ac = 1.0 / window_ac.astype(np.float64)
    for i in range(n):
        energy = ac[i, 0]
        if energy > 0.0:
            inverse_energy = 1.0 / energy
            for lag in range(lag_lo - 1, lag_hi + 2):
                r[lag] = ac[i, lag] * inverse_energy * inverse_window_ac[lag]
        else:
            for lag in range(lag_lo - 1, lag_hi + 2):
                r[lag] = 0.0
        best_score = -np.inf
        best_freq = 0.0
        best_height = 0.0
        max_r = 0.0
        for lag in range(lag_lo, lag_hi + 1):
            a = r[lag - 1]
            b = r[lag]
            c = r[lag + 1]
            if b > max_r:
                max_r = b
            if b > a and b >= c and b > 0.0:
                delta = 0.5 * (a - c) / (a - 2.0 * b + c)  # < 0 denominator at a strict maximum
                height = b - 0.25 * (a - c) * delta
                freq = sample_rate / (lag + delta)
                if freq >= f0_min and freq <= f0_max:
                    score = height + octave_cost * (np.log2(freq) - log2_fmin)
                    if score > best_score:
                        best_score = score
                        best_freq = freq
                        best_height = height
        peak = local_peak[i]
        if peak > running_peak:
            running_peak = peak
        if silence_threshold > 0.0:
            loudness = peak / running_peak if running_peak > 0.0 else 0.0
            unvoiced = voicing_threshold + max(0.0, 2.0 - loudness / (silence_threshold / (1.0 + voicing_threshold)))
        else:
            unvoiced = voicing_threshold
        strength = best_height if best_score > -np.inf else max_r
        confidence[i] = min(1.0, max(0.0, strength))
        f0[i] = best_freq if best_score > unvoiced else 0.0
    return running_peak
