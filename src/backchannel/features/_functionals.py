"""The 11 functionals of each frame feature over a sliding window (the past 1 s).

One compiled kernel serves batch and streaming. Per feature it keeps the window sorted, updating it
by swapping the leaving value for the arriving one and moving only the values between them (no
re-sort), so order statistics are read off at fixed positions; moments are two-pass over the window
in float64. Because the sorted
window holds the same numbers in the same order however the frames arrived, a stream that calls
this kernel on its last ``window`` frames gets bit-for-bit what the batch call gets.
"""

from __future__ import annotations

import numba
import numpy as np

from backchannel.errors import ParameterError

__all__ = ["STATISTICS", "window_functionals"]

STATISTICS: tuple[str, ...] = ("mean", "std", "skew", "kurtosis", "range", "min", "max", "q1", "q3", "median", "iqr")
"""Names of the functionals, in the order they appear for each feature."""

# A window whose spread is below this fraction of its largest magnitude is float32 rounding noise:
# its skewness and kurtosis are set to 0, as for an exactly constant window.
_CONSTANT_TOLERANCE = 1e-6


@numba.njit(cache=True, nogil=True)
def _quantile(sorted_window: np.ndarray, lo: int, frac: float) -> float:
    """Linear interpolation between order statistics ``lo`` and ``lo + 1`` (numpy's default)."""
    value: float = sorted_window[lo]
    if frac != 0.0:
        value += frac * (sorted_window[lo + 1] - sorted_window[lo])
    return value


@numba.njit(cache=True, nogil=True)
def _replace_sorted(buf: np.ndarray, old: float, new: float) -> None:  # pragma: no cover - compiled
    """Swap one occurrence of ``old`` for ``new`` in the sorted ``buf``, moving only what lies between."""
    n = buf.shape[0]
    j = np.searchsorted(buf, old)  # an index holding ``old``
    if new >= old:
        while j + 1 < n and buf[j + 1] < new:
            buf[j] = buf[j + 1]
            j += 1
    else:
        while j > 0 and buf[j - 1] > new:
            buf[j] = buf[j - 1]
            j -= 1
    buf[j] = new


@numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _window_stats(buf: np.ndarray, window: int, row: np.ndarray) -> None:  # pragma: no cover - compiled
    """The 11 functionals of one feature's sorted window ``buf`` into ``row`` (11,).

    Batch, streaming and the incremental batch of rows all call this one function on the same
    sorted numbers, so they agree bit for bit.
    """
    i1, i2, i3 = (window - 1) // 4, (window - 1) // 2, 3 * (window - 1) // 4
    f1, f2, f3 = 0.25 * (window - 1) - i1, 0.5 * (window - 1) - i2, 0.75 * (window - 1) - i3
    total = 0.0
    for m in range(window):
        total += buf[m]
    mean = total / window
    m2 = 0.0
    m3 = 0.0
    m4 = 0.0
    for m in range(window):
        d = buf[m] - mean
        d2 = d * d
        m2 += d2
        m3 += d2 * d
        m4 += d2 * d2
    m2 /= window
    m3 /= window
    m4 /= window
    lo = buf[0]
    hi = buf[window - 1]
    spread = hi - lo
    std = np.sqrt(m2)
    if spread > _CONSTANT_TOLERANCE * max(abs(lo), abs(hi)) and m2 > 0.0:
        skew = m3 / (m2 * std)
        kurt = m4 / (m2 * m2) - 3.0
    else:
        skew = 0.0
        kurt = 0.0
    q1 = _quantile(buf, i1, f1)
    q3 = _quantile(buf, i3, f3)
    row[0] = mean
    row[1] = std
    row[2] = skew
    row[3] = kurt
    row[4] = spread
    row[5] = lo
    row[6] = hi
    row[7] = q1
    row[8] = q3
    row[9] = _quantile(buf, i2, f2)
    row[10] = q3 - q1


@numba.njit(cache=True, nogil=True)
def _kernel(frames: np.ndarray, window: int, out: np.ndarray) -> None:  # pragma: no cover - compiled
    n_frames, n_features = frames.shape
    n_out = n_frames - window + 1
    bufs = np.empty((n_features, window), np.float64)
    for f in range(n_features):
        for i in range(window):
            bufs[f, i] = frames[i, f]
        bufs[f].sort()
    for t in range(n_out):
        for f in range(n_features):
            buf = bufs[f]
            if t > 0:
                _replace_sorted(buf, np.float64(frames[t - 1, f]), np.float64(frames[t + window - 1, f]))
            _window_stats(buf, window, out[t, f * 11 : f * 11 + 11])


@numba.njit(cache=True, nogil=True)
def step_sorted_row(
    sorted_window: np.ndarray,  # (F, window) float64: the row's last window, sorted per feature; updated
    valid: bool,  # sorted_window holds the row's previous window
    leaving: np.ndarray,  # (F,) float32: the frame that leaves the window at this step
    past: np.ndarray,  # (window - 1, F) float32: the frames before the arriving one, oldest first
    arriving: np.ndarray,  # (F,) float32: the step's frame
    out: np.ndarray,  # (11 F,) float32
) -> None:  # pragma: no cover - compiled
    """The functionals of one stream's current window, updated from its previous sorted window.

    One swap per feature (the leaving frame's value for the arriving one) instead of a sort; where
    the previous window is not at hand (``valid`` False) the window is sorted afresh. The sorted
    numbers are the same either way, so are the functionals.
    """
    n_features, window = sorted_window.shape
    for f in range(n_features):
        buf = sorted_window[f]
        if valid:
            _replace_sorted(buf, np.float64(leaving[f]), np.float64(arriving[f]))
        else:
            for i in range(window - 1):
                buf[i] = past[i, f]
            buf[window - 1] = arriving[f]
            buf.sort()
        _window_stats(buf, window, out[f * 11 : f * 11 + 11])


def window_functionals(*, frames: np.ndarray, window: int = 40) -> np.ndarray:
    """Mean, std, skewness, kurtosis, range, min, max, Q1, Q3, median and IQR over sliding windows.

    Row ``i`` of the result summarises frames ``i .. i + window - 1``; the standard deviation,
    skewness and (excess) kurtosis are the population ones (``scipy.stats`` with ``bias=True``),
    quartiles interpolate linearly (numpy's default). A window with no spread has skewness and
    kurtosis 0, never NaN.

    Parameters
    ----------
    frames : np.ndarray [shape=(n_frames, n_features)]
        Finite frame features, oldest first.
    window : int >= 2
        Frames per window.

    Returns
    -------
    np.ndarray [shape=(max(0, n_frames - window + 1), 11 * n_features)], float32
        Feature-major: the 11 functionals of feature 0, then of feature 1, ...

    Examples
    --------
    >>> x = np.arange(40, dtype=np.float32)[:, None]
    >>> window_functionals(frames=x, window=40)[0, [0, 4, 9]].tolist()
    [19.5, 39.0, 19.5]
    """
    if window < 2:
        raise ParameterError(f"window={window} must be >= 2")
    if frames.ndim != 2:
        raise ParameterError(f"frames must be 2-D (n_frames, n_features), found shape {frames.shape}")
    n_out = max(0, frames.shape[0] - window + 1)
    out = np.empty((n_out, 11 * frames.shape[1]), np.float32)
    if n_out:
        _kernel(np.ascontiguousarray(frames, dtype=np.float32), window, out)
    return out
