"""Constant matrices of the feature pipeline: windows, mel filterbank, DCT, pitch normaliser.

Built once per :class:`~backchannel.config.FeatureConfig` (cached), shared by the batch and the
streaming extractor so that both multiply by exactly the same numbers.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
import scipy.special

from backchannel.config import FeatureConfig

__all__ = ["Kernels", "hz_to_mel", "kaiser_lowpass", "kernels", "mel_filterbank", "mel_to_hz"]

# Slaney's mel scale: linear (200/3 Hz a mel) below 1 kHz, logarithmic (a step of ln 6.4 / 27) above
_F_SP = 200.0 / 3
_MIN_LOG_HZ = 1000.0
_MIN_LOG_MEL = _MIN_LOG_HZ / _F_SP
_LOG_STEP = math.log(6.4) / 27.0


def hz_to_mel(frequencies: np.ndarray, *, scale: str = "slaney") -> np.ndarray:
    """Convert Hz to mels.

    Parameters
    ----------
    frequencies : np.ndarray [shape=(...)]
        Frequencies in Hz, >= 0.
    scale : {"slaney", "htk"}
        Slaney's scale (linear below 1 kHz, logarithmic above; librosa's default) or HTK's
        ``2595 log10(1 + f / 700)``.

    Returns
    -------
    np.ndarray [shape=(...)]
        Mels, float64.

    Examples
    --------
    >>> round(float(hz_to_mel(np.array(1000.0))), 9)
    15.0
    """
    f = np.asarray(frequencies, dtype=np.float64)
    if scale == "htk":
        return 2595.0 * np.log10(1.0 + f / 700.0)
    logs = _MIN_LOG_MEL + np.log(np.maximum(f, _MIN_LOG_HZ) / _MIN_LOG_HZ) / _LOG_STEP
    return np.where(f >= _MIN_LOG_HZ, logs, f / _F_SP)


def mel_to_hz(mels: np.ndarray, *, scale: str = "slaney") -> np.ndarray:
    """Convert mels to Hz, the inverse of :func:`hz_to_mel`.

    Examples
    --------
    >>> round(float(mel_to_hz(np.array(15.0))), 9)
    1000.0
    """
    m = np.asarray(mels, dtype=np.float64)
    if scale == "htk":
        return 700.0 * (10.0 ** (m / 2595.0) - 1.0)
    return np.where(m >= _MIN_LOG_MEL, _MIN_LOG_HZ * np.exp(_LOG_STEP * (m - _MIN_LOG_MEL)), _F_SP * m)


def mel_filterbank(
    *,
    sample_rate: int,
    n_fft: int,
    n_mels: int = 40,
    fmin: float = 0.0,
    fmax: float | None = None,
    scale: str = "slaney",
    norm: str = "slaney",
) -> np.ndarray:
    """Triangular mel filters over the bins of a real FFT.

    Parameters
    ----------
    sample_rate : int > 0
        Hz.
    n_fft : int > 0
        FFT size; the filters cover its ``1 + n_fft // 2`` bins.
    n_mels : int >= 2
        Number of filters.
    fmin, fmax : float
        Hz, the lowest and highest band edges (``fmax`` defaults to ``sample_rate / 2``).
    scale : {"slaney", "htk"}
        Mel scale, see :func:`hz_to_mel`.
    norm : {"slaney", "none"}
        ``"slaney"`` divides each triangle by its width in Hz so that all have equal area.

    Returns
    -------
    np.ndarray [shape=(n_mels, 1 + n_fft // 2)]
        Filter weights, float64.
    """
    fmax = sample_rate / 2 if fmax is None else fmax
    fft_freqs = np.linspace(0.0, sample_rate / 2, 1 + n_fft // 2)
    edges = mel_to_hz(
        np.linspace(hz_to_mel(np.array(fmin), scale=scale), hz_to_mel(np.array(fmax), scale=scale), n_mels + 2),
        scale=scale,
    )
    widths = np.diff(edges)
    ramps = edges[:, None] - fft_freqs[None, :]
    lower = -ramps[:-2] / widths[:-1, None]
    upper = ramps[2:] / widths[1:, None]
    weights = np.maximum(0.0, np.minimum(lower, upper))
    if norm == "slaney":
        weights *= (2.0 / (edges[2 : n_mels + 2] - edges[:n_mels]))[:, None]
    return weights


def kaiser_lowpass(taps: int, cutoff: float, sample_rate: float, beta: float = 6.0) -> np.ndarray:
    """A windowed-sinc low-pass FIR of ``taps`` taps cut at ``cutoff`` Hz, unit gain at 0 Hz.

    ``scipy.signal.firwin(taps, cutoff, window=("kaiser", beta), fs=sample_rate)`` computed the same
    way, to the same bits (a test compares them): importing scipy.signal costs every process that
    extracts features about 0.6 s (a pool's or a Ray node's worker among them), for one small filter.
    The window is scipy's, by ``scipy.special.i0``: ``np.kaiser``'s ``np.i0`` differs from it in the last
    bit on CPUs where numpy's ``exp`` takes another vector path (AVX-512).
    """
    alpha = (taps - 1) / 2.0
    m = np.arange(taps) - alpha
    band = cutoff / (sample_rate / 2)
    h: np.ndarray = band * np.sinc(band * m)
    h *= scipy.special.i0(beta * np.sqrt(1 - (m / alpha) ** 2.0)) / scipy.special.i0(beta)
    h /= np.sum(h)
    return h


def _dct_matrix(n_in: int, n_out: int) -> np.ndarray:
    """Orthonormal DCT-II as a (n_in, n_out) matrix: ``x @ M == scipy.fft.dct(x, norm="ortho")[:n_out]``."""
    matrix: np.ndarray = scipy.fft.dct(np.eye(n_in), type=2, norm="ortho", axis=1)[:, :n_out]
    return matrix


def _bin_to_filters(basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each FFT bin, the first mel filter it feeds and its weights in that filter and the next.

    Adjacent triangles share edges, so a bin lies in at most two filters, and they are neighbours.
    """
    n_mels, n_bins = basis.shape
    first = np.full(n_bins, -1, np.int64)
    weights = np.zeros((n_bins, 2))
    for b in range(n_bins):
        filters = np.flatnonzero(basis[:, b])
        if filters.size == 0:
            continue
        if filters.size > 2 or (filters.size == 2 and filters[1] != filters[0] + 1):
            raise AssertionError(f"bin {b} feeds mel filters {filters.tolist()}; expected at most two neighbours")
        first[b] = filters[0]
        weights[b, 0] = basis[filters[0], b]
        if filters.size == 2:
            weights[b, 1] = basis[filters[1], b]
    return first, weights


@dataclass(frozen=True)
class Kernels:
    """Precomputed constants for one :class:`FeatureConfig` (float32 unless noted)."""

    mfcc_window: np.ndarray  # (frame_length,) periodic Hamming
    bin_filter: np.ndarray  # (1 + n_fft // 2,) int64, first mel filter a bin feeds (-1: none)
    bin_weights: np.ndarray  # (1 + n_fft // 2, 2) its weights in that filter and the next
    dct: np.ndarray  # (n_mels, n_mfcc) orthonormal DCT-II
    parseval: np.ndarray  # (1 + n_fft // 2,) bin weights: power @ parseval == sum((x * w) ** 2)
    window_sq: np.ndarray  # (frame_length,) w ** 2, for removing the DC of a frame
    window_sq_sum: float  # sum(w ** 2)
    decimator: np.ndarray  # (decimator_taps - 1,) causal low-pass FIR applied before decimating for pitch
    pitch_window: np.ndarray  # (pitch_window,) Hann, no zero end points
    peak_half_width: int  # samples either side of the pitch window's centre where its peak is read
    pitch_nfft: int  # FFT size with room for every lag, no circular wrap
    lag_lo: int  # smallest lag searched (f0_max)
    lag_hi: int  # largest lag searched (f0_min)
    window_ac: np.ndarray  # (lag_hi + 2,) the pitch window's normalised autocorrelation


@functools.lru_cache(maxsize=16)
def kernels(config: FeatureConfig) -> Kernels:
    """The constants of ``config``'s pipeline, computed once and cached."""
    n = config.frame_length
    hamming = 0.54 - 0.46 * np.cos(2 * np.pi * np.arange(n) / n)  # periodic, as scipy's fftbins=True
    basis = mel_filterbank(
        sample_rate=config.sample_rate,
        n_fft=config.n_fft,
        n_mels=config.n_mels,
        fmin=config.mel_fmin,
        fmax=config.mel_fmax,
        scale=config.mel_scale,
        norm=config.mel_norm,
    )
    n_bins = 1 + config.n_fft // 2
    bin_filter, bin_weights = _bin_to_filters(basis)
    parseval = np.full(n_bins, 2.0)
    parseval[0] = 1.0
    if config.n_fft % 2 == 0:
        parseval[-1] = 1.0
    parseval /= config.n_fft

    wp = config.pitch_window
    hann = 0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(wp) + 0.5) / wp)
    lag_lo = max(2, int(math.floor(config.pitch_rate / config.f0_max)))
    lag_hi = int(math.ceil(config.pitch_rate / config.f0_min))
    if config.pitch_decimation > 1:
        # A windowed sinc cut at the new Nyquist; for a factor of 2 it is a half-band filter, whose
        # every other tap is zero (set exactly, so the kernel skips it). F0 and its first
        # harmonics pass untouched.
        decimator = kaiser_lowpass(config.decimator_taps - 1, config.pitch_rate / 2, config.sample_rate)
        decimator[np.abs(decimator) < 1e-9 * np.abs(decimator).max()] = 0.0
    else:
        decimator = np.ones(1)
    nfft = scipy.fft.next_fast_len(wp + lag_hi + 2, real=True)
    spectrum = np.abs(np.fft.rfft(hann, nfft)) ** 2
    window_ac = np.fft.irfft(spectrum, nfft)[: lag_hi + 2]
    window_ac = window_ac / window_ac[0]

    f32 = np.float32
    return Kernels(
        mfcc_window=hamming.astype(f32),
        bin_filter=bin_filter,
        bin_weights=bin_weights.astype(f32),
        dct=_dct_matrix(config.n_mels, config.n_mfcc).astype(f32),
        parseval=parseval.astype(f32),
        window_sq=(hamming**2).astype(f32),
        window_sq_sum=float(np.sum(hamming**2)),
        decimator=decimator.astype(f32),
        pitch_window=hann.astype(f32),
        peak_half_width=int(round(0.5 * config.pitch_rate / config.f0_min)),
        pitch_nfft=nfft,
        lag_lo=lag_lo,
        lag_hi=lag_hi,
        window_ac=window_ac.astype(f32),
    )
