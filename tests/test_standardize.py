"""The block-wise standardisation equals the whole-array formula bit for bit, on memory maps and chosen rows."""

from pathlib import Path

import numpy as np

from backchannel._standardize import standardize
from backchannel.evaluate._onset import onset_features


def _whole(states: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    return ((np.asarray(states, np.float64) - mean) / std).astype(np.float32)


def test_blocks_give_the_whole_array_formula_bit_for_bit(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    raw = (rng.standard_normal((5_000, 7)) * 50 + 3).astype(np.float32)  # several blocks and a ragged last one
    path = tmp_path / "states.f32"
    raw.tofile(path)
    states = np.memmap(path, np.float32, mode="r", shape=raw.shape)
    mean, std = rng.standard_normal(7) * 10, rng.random(7) * 3 + 0.1
    rows = rng.permutation(5_000)[:4_321]

    assert np.array_equal(standardize(states, mean, std).view(np.uint32), _whole(raw, mean, std).view(np.uint32))
    picked = standardize(states, mean, std, rows=rows)
    assert picked.flags.c_contiguous and picked.dtype == np.float32
    assert np.array_equal(picked.view(np.uint32), _whole(raw[rows], mean, std).view(np.uint32))
    wider = standardize(states, mean, std, rows=rows, columns=2)
    assert wider.shape == (4_321, 9) and np.array_equal(wider[:, :7], picked)
    assert standardize(states, mean, std, rows=np.zeros(0, np.int64)).shape == (0, 7)


def test_onset_features_read_the_rows_they_are_given() -> None:
    rng = np.random.default_rng(4)
    states = rng.standard_normal((3_000, 5)).astype(np.float32)
    mean, std = rng.standard_normal(5), rng.random(5) + 0.5
    rows, silent = rng.permutation(3_000)[:2_500], rng.integers(0, 10_000, 2_500)
    by_rows = onset_features(states, silent, mean, std, rows=rows)
    copied = onset_features(states[rows], silent, mean, std)
    assert np.array_equal(by_rows, copied)
    assert np.array_equal(by_rows[:, :5], _whole(states[rows], mean, std))
    g = np.log1p(np.minimum(silent, 4000) / 40.0).astype(np.float32)
    assert np.array_equal(by_rows[:, 5], g) and np.array_equal(by_rows[:, 6], g * g)
