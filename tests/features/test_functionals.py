"""The 11 functionals against a naive per-window numpy/scipy computation, and their edge cases."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from backchannel.features import STATISTICS, window_functionals


def naive(frames: np.ndarray, window: int) -> np.ndarray:
    """Each window on its own: scipy moments (population), numpy percentiles (linear)."""
    rows = []
    for t in range(frames.shape[0] - window + 1):
        w = frames[t : t + window].astype(np.float64)
        q1, med, q3 = np.percentile(w, [25, 50, 75], axis=0)
        constant = np.ptp(w, axis=0) == 0
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # scipy's note on near-constant windows
            skew = np.where(constant, 0.0, scipy.stats.skew(w, axis=0, bias=True))
            kurt = np.where(constant, 0.0, scipy.stats.kurtosis(w, axis=0, fisher=True, bias=True))
        stats = [w.mean(0), w.std(0), skew, kurt, np.ptp(w, 0), w.min(0), w.max(0), q1, q3, med, q3 - q1]
        rows.append(np.stack(stats, axis=1).reshape(-1))  # feature-major
    return np.array(rows)


def test_statistics_order_is_the_papers() -> None:
    assert STATISTICS == ("mean", "std", "skew", "kurtosis", "range", "min", "max", "q1", "q3", "median", "iqr")


def test_equals_naive_on_real_frames(rng: np.random.Generator) -> None:
    frames = np.cumsum(rng.standard_normal((300, 19)), axis=0).astype(np.float32)
    frames[:, 3] = np.round(frames[:, 3])  # ties
    frames[100:180, 5] = 7.0  # a constant stretch
    np.testing.assert_allclose(window_functionals(frames=frames, window=40), naive(frames, 40), rtol=1e-4, atol=1e-4)


@settings(max_examples=60, deadline=None)
@given(
    arrays(
        np.float32,
        st.tuples(st.integers(5, 60), st.integers(1, 4)),
        elements=st.floats(-1000, 1000, width=32),
    ),
    st.integers(2, 5),
)
def test_equals_naive_property(frames: np.ndarray, window: int) -> None:
    ours = window_functionals(frames=frames, window=window)
    ref = naive(frames, window)
    assert ours.shape == ref.shape
    # skew/kurtosis of a nearly constant window are ill-conditioned; compare them where spread is real
    scale = np.abs(frames).max() + 1.0
    ok = np.ones_like(ref, dtype=bool)
    for t in range(ref.shape[0]):
        spread = np.ptp(frames[t : t + window], axis=0)
        for f, s in enumerate(spread):
            if s < 1e-3 * scale:
                ok[t, f * 11 + 2 : f * 11 + 4] = False
    np.testing.assert_allclose(ours[ok], ref[ok], rtol=1e-4, atol=1e-4 * scale)


def test_constant_window_has_zero_skew_and_kurtosis() -> None:
    frames = np.full((40, 3), 3.25, np.float32)
    out = window_functionals(frames=frames, window=40).reshape(1, 3, 11)
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[0, :, 2], 0.0)
    np.testing.assert_array_equal(out[0, :, 3], 0.0)
    np.testing.assert_array_equal(out[0, :, 1], 0.0)  # std
    np.testing.assert_array_equal(out[0, :, 0], 3.25)


def test_closed_form_window() -> None:
    """0..39: mean 19.5, population std sqrt((40^2 - 1) / 12), skew 0, kurtosis -1.2 - 6/(5 (n^2 - 1)) ."""
    x = np.arange(40, dtype=np.float32)[:, None]
    out = window_functionals(frames=x, window=40)[0]
    n = 40
    expected = [
        19.5,
        np.sqrt((n * n - 1) / 12),
        0.0,
        -6 * (n * n + 1) / (5 * (n * n - 1)),
        39,
        0,
        39,
        9.75,
        29.25,
        19.5,
        19.5,
    ]
    np.testing.assert_allclose(out, expected, rtol=1e-6, atol=1e-6)


def test_short_input_gives_no_rows_and_bad_window_is_rejected() -> None:
    assert window_functionals(frames=np.zeros((39, 2), np.float32), window=40).shape == (0, 22)
    with pytest.raises(ValueError, match="window=1"):
        window_functionals(frames=np.zeros((5, 2), np.float32), window=1)
