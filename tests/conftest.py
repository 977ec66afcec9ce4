"""Shared fixtures: a seeded RNG and test signals generated once per session."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from backchannel import read_audio  # noqa: E402

import signals  # noqa: E402


@pytest.fixture(scope="session")
def rng() -> np.random.Generator:
    return np.random.default_rng(20190903)


@pytest.fixture(scope="session")
def speech_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Real synthetic speech: four espeak-ng voices at 22.05 kHz, 16-bit."""
    return signals.speech_file(tmp_path_factory.mktemp("speech"))


@pytest.fixture(scope="session")
def speech(speech_path: Path) -> np.ndarray:
    """The speech resampled to 16 kHz by the toolkit's reader."""
    return read_audio(speech_path).samples


@pytest.fixture(scope="session")
def laugh() -> np.ndarray:
    return signals.laugh()


@pytest.fixture(scope="session")
def noise() -> np.ndarray:
    return signals.noise()


@pytest.fixture(scope="session")
def silence() -> np.ndarray:
    return np.zeros(3 * signals.SR, np.float32)
