"""Frame features, the pure core: 19 numbers per 25 ms step from 16 kHz mono audio.

The one function that does the work, :func:`frame_features`, takes a block of audio that carries
its own history (``config.context`` samples before the first step) and a small
:class:`FrameCarry` from the previous block. The batch extractor calls it once on the whole
signal; the streaming extractor calls it on each block of completed steps. Both therefore run the
same arithmetic, which is what makes streaming equal batch.
"""

from __future__ import annotations

from dataclasses import dataclass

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

BLOCK_FRAMES = 512
"""Frames computed together by the batch extractor (a cache-sized block; any size gives the same numbers)."""

__all__ = ["FrameCarry", "StreamState", "frame_features", "mfcc", "pitch", "signal_frames"]


@dataclass(frozen=True)
class FrameCarry:
    """What one block of frames hands to the next.

    The running peak replaces Praat's whole-file peak in the voicing rule; the previous prosodic
    values give the first frame of a block its causal differences.
    """

    running_peak: float = 0.0
    """largest absolute (mean-removed) sample seen so far"""
    previous: tuple[float, float, float] | None = None
    """intensity, F0 and confidence of the last frame; None before the first"""


@dataclass(frozen=True)
class StreamState:
    """One audio stream between two pushes: all that its next steps need (at ``config.sample_rate``).

    A :class:`~backchannel.features.StreamingExtractor` holds one; each row of a
    :class:`~backchannel.features.BatchStreamingExtractor` holds the same numbers in its arrays
    (``state(row)``, ``set_state(row, s)``, ``from_states``), so a stream moves from one to the
    other and goes on bit for bit. The samples inside a resampler are not part of it.
    """

    buffer: np.ndarray
    """(config.context + pending,) float32: the last ``context`` samples of the steps done, then the
    samples of a step begun (fewer than ``hop_length``)"""
    history: np.ndarray
    """(min(steps, window_frames - 1), n_frame_features) float32: the last frames, oldest first"""
    carry: FrameCarry = FrameCarry()
    """the running peak and the last frame's prosody"""
    steps: int = 0
    """whole steps seen so far"""

    @classmethod
    def start(cls, config: FeatureConfig) -> StreamState:
        """The state before the first sample of a recording (zeros as its history)."""
        return cls(
            buffer=np.zeros(config.context, np.float32), history=np.empty((0, config.n_frame_features), np.float32)
        )


def _first_end(config: FeatureConfig) -> int:
    """Index one past the last sample of the first frame in a block (its context comes first)."""
    return config.context + config.hop_length


def mfcc(*, y: np.ndarray, n_frames: int, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """MFCCs and intensity (dB) of the frames of a block.

    Parameters
    ----------
    y : np.ndarray [shape=(config.context + n_frames * hop_length,)], float32
        A block as :func:`frame_features` takes it.

    Returns
    -------
    coefficients : np.ndarray [shape=(n_frames, n_mfcc)], float32
    intensity : np.ndarray [shape=(n_frames,)], float32
        ``10 log10(sum((w (x - m))^2) / sum(w^2) / reference^2)``, ``m`` the ``w^2``-weighted mean
        of the frame (Praat removes the mean too); ``sum((w x)^2)`` comes free from the power
        spectrum by Parseval.
    """
    k = kernels(config)
    windowed = np.empty((n_frames, config.n_fft), np.float32)
    dc = np.empty(n_frames, np.float64)
    windowed_frames(y, _first_end(config), config.hop_length, k.mfcc_window, k.window_sq, windowed, dc)
    spectrum = scipy.fft.rfft(windowed, axis=1)
    coefficients = np.empty((n_frames, config.n_mfcc), np.float32)
    energy = np.empty(n_frames, np.float64)
    cepstrum(spectrum, k.bin_filter, k.bin_weights, k.dct, k.parseval, config.log_floor, coefficients, energy)
    intensity = np.empty(n_frames, np.float32)
    intensity_db(energy, dc, k.window_sq_sum, config.log_floor, config.intensity_reference, intensity)
    return coefficients, intensity


def pitch(
    *, y: np.ndarray, n_frames: int, config: FeatureConfig, running_peak: float = 0.0
) -> tuple[np.ndarray, np.ndarray, float]:
    """F0 (Hz, 0 when unvoiced) and confidence in [0, 1] of the frames of a block.

    Boersma's autocorrelation method, causally, at ``config.pitch_rate`` (the block is low-passed by
    a causal FIR and decimated first; its group delay is under 1 ms). Each pitch window (ending with its frame) has its
    mean removed and a Hann window applied; its autocorrelation is divided by the window's own;
    local maxima between the lags of ``f0_max`` and ``f0_min`` are refined by a parabola; the best
    candidate maximises its height plus ``octave_cost * log2(f / f0_min)``. The frame is voiced
    when that score beats Praat's unvoiced candidate, ``voicing_threshold + max(0, 2 - (peak /
    running_peak) / (silence_threshold / (1 + voicing_threshold)))``. The confidence is the height
    of the best candidate, voiced or not (the largest autocorrelation in range when there is none).

    Parameters
    ----------
    y : np.ndarray [shape=(config.context + n_frames * hop_length,)], float32
    running_peak : float >= 0
        Largest absolute (mean-removed) sample before this block.

    Returns
    -------
    f0 : np.ndarray [shape=(n_frames,)], float32
    confidence : np.ndarray [shape=(n_frames,)], float32
    running_peak : float
        Updated with this block.
    """
    k = kernels(config)
    d = config.pitch_decimation
    first_end = _first_end(config) // d
    if d > 1:
        z = np.zeros(y.shape[0] // d, np.float32)
        decimate(y, k.decimator, d, first_end - config.pitch_window, z)
    else:
        z = y
    windowed = np.empty((n_frames, k.pitch_nfft), np.float32)
    local_peak = np.empty(n_frames, np.float64)
    centred_frames(z, first_end, config.hop_length // d, k.pitch_window, k.peak_half_width, windowed, local_peak)
    spectrum = scipy.fft.rfft(windowed, axis=1)
    power = np.empty(spectrum.shape, np.float32)
    power_spectrum(spectrum, power)
    ac = scipy.fft.irfft(power, n=k.pitch_nfft, axis=1)
    f0 = np.empty(n_frames, np.float32)
    confidence = np.empty(n_frames, np.float32)
    peak = pick_pitch(
        ac,
        k.window_ac,
        k.lag_lo,
        k.lag_hi,
        config.pitch_rate,
        config.f0_min,
        config.f0_max,
        config.octave_cost,
        config.voicing_threshold,
        config.silence_threshold,
        local_peak,
        running_peak,
        f0,
        confidence,
    )
    return f0, confidence, float(peak)


def frame_features(
    *, y: np.ndarray, config: FeatureConfig, carry: FrameCarry | None = None
) -> tuple[np.ndarray, FrameCarry]:
    """The 19 frame features of every whole step in a block of audio.

    Parameters
    ----------
    y : np.ndarray [shape=(config.context + n * config.hop_length,)], float32
        Audio at ``config.sample_rate``: ``config.context`` samples of history (zeros before the
        start of a recording), then the samples of ``n`` steps. Frame ``i`` ends at sample
        ``config.context + (i + 1) * hop_length``.
    carry : FrameCarry, optional
        What the previous block handed on; None for the start of a recording.

    Returns
    -------
    frames : np.ndarray [shape=(n, n_mfcc + 6)], float32
        ``mfcc0..`` then intensity (dB), F0 (Hz), confidence, and the causal differences of the
        last three (0 at the very first frame).
    carry : FrameCarry
        To pass with the next block.
    """
    carry = carry or FrameCarry()
    hop = config.hop_length
    extra = y.shape[0] - config.context
    if y.ndim != 1 or extra < 0 or extra % hop:
        raise ParameterError(
            f"y must be 1-D with context={config.context} + a multiple of hop_length={hop} samples, "
            f"found shape {y.shape}"
        )
    y = np.ascontiguousarray(y, dtype=np.float32)
    n = extra // hop
    coefficients, intensity = mfcc(y=y, n_frames=n, config=config)
    f0, conf, peak = pitch(y=y, n_frames=n, config=config, running_peak=carry.running_peak)

    m = config.n_mfcc
    out = np.empty((n, m + 6), np.float32)
    out[:, :m] = coefficients
    out[:, m] = intensity
    out[:, m + 1] = f0
    out[:, m + 2] = conf
    prosody = out[:, m : m + 3]
    if n == 0:
        return out, carry
    out[1:, m + 3 :] = prosody[1:] - prosody[:-1]
    out[0, m + 3 :] = 0.0 if carry.previous is None else prosody[0] - np.asarray(carry.previous, np.float32)
    last = prosody[-1].tolist()
    return out, FrameCarry(running_peak=peak, previous=(last[0], last[1], last[2]))


def signal_frames(*, y: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Frame features of a whole recording (zeros before its start; a last partial step dropped).

    Parameters
    ----------
    y : np.ndarray [shape=(n_samples,)]
        Mono audio at ``config.sample_rate``.

    Returns
    -------
    np.ndarray [shape=(n_samples // hop_length, n_mfcc + 6)], float32
    """
    hop, context = config.hop_length, config.context
    y = np.ascontiguousarray(y, dtype=np.float32)
    n = y.shape[0] // hop
    # Only the first frames reach before the start and need the zeros; the rest read ``y`` in place.
    # Blocks of BLOCK_FRAMES keep every intermediate array in cache (and out of fresh, page-faulting
    # memory). Frames are computed row by row, so neither split changes a single number.
    head = min(n, -(-context // hop))
    padded_head = np.concatenate([np.zeros(context, np.float32), y[: head * hop]])
    out = np.empty((n, config.n_frame_features), np.float32)
    out[:head], carry = frame_features(y=padded_head, config=config)
    for start in range(head, n, BLOCK_FRAMES):
        stop = min(n, start + BLOCK_FRAMES)
        out[start:stop], carry = frame_features(y=y[start * hop - context : stop * hop], config=config, carry=carry)
    return out
