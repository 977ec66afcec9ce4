"""Names of the frame features and of the state dimensions, in the order the arrays hold them."""

from __future__ import annotations

from backchannel.config import FeatureConfig
from backchannel.features._functionals import STATISTICS

__all__ = ["frame_feature_names", "state_names"]

_PROSODY = ("intensity", "f0", "confidence", "intensity_delta", "f0_delta", "confidence_delta")


def frame_feature_names(config: FeatureConfig | None = None) -> list[str]:
    """Names of the frame features: ``mfcc0 .. mfcc12``, then the six prosodic ones.

    Examples
    --------
    >>> frame_feature_names()[12:15]
    ['mfcc12', 'intensity', 'f0']
    """
    config = config or FeatureConfig()
    return [f"mfcc{i}" for i in range(config.n_mfcc)] + list(_PROSODY)


def state_names(config: FeatureConfig | None = None) -> list[str]:
    """Names of the state dimensions, feature-major: ``mfcc0.mean``, ``mfcc0.std``, ...

    Examples
    --------
    >>> names = state_names()
    >>> len(names), names[0], names[-1]
    (209, 'mfcc0.mean', 'confidence_delta.iqr')
    """
    return [f"{feature}.{stat}" for feature in frame_feature_names(config) for stat in STATISTICS]
