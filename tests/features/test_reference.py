"""Frame features against independent references: librosa's MFCC and mel filters, Praat's pitch and intensity."""

from __future__ import annotations

import librosa
import numpy as np
import pytest

from backchannel import FeatureConfig, extract_frames
from backchannel.features import mel_filterbank

from praat import aligned

SIGNALS = ["speech", "laugh", "noise", "silence"]


def librosa_mfcc(y: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """librosa with our settings: causal frames are center=False after frame_length - hop zeros
    (plus the offset at which librosa centres a shorter window inside n_fft)."""
    padded = np.pad(y, (config.frame_length - config.hop_length + (config.n_fft - config.frame_length) // 2, 0))
    power = librosa.feature.melspectrogram(
        y=padded,
        sr=config.sample_rate,
        n_fft=config.n_fft,
        hop_length=config.hop_length,
        win_length=config.frame_length,
        window="hamming",
        center=False,
        power=2.0,
        n_mels=config.n_mels,
        fmin=config.mel_fmin,
        fmax=config.mel_fmax,
        htk=config.mel_scale == "htk",
        norm="slaney" if config.mel_norm == "slaney" else None,
    )
    log_power = librosa.power_to_db(power, ref=1.0, amin=config.log_floor, top_db=None)
    return librosa.feature.mfcc(S=log_power, n_mfcc=config.n_mfcc, dct_type=2, norm="ortho").T


@pytest.mark.parametrize("name", SIGNALS)
@pytest.mark.parametrize(
    "config",
    [FeatureConfig(), FeatureConfig(mel_scale="htk", mel_norm="none", n_mels=26, n_fft=1024)],
    ids=["slaney-40", "htk-26-nfft1024"],
)
def test_mfcc_equals_librosa(name: str, config: FeatureConfig, request: pytest.FixtureRequest) -> None:
    y = request.getfixturevalue(name)
    ours = extract_frames(y, config=config)[:, : config.n_mfcc]
    ref = librosa_mfcc(y, config)
    n = min(len(ours), len(ref))
    assert abs(len(ours) - len(ref)) <= 1
    # relative to each coefficient's scale over the signal, floored at 1e-3 of the largest (in
    # silence c1.. are rounding noise around 0 and have no relative error of their own)
    magnitude = np.abs(ref[:n]).max(axis=0)
    scale = np.maximum(magnitude, 1e-3 * magnitude.max())
    assert np.max(np.abs(ours[:n] - ref[:n]) / scale) <= 1e-3


@pytest.mark.parametrize("scale,norm", [("slaney", "slaney"), ("htk", "none"), ("htk", "slaney")])
def test_mel_filterbank_equals_librosa(scale: str, norm: str) -> None:
    ours = mel_filterbank(sample_rate=16000, n_fft=640, n_mels=40, fmin=30.0, fmax=7600.0, scale=scale, norm=norm)
    ref = librosa.filters.mel(
        sr=16000,
        n_fft=640,
        n_mels=40,
        fmin=30.0,
        fmax=7600.0,
        htk=scale == "htk",
        norm="slaney" if norm == "slaney" else None,
    )
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("name", ["speech", "laugh"])
def test_pitch_agrees_with_praat(name: str, request: pytest.FixtureRequest) -> None:
    a = aligned(request.getfixturevalue(name))
    ours_f0, ours_conf = a.ours[:, 14], a.ours[:, 15]
    ours_voiced, praat_voiced = ours_f0 > 0, a.f0 > 0
    both = ours_voiced & praat_voiced
    assert both.sum() >= 40, "too few voiced frames for a meaningful comparison"
    gross = np.abs(ours_f0[both] - a.f0[both]) / a.f0[both] > 0.2
    assert gross.mean() <= 0.05
    assert np.mean(ours_voiced == praat_voiced) >= 0.90
    # like for like: the strength of the best candidate, on every frame
    assert np.corrcoef(ours_conf, a.best_strength)[0, 1] >= 0.8
    # and Praat's selected strength where both hear voice
    assert np.corrcoef(ours_conf[both], a.strength[both])[0, 1] >= 0.8


def test_pitch_f0_is_accurate_on_frames_both_call_voiced(speech: np.ndarray) -> None:
    a = aligned(speech)
    both = (a.ours[:, 14] > 0) & (a.f0 > 0)
    cents = 1200 * np.abs(np.log2(a.ours[both, 14] / a.f0[both]))
    assert np.median(cents) <= 20  # a fifth of a semitone


def test_noise_and_silence_are_unvoiced(noise: np.ndarray, silence: np.ndarray) -> None:
    a = aligned(noise)
    assert np.mean(a.ours[:, 14] > 0) <= 0.02
    assert np.mean((a.ours[:, 14] > 0) == (a.f0 > 0)) >= 0.98
    quiet = extract_frames(silence)
    assert np.all(quiet[:, 14] == 0) and np.all(quiet[:, 15] == 0)


def test_sine_pitch_is_exact() -> None:
    """A closed-form case: a 220 Hz tone with harmonics is voiced at 220 Hz with confidence near 1."""
    t = np.arange(32000) / 16000
    y = sum(np.sin(2 * np.pi * 220 * h * t) / h for h in (1, 2, 3)).astype(np.float32) * 0.3
    frames = extract_frames(y)[5:]
    np.testing.assert_allclose(frames[:, 14], 220.0, rtol=2e-3)
    assert frames[:, 15].min() >= 0.95


@pytest.mark.parametrize("name", ["speech", "laugh", "noise"])
def test_intensity_tracks_praat(name: str, request: pytest.FixtureRequest) -> None:
    a = aligned(request.getfixturevalue(name))
    loud = a.intensity > 40  # above Praat's floor and the pauses
    assert loud.sum() >= 40
    ours = a.ours[loud, 13]
    assert np.corrcoef(ours, a.intensity[loud])[0, 1] >= 0.95
    assert np.median(np.abs(ours - a.intensity[loud])) <= 1.5  # dB, different windows


def test_sine_intensity_closed_form() -> None:
    """A full-scale-0.5 sine has mean square 0.125: 10 log10(0.125 / 4e-10) = 84.95 dB."""
    t = np.arange(32000) / 16000
    y = (0.5 * np.sin(2 * np.pi * 1000 * t)).astype(np.float32)
    frames = extract_frames(y)[2:]
    np.testing.assert_allclose(frames[:, 13], 10 * np.log10(0.125 / 4e-10), atol=0.05)
