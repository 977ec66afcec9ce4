"""Reading speech audio: WAV or FLAC, int or float, any rate, one chosen channel, checked.

Everything that can be wrong with an audio file is turned into one :class:`DataError` that names the
file and the problem, before any feature is computed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr

from backchannel._io import check_wav_complete
from backchannel.errors import DataError, ParameterError

__all__ = ["Audio", "check_finite", "read_audio", "resample"]


@dataclass(frozen=True)
class Audio:
    """One channel of a recording, as float32 at the analysis rate."""

    samples: np.ndarray  # (n_samples,) float32, nominally in [-1, 1]
    sample_rate: int
    """Hz of ``samples``"""
    source_rate: int
    """Hz of the file (before resampling)"""
    channel: int
    """channel taken from the file"""
    n_channels: int
    """channels in the file"""
    path: str
    """where it came from"""

    @property
    def duration(self) -> float:
        """Seconds."""
        return float(self.samples.shape[0] / self.sample_rate)


def resample(samples: np.ndarray, *, source_rate: int, target_rate: int) -> np.ndarray:
    """Resample mono audio with libsoxr's high-quality filter (a no-op at equal rates).

    Parameters
    ----------
    samples : np.ndarray [shape=(n,)]
    source_rate, target_rate : int > 0
        Hz.

    Returns
    -------
    np.ndarray [shape=(round(n * target_rate / source_rate),)], float32
    """
    if source_rate <= 0 or target_rate <= 0:
        raise ParameterError(f"sample rates must be > 0, found {source_rate} -> {target_rate}")
    x = np.asarray(samples, dtype=np.float32)
    if source_rate == target_rate:
        return x
    return np.asarray(soxr.resample(x, source_rate, target_rate, quality="HQ"), dtype=np.float32)


def check_finite(
    samples: np.ndarray, *, sample_rate: int, where: str, channel: int | None = None, offset: int = 0
) -> None:
    """Raise a :class:`DataError` naming the first NaN or infinite sample and its time.

    ``offset`` is the file's sample number of ``samples[0]`` (for a block read from the middle).
    """
    if np.isfinite(samples).all():
        return
    bad = ~np.isfinite(samples)
    if bad.any():
        index = np.argwhere(bad)[0]
        sample = int(index[0]) + offset
        value = samples[tuple(index)]
        which = f"channel {channel}, " if channel is not None else ""
        raise DataError(
            f"{where}: {which}sample {sample} (t={sample / sample_rate:.4f} s) is {value}; audio must be finite"
        )


def read_audio(path: str | os.PathLike[str], *, channel: int | None = None, sample_rate: int = 16000) -> Audio:
    """Read one channel of a WAV/FLAC file as float32 at ``sample_rate``.

    Parameters
    ----------
    path : path-like
        A WAV or FLAC file (any format libsndfile reads), int or float samples.
    channel : int >= 0, optional
        Which channel to take; may be omitted only for mono files (in a dyadic recording each
        channel is a speaker, so mixing them would be wrong).
    sample_rate : int > 0
        Hz to resample to (libsoxr, high quality).

    Raises
    ------
    DataError
        The file is missing, not audio, truncated, empty, has no such channel, or holds NaN/Inf.
    """
    p = Path(path)
    if not p.exists():
        raise DataError(f"{p}: no such file")
    if not p.is_file():
        raise DataError(f"{p}: expected an audio file, found a directory or special file")
    check_wav_complete(p)
    try:
        data, source_rate = sf.read(str(p), dtype="float32", always_2d=True)
    except (sf.SoundFileError, RuntimeError) as exc:
        raise DataError(f"{p}: expected WAV or FLAC audio, found something libsndfile cannot read ({exc})") from None
    n_samples, n_channels = data.shape
    if n_samples == 0:
        raise DataError(f"{p}: expected audio samples, found none (empty file)")
    if channel is None:
        if n_channels > 1:
            raise DataError(f"{p}: has {n_channels} channels; choose one with channel=0..{n_channels - 1}")
        channel = 0
    if not 0 <= channel < n_channels:
        raise DataError(f"{p}: channel {channel} does not exist; the file has {n_channels} (0..{n_channels - 1})")
    samples = np.ascontiguousarray(data[:, channel])
    check_finite(samples, sample_rate=int(source_rate), where=str(p), channel=channel)
    return Audio(
        samples=resample(samples, source_rate=int(source_rate), target_rate=sample_rate),
        sample_rate=sample_rate,
        source_rate=int(source_rate),
        channel=channel,
        n_channels=n_channels,
        path=str(p),
    )
