"""The step's FFTs, called as scipy.fft calls pocketfft, give scipy.fft's numbers."""

from __future__ import annotations

import numpy as np
import scipy.fft

from backchannel.features._fft import irfft_rows, rfft_rows


def test_the_direct_transforms_equal_scipy_fft_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    for rows, length in ((1, 640), (3, 540), (7, 641)):
        x = rng.standard_normal((rows, length)).astype(np.float32)
        spectrum = np.empty((rows, length // 2 + 1), np.complex64)
        rfft_rows(x, spectrum)
        np.testing.assert_array_equal(spectrum, scipy.fft.rfft(x, axis=1))
        power = (np.abs(spectrum) ** 2).astype(np.float32)
        back = np.empty((rows, length), np.float32)
        irfft_rows(power.astype(np.complex64), length, back)
        expected = scipy.fft.irfft(power, n=length, axis=1)
        assert expected.dtype == back.dtype
        np.testing.assert_array_equal(back, expected)


def test_the_direct_binding_is_in_use_with_this_scipy() -> None:
    """With the pinned scipy the step takes the direct path (the fallback would be correct but slow)."""
    from backchannel.features import _fft

    assert _fft._pocketfft is not None
