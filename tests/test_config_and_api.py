"""Configuration round trips and validation; the curated public API."""

from __future__ import annotations

import json

import pytest

import backchannel
from backchannel import FeatureConfig, ParameterError
from backchannel.config import config_hash


def test_config_json_round_trip() -> None:
    config = FeatureConfig(f0_min=75.0, mel_scale="htk", n_mels=26)
    again = FeatureConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config and config_hash(again) == config_hash(config)
    assert config_hash(FeatureConfig()) != config_hash(config)


def test_defaults_are_the_papers() -> None:
    c = FeatureConfig()
    assert (c.sample_rate, c.hop_length, c.frame_length, c.n_mfcc, c.window_frames) == (16000, 400, 640, 13, 40)
    assert (c.n_frame_features, c.n_state_features, c.step_seconds) == (19, 209, 0.025)
    assert c.f0_min <= 60 and c.f0_max >= 600  # wide enough for laughter


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("hop_length", 0, "hop_length=0 must be > 0"),
        ("frame_length", 100, "frame_length=100 must be >= hop_length=400"),
        ("n_mfcc", 50, "n_mfcc=50 must be in 1..n_mels=40"),
        ("mel_fmax", 9000.0, "mel_fmax=9000.0"),
        ("f0_min", 700.0, "f0_max=600.0 must satisfy 0 < f0_min=700.0"),
        ("voicing_threshold", 1.5, "voicing_threshold=1.5 must be in (0, 1)"),
        ("window_frames", 1, "window_frames=1 must be >= 2"),
        ("pitch_decimation", 3, "pitch_decimation=3 must be >= 1, divide hop_length"),
        ("mel_scale", "bark", "mel_scale='bark' must be slaney|htk"),
    ],
)
def test_impossible_values_name_the_field(field: str, value: object, message: str) -> None:
    with pytest.raises(ParameterError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        FeatureConfig(**{field: value})


def test_unknown_or_foreign_config_is_rejected() -> None:
    with pytest.raises(ParameterError, match="no field"):
        FeatureConfig.from_dict({"n_mfcc": 13, "hop": 1})
    with pytest.raises(ParameterError, match="expected a FeatureConfig, found a RewardConfig"):
        FeatureConfig.from_dict({"type": "RewardConfig"})


def test_exported_members() -> None:
    for name in backchannel.__all__:
        assert hasattr(backchannel, name), name
    for name in backchannel.features.__all__:
        assert hasattr(backchannel.features, name), name
    assert set(backchannel.__all__) >= {"FeatureConfig", "StreamingExtractor", "extract_states", "state_names"}
