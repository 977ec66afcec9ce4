"""Praat (through parselmouth) on the toolkit's time grid, for the reference tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import parselmouth

from backchannel import FeatureConfig, extract_frames


@dataclass
class Aligned:
    ours: np.ndarray  # (n, 19) our frame features
    f0: np.ndarray  # (n,) Praat's F0, 0 when unvoiced
    strength: np.ndarray  # (n,) Praat's selected strength (0 when unvoiced)
    best_strength: np.ndarray  # (n,) strength of Praat's strongest voiced candidate, every frame
    intensity: np.ndarray  # (n,) Praat's intensity (dB)


def aligned(y: np.ndarray, config: FeatureConfig | None = None) -> Aligned:
    """Our frames and Praat's ``To Pitch (ac)`` with matched settings, frame for frame.

    Praat centres its 25 ms grid in the sound; we start the signal where our pitch-window centres
    (k * 25 ms minus the ~1 ms FIR delay) fall on Praat's frame times, so no interpolation is needed.
    """
    config = config or FeatureConfig()
    snd = parselmouth.Sound(y.astype(np.float64), sampling_frequency=config.sample_rate)
    pitch = snd.to_pitch_ac(time_step=config.step_seconds, pitch_floor=config.f0_min, pitch_ceiling=config.f0_max)
    xs = pitch.xs()
    delay = 0.001
    offset = int(round(((xs[0] + delay) % config.step_seconds) * config.sample_rate))
    ours = extract_frames(y[offset:], config=config)
    centres = np.arange(len(ours)) * config.step_seconds - delay + offset / config.sample_rate
    idx = np.round((centres - xs[0]) / config.step_seconds).astype(int)
    keep = (idx >= 0) & (idx < len(xs))
    ours, idx = ours[keep], idx[keep]
    selected = pitch.selected_array
    candidates = pitch.to_array()
    best = np.where(candidates["frequency"] > 0, candidates["strength"], 0.0).max(axis=0)
    intensity = snd.to_intensity(minimum_pitch=100.0, time_step=0.0025, subtract_mean=True)
    ii = np.clip(np.round((centres[keep] + 0.006 - intensity.xs()[0]) / 0.0025).astype(int), 0, len(intensity.xs()) - 1)
    return Aligned(
        ours=ours,
        f0=selected["frequency"][idx],
        strength=selected["strength"][idx],
        best_strength=best[idx],
        intensity=intensity.values[0][ii],
    )
