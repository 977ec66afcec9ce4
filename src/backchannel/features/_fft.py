"""The real FFTs of one streaming step, by the transform ``scipy.fft`` itself ends in, into given arrays.

``scipy.fft.rfft`` and ``irfft`` check and normalise their arguments in Python before calling
pocketfft's ``r2c`` and ``c2r``. For one 640-sample frame that handling costs more than the transform
(5.8 µs against 2.4 µs measured here), and a live step has three of them. These functions make the
very call ``scipy.fft`` makes (same arguments, so the same numbers: a test compares them), writing
into preallocated outputs. Where scipy's private binding is not there or takes other arguments
(another scipy; checked once at import), they fall back to the public functions. They also bypass
``scipy.fft.set_backend`` and ``set_workers``: a step's transforms are pocketfft's, one thread.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.fft

__all__ = ["irfft_rows", "rfft_rows"]

_FORWARD_NORM = 0  # "backward" normalisation: none on the forward transform
_INVERSE_NORM = 2  # ... and 1/n on the inverse, as scipy.fft's default norm=None


def _binding() -> Any:
    """scipy's own binding of pocketfft, if it is there and takes the arguments scipy.fft gives it
    here (checked once on a small transform against the public functions); else None."""
    try:
        from scipy.fft._pocketfft import pypocketfft
    except ImportError:  # pragma: no cover - another scipy layout
        return None
    x = np.random.default_rng(0).standard_normal((2, 30)).astype(np.float32)
    try:
        spectrum = pypocketfft.r2c(x, (1,), True, _FORWARD_NORM, np.empty((2, 16), np.complex64), 1)
        back = pypocketfft.c2r(spectrum, (1,), 30, False, _INVERSE_NORM, np.empty((2, 30), np.float32), 1)
    except (TypeError, ValueError, RuntimeError):  # pragma: no cover - another scipy: another signature
        return None
    same = np.array_equal(spectrum, scipy.fft.rfft(x, axis=1)) and np.array_equal(
        back, scipy.fft.irfft(spectrum, n=30, axis=1)
    )
    return pypocketfft if same else None


_pocketfft = _binding()
"""scipy's pocketfft binding as this scipy calls it, or None (then the public functions serve)"""


def rfft_rows(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``scipy.fft.rfft(x, axis=1)`` for C-contiguous float32 ``x`` (n, L), into complex64 ``out`` (n, L // 2 + 1)."""
    if _pocketfft is None:  # pragma: no cover - other scipy layouts
        out[...] = scipy.fft.rfft(x, axis=1)
        return out
    result: np.ndarray = _pocketfft.r2c(x, (1,), True, _FORWARD_NORM, out, 1)
    return result


def irfft_rows(x: np.ndarray, n: int, out: np.ndarray) -> np.ndarray:
    """``scipy.fft.irfft(x, n=n, axis=1)`` for complex64 ``x`` (rows, n // 2 + 1), into float32 ``out`` (rows, n)."""
    if _pocketfft is None:  # pragma: no cover - other scipy layouts
        out[...] = scipy.fft.irfft(x, n=n, axis=1)
        return out
    result: np.ndarray = _pocketfft.c2r(x, (1,), n, False, _INVERSE_NORM, out, 1)
    return result
