"""Helpers of the agent's tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile as sf


def user_audio(path: Path, seconds: float = 12.0) -> np.ndarray:
    audio, rate = sf.read(path, dtype="float32", always_2d=True)
    assert rate == 16000
    return audio[: int(seconds * rate), 0]
