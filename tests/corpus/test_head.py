"""The nod / head-shake detector on synthetic head motion with known gestures."""

from __future__ import annotations

import numpy as np

from backchannel.corpus import HeadGestureConfig, detect_head_gestures

RATE = 120


def motion(seconds: float, rng: np.random.Generator, nods=(), shakes=(), noise: float = 0.15):
    t = np.arange(int(seconds * RATE)) / RATE
    pitch = 4 * np.sin(2 * np.pi * 0.04 * t) + noise * rng.standard_normal(t.size)  # slow posture drift
    yaw = 3 * np.sin(2 * np.pi * 0.02 * t + 2) + noise * rng.standard_normal(t.size)
    for axis, spans in ((pitch, nods), (yaw, shakes)):
        for a, b in spans:
            sel = (t >= a) & (t <= b)
            axis[sel] += 4 * np.sin(2 * np.pi * 2 * (t[sel] - a) / (b - a))
    return t, pitch, yaw


def test_recovers_nods_and_shakes(rng: np.random.Generator) -> None:
    nods = [(2.0, 2.8), (10.0, 11.0), (20.0, 20.6)]
    shakes = [(6.0, 7.0), (15.0, 15.9)]
    t, pitch, yaw = motion(25, rng, nods, shakes)
    found = detect_head_gestures(t, pitch, yaw)
    assert [k for k, *_ in found] == ["nod", "head_shake", "nod", "head_shake", "nod"]
    for (kind, a, b), (ta, tb) in zip(found, sorted(nods + shakes), strict=True):
        assert abs(a - ta) < 0.3 and abs(b - tb) < 0.3, kind


def test_nothing_in_drift_and_noise(rng: np.random.Generator) -> None:
    t, pitch, yaw = motion(60, rng)
    assert detect_head_gestures(t, pitch, yaw) == []


def test_nan_gaps(rng: np.random.Generator) -> None:
    t, pitch, yaw = motion(12, rng, nods=[(2.0, 2.8), (8.0, 8.8)])
    pitch[int(2.3 * RATE) : int(2.35 * RATE)] = np.nan  # short gap inside a nod: bridged
    pitch[int(8.0 * RATE) : int(9.5 * RATE)] = np.nan  # long gap over the second: nothing invented
    found = detect_head_gestures(t, pitch, yaw)
    assert [(k, round(a)) for k, a, _ in found] == [("nod", 2)]


def test_amplitude_threshold(rng: np.random.Generator) -> None:
    t, pitch, yaw = motion(8, rng, nods=[(2.0, 2.8)])
    assert detect_head_gestures(t, pitch, yaw, HeadGestureConfig(min_amplitude_deg=12.0)) == []
