"""Nods and head shakes from head-pose angles (IEMOCAP's ``MOCAP_head``: pitch and yaw at 120 Hz).

The detector, documented in ``docs/corpus-format.md``:

1. NaN gaps up to ``max_gap_s`` are bridged by linear interpolation; longer gaps split the signal
   into pieces that are analysed separately (nothing is detected across a gap).
2. Each angle is smoothed (a centred moving average of ``smooth_s``) and its slow posture drift
   removed (minus a centred moving median of ``drift_s``).
3. Turning points (alternating maxima and minima) of at least ``min_amplitude_deg`` prominence
   are found; a *gesture* is a run of at least ``min_swings`` successive swings between them, each
   lasting ``min_swing_s`` .. ``max_swing_s``.
4. A run on the pitch axis is a nod when its mean swing is at least ``dominance`` times the yaw
   swing over the same span; a run on the yaw axis is a head shake under the same rule with the
   axes exchanged. The event spans the run's first to last turning point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage

__all__ = ["HeadGestureConfig", "detect_head_gestures"]


@dataclass(frozen=True)
class HeadGestureConfig:
    """Settings of the nod / head-shake detector (angles in degrees, times in seconds)."""

    min_amplitude_deg: float = 2.0
    """smallest swing (turning point to turning point) that counts"""
    min_swings: int = 2
    """swings in a run: 2 = down-up (one nod), more = a repeated nod"""
    min_swing_s: float = 0.08
    """shortest swing"""
    max_swing_s: float = 0.6
    """longest swing"""
    dominance: float = 1.5
    """the gesture's axis must swing this many times more than the other axis"""
    smooth_s: float = 0.05
    """moving-average smoothing"""
    drift_s: float = 1.5
    """moving-median window removing posture drift"""
    max_gap_s: float = 0.25
    """NaN gaps up to this are interpolated; longer ones split the signal"""


def _pieces(valid: np.ndarray, max_gap: int) -> list[tuple[int, int]]:
    """Index ranges [a, b) that contain no NaN gap longer than ``max_gap`` samples."""
    out = []
    n = valid.size
    i = 0
    while i < n:
        while i < n and not valid[i]:
            i += 1
        if i >= n:
            break
        start = i
        last_valid = i
        while i < n:
            if valid[i]:
                last_valid = i
            elif i - last_valid > max_gap:
                break
            i += 1
        out.append((start, last_valid + 1))
    return out


def _runs(x: np.ndarray, rate: float, c: HeadGestureConfig) -> list[tuple[int, int, float]]:
    """(first turning point, last turning point, mean swing) of each run of swings in ``x``."""
    import scipy.signal  # here: its import costs every process that reads a corpus about 0.6 s

    prominence = c.min_amplitude_deg / 2
    peaks, _ = scipy.signal.find_peaks(x, prominence=prominence)
    troughs, _ = scipy.signal.find_peaks(-x, prominence=prominence)
    points = sorted([(int(p), 1) for p in peaks] + [(int(t), -1) for t in troughs])
    # keep alternating extrema only (the more extreme of two of the same type in a row)
    alternating: list[tuple[int, int]] = []
    for idx, sign in points:
        if alternating and alternating[-1][1] == sign:
            if sign * x[idx] > sign * x[alternating[-1][0]]:
                alternating[-1] = (idx, sign)
        else:
            alternating.append((idx, sign))
    runs = []
    current: list[int] = []
    swings: list[float] = []

    def close() -> None:
        if len(current) - 1 >= c.min_swings:
            runs.append((current[0], current[-1], float(np.mean(swings))))

    for idx, _ in alternating:
        if current:
            dt = (idx - current[-1]) / rate
            swing = abs(x[idx] - x[current[-1]])
            if c.min_swing_s <= dt <= c.max_swing_s and swing >= c.min_amplitude_deg:
                current.append(idx)
                swings.append(swing)
                continue
            close()
        current, swings = [idx], []
    close()
    return runs


def _swing(x: np.ndarray) -> float:
    return float(np.max(x) - np.min(x)) if x.size else 0.0


def detect_head_gestures(
    time: np.ndarray, pitch: np.ndarray, yaw: np.ndarray, config: HeadGestureConfig | None = None
) -> list[tuple[str, float, float]]:
    """Nods (on the pitch axis) and head shakes (on the yaw axis) as ``(kind, start_s, end_s)``.

    Parameters
    ----------
    time : np.ndarray [shape=(n,)]
        Seconds, evenly spaced (120 Hz in IEMOCAP).
    pitch, yaw : np.ndarray [shape=(n,)]
        Degrees; NaN where the markers were lost.
    """
    c = config or HeadGestureConfig()
    if time.size < 4:
        return []
    rate = 1.0 / float(np.median(np.diff(time)))
    valid = np.isfinite(pitch) & np.isfinite(yaw)
    out: list[tuple[str, float, float]] = []
    for a, b in _pieces(valid, int(round(c.max_gap_s * rate))):
        if b - a < int(rate * 0.5):
            continue
        idx = np.arange(a, b)
        ok = valid[a:b]
        axes = []
        for angle in (pitch, yaw):
            x = np.interp(idx, idx[ok], angle[a:b][ok])
            x = scipy.ndimage.uniform_filter1d(x, max(1, int(round(c.smooth_s * rate))), mode="nearest")
            drift = scipy.ndimage.median_filter(x, size=max(3, int(round(c.drift_s * rate)) | 1), mode="nearest")
            axes.append(x - drift)
        for kind, main, other in (("nod", axes[0], axes[1]), ("head_shake", axes[1], axes[0])):
            for first, last, swing in _runs(main, rate, c):
                if swing >= c.dominance * _swing(other[first : last + 1]):
                    out.append((kind, float(time[a + first]), float(time[a + last])))
    return sorted(out, key=lambda g: (g[1], g[2], g[0]))
