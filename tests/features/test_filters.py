"""The pitch path's decimation filter, computed without scipy.signal, against scipy.signal.firwin."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import scipy.signal

from backchannel.features._filters import kaiser_lowpass


@pytest.mark.parametrize(
    ("taps", "cutoff", "rate", "beta"),
    [(31, 4000.0, 16000, 6.0), (47, 8000.0 / 3, 16000, 6.0), (63, 2000.0, 16000, 6.0), (32, 5512.5, 44100, 8.6)],
)
def test_the_kaiser_lowpass_is_scipy_firwin_bit_for_bit(taps: int, cutoff: float, rate: int, beta: float) -> None:
    reference = scipy.signal.firwin(taps, cutoff, window=("kaiser", beta), fs=rate)
    np.testing.assert_array_equal(kaiser_lowpass(taps, cutoff, rate, beta), reference)


def test_extracting_features_does_not_import_scipy_signal() -> None:
    """Every pool worker and Ray task that extracts features would pay its import (about 0.6 s)."""
    code = (
        "import sys, numpy as np\n"
        "from backchannel.features import extract_states\n"
        "extract_states(np.random.default_rng(0).standard_normal(16000).astype(np.float32) * 0.1)\n"
        "print(sorted(m for m in sys.modules if m.startswith('scipy.signal')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
