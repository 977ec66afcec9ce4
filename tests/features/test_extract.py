"""Shapes, timing and causality of extraction; names; file I/O of the features box."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from backchannel import DataError, FeatureConfig, extract_file, extract_frames, extract_states, state_names
from backchannel.features import frame_feature_names, read_audio, write_table


def test_state_and_frame_names() -> None:
    names = state_names()
    assert len(names) == 209 and len(set(names)) == 209
    assert names[:3] == ["mfcc0.mean", "mfcc0.std", "mfcc0.skew"]
    assert names[11] == "mfcc1.mean" and names[13 * 11] == "intensity.mean"
    assert frame_feature_names()[13:] == [
        "intensity",
        "f0",
        "confidence",
        "intensity_delta",
        "f0_delta",
        "confidence_delta",
    ]


def test_first_state_needs_one_second_of_history(rng: np.random.Generator) -> None:
    y = 0.1 * rng.standard_normal(16000).astype(np.float32)
    assert extract_states(y).shape == (1, 209)
    assert extract_states(np.concatenate([y, y[:399]])).shape == (1, 209)  # a partial step is not a step
    assert extract_states(np.concatenate([y, y[:400]])).shape == (2, 209)
    with pytest.raises(DataError, match=r"15999 samples \(1\.000 s\) long; a state needs at least 16000"):
        extract_states(y[:15999])


def test_state_is_functionals_of_its_frames(speech: np.ndarray) -> None:
    frames = extract_frames(speech[:48000])
    states = extract_states(speech[:48000])
    t = 57  # state row t summarises frames t .. t + 39
    window = frames[t : t + 40].astype(np.float64)
    np.testing.assert_allclose(states[t].reshape(19, 11)[:, 0], window.mean(axis=0), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(states[t].reshape(19, 11)[:, 6], window.max(axis=0), rtol=1e-6)


def test_features_are_causal(speech: np.ndarray, rng: np.random.Generator) -> None:
    """Frame t depends on samples before (t + 1) * hop only: changing the future changes nothing before it."""
    y = speech[: 16000 * 4].copy()
    before = extract_frames(y)
    cut = 400 * 60
    y[cut:] = 0.5 * rng.standard_normal(len(y) - cut).astype(np.float32)
    after = extract_frames(y)
    np.testing.assert_array_equal(after[:60], before[:60])
    assert not np.allclose(after[60:], before[60:])


def test_deltas_are_causal_differences(speech: np.ndarray) -> None:
    f = extract_frames(speech[:32000])
    np.testing.assert_allclose(f[1:, 16:19], f[1:, 13:16] - f[:-1, 13:16], atol=1e-4)
    np.testing.assert_array_equal(f[0, 16:19], 0.0)


def test_outputs_are_finite_on_every_signal(speech, laugh, noise, silence) -> None:
    for y in (speech, laugh, noise, silence):
        assert np.all(np.isfinite(extract_states(y)))


def test_extract_file_with_channel_and_rate(tmp_path: Path, speech: np.ndarray) -> None:
    stereo = np.stack([np.zeros_like(speech), speech], axis=1)[: 16000 * 3]
    import soxr

    path = tmp_path / "stereo.flac"
    sf.write(path, soxr.resample(stereo, 16000, 44100), 44100, subtype="PCM_24")
    table = extract_file(path, channel=1)
    assert table.kind == "states" and table.values.shape[1] == 209
    assert table.source["source_rate"] == 44100 and table.source["channel"] == 1
    assert table.times[0] == pytest.approx(1.0)
    np.testing.assert_allclose(np.diff(table.times), 0.025)
    direct = extract_states(read_audio(path, channel=1).samples)
    np.testing.assert_array_equal(table.values, direct)


@pytest.mark.parametrize("subtype", ["PCM_16", "PCM_24", "PCM_32", "FLOAT", "DOUBLE"])
def test_int_and_float_wavs_read_alike(tmp_path: Path, speech: np.ndarray, subtype: str) -> None:
    path = tmp_path / f"x_{subtype}.wav"
    sf.write(path, speech[:32000], 16000, subtype=subtype)
    audio = read_audio(path)
    np.testing.assert_allclose(audio.samples, speech[:32000], atol=1.0 / 2**15)


def test_write_npy_and_csv_with_sidecar(tmp_path: Path, speech_path: Path) -> None:
    table = extract_file(speech_path)
    write_table(table, tmp_path / "s.npy")
    write_table(table, tmp_path / "s.csv")
    np.testing.assert_array_equal(np.load(tmp_path / "s.npy"), table.values)
    csv = np.loadtxt(tmp_path / "s.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "s.csv").read_text().splitlines()[0].split(",")
    assert header == ["time_s", *state_names()]
    np.testing.assert_allclose(csv[:, 1:], table.values, rtol=1e-6, atol=1e-5)
    meta = json.loads((tmp_path / "s.npy.json").read_text())
    assert FeatureConfig.from_dict(meta["feature_config"]) == FeatureConfig()
    assert meta["shape"] == list(table.values.shape) and meta["first_time_s"] == pytest.approx(1.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv", "s.csv.json", "s.npy", "s.npy.json"]
