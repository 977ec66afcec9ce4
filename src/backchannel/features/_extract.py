"""Batch extraction: a recording's frame features and states, and writing them to disk.

A state exists for every step that has a full window of history: the first at step
``window_frames - 1`` (1 s in), the last at the last whole step. Its time is the end of its step,
the moment a streaming agent would have it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from backchannel._io import atomic_write, atomic_write_text
from backchannel._version import __version__
from backchannel.config import FeatureConfig
from backchannel.errors import DataError, ParameterError
from backchannel.features._audio import check_finite, read_audio
from backchannel.features._frames import signal_frames
from backchannel.features._functionals import window_functionals
from backchannel.features._names import frame_feature_names, state_names

__all__ = ["FeatureTable", "check_output", "extract_file", "extract_frames", "extract_states", "write_table"]


def _as_mono(samples: np.ndarray, where: str, config: FeatureConfig) -> np.ndarray:
    x = np.asarray(samples)
    if x.ndim != 1:
        raise ParameterError(f"{where}: samples must be 1-D mono, found shape {x.shape}")
    x = x.astype(np.float32, copy=False)
    check_finite(x, sample_rate=config.sample_rate, where=where)
    return x


def extract_frames(samples: np.ndarray, *, config: FeatureConfig | None = None) -> np.ndarray:
    """Frame features of mono audio at ``config.sample_rate``.

    Parameters
    ----------
    samples : np.ndarray [shape=(n_samples,)]
        Finite audio, nominally in [-1, 1].

    Returns
    -------
    np.ndarray [shape=(n_samples // hop_length, 19)], float32
        One row per whole 25 ms step; columns as :func:`frame_feature_names`.
    """
    config = config or FeatureConfig()
    return signal_frames(y=_as_mono(samples, "audio", config), config=config)


def extract_states(samples: np.ndarray, *, config: FeatureConfig | None = None, where: str = "audio") -> np.ndarray:
    """209-dim states of mono audio at ``config.sample_rate``.

    Parameters
    ----------
    samples : np.ndarray [shape=(n_samples,)]
        At least ``window_frames * hop_length`` samples (1 s).
    where : str
        What to call the audio in an error message (a file name).

    Returns
    -------
    np.ndarray [shape=(n_samples // hop_length - window_frames + 1, 209)], float32
        Row ``i`` is the state at step ``i + window_frames - 1``; columns as :func:`state_names`.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> extract_states(0.1 * rng.standard_normal(16000 * 2).astype(np.float32)).shape
    (41, 209)
    """
    config = config or FeatureConfig()
    x = _as_mono(samples, where, config)
    needed = config.window_frames * config.hop_length
    if x.shape[0] < needed:
        raise DataError(
            f"{where}: audio is {x.shape[0]} samples ({x.shape[0] / config.sample_rate:.3f} s) long; a state "
            f"needs at least {needed} ({needed / config.sample_rate:.3f} s, {config.window_frames} steps of history)"
        )
    frames = signal_frames(y=x, config=config)
    return window_functionals(frames=frames, window=config.window_frames)


@dataclass(frozen=True)
class FeatureTable:
    """Features of one recording with everything needed to interpret and reproduce them."""

    values: np.ndarray  # (n_rows, n_columns) float32
    names: list[str]
    """column names"""
    times: np.ndarray  # (n_rows,) float64, seconds at the end of each row's step
    kind: Literal["states", "frames"]
    config: FeatureConfig
    source: dict[str, Any] = field(default_factory=dict)
    """file, channel, rates and duration of the audio"""

    def metadata(self) -> dict[str, Any]:
        """The JSON sidecar written beside the table."""
        return {
            "backchannel_version": __version__,
            "kind": self.kind,
            "shape": list(self.values.shape),
            "names": self.names,
            "first_time_s": float(self.times[0]) if len(self.times) else None,
            "step_s": self.config.step_seconds,
            "source": self.source,
            "feature_config": self.config.to_dict(),
        }

    def summary(self, seconds: float) -> str:
        """One line on a table extracted in ``seconds``: its shape, its audio, the speed, the share voiced."""
        duration, rate, frames = self.source["duration_s"], self.source["source_rate"], self.kind == "frames"
        voiced = float(np.mean(self.values[:, self.names.index("f0" if frames else "f0.mean")] > 0))
        resampled = f", resampled {rate} -> {self.config.sample_rate} Hz" if rate != self.config.sample_rate else ""
        return (
            f"{self.values.shape[0]} {self.kind} x {self.values.shape[1]} from {duration:.1f} s of "
            f"{self.source['path']} (channel {self.source['channel']}{resampled}) in {seconds:.2f} s "
            f"({duration / max(seconds, 1e-9):.0f}x real time); "
            f"{100 * voiced:.0f} % of {'frames voiced' if frames else 'states with voice in their window'}"
        )


def extract_file(
    path: str | os.PathLike[str],
    *,
    channel: int | None = None,
    frames: bool = False,
    config: FeatureConfig | None = None,
) -> FeatureTable:
    """Read one channel of an audio file and extract its states (or, with ``frames``, frame features)."""
    config = config or FeatureConfig()
    audio = read_audio(path, channel=channel, sample_rate=config.sample_rate)
    step = config.step_seconds
    if frames:
        values = extract_frames(audio.samples, config=config)
        first_step = 0
        names = frame_feature_names(config)
    else:
        values = extract_states(audio.samples, config=config, where=str(path))
        first_step = config.window_frames - 1
        names = state_names(config)
    times = (np.arange(values.shape[0]) + first_step + 1) * step
    source = {
        "path": str(path),
        "channel": audio.channel,
        "n_channels": audio.n_channels,
        "source_rate": audio.source_rate,
        "sample_rate": audio.sample_rate,
        "duration_s": audio.duration,
    }
    return FeatureTable(
        values=values, names=names, times=times, kind="frames" if frames else "states", config=config, source=source
    )


def check_output(out: str | os.PathLike[str]) -> Path:
    """Check, before any work, that ``out`` is a ``.npy``/``.csv`` path in an existing folder."""
    target = Path(out)
    suffix = target.suffix.lower()
    if suffix not in (".npy", ".csv"):
        raise ParameterError(f"{target}: output must end in .npy or .csv, found {suffix or 'no suffix'!r}")
    if not target.parent.is_dir():
        raise DataError(f"{target}: the folder {target.parent} does not exist")
    return target


def write_table(table: FeatureTable, out: str | os.PathLike[str]) -> Path:
    """Write a table as ``.npy`` (float32) or ``.csv`` (a ``time_s`` column, then one per name),
    with a JSON sidecar ``OUT.json`` holding the names, the source and the feature config.

    Both files appear atomically; nothing is left behind on failure.
    """
    target = check_output(out)
    suffix = target.suffix.lower()

    def write_values(tmp: Path) -> None:
        if suffix == ".npy":
            with tmp.open("wb") as f:
                np.save(f, table.values, allow_pickle=False)
        else:
            data = np.column_stack([table.times, table.values.astype(np.float64)])
            header = ",".join(["time_s", *table.names])
            np.savetxt(tmp, data, delimiter=",", header=header, comments="", fmt="%.7g")

    atomic_write(target, write_values)
    atomic_write_text(target.with_name(target.name + ".json"), json.dumps(table.metadata(), indent=2) + "\n")
    return target
