"""Speech features: 19 frame features per 25 ms step and 209-dim states (11 functionals over 1 s).

A pure functional core (:func:`frame_features`, :func:`window_functionals`) with a batch front
(:func:`extract_states`, :func:`extract_file`) and a thin streaming wrapper
(:class:`StreamingExtractor`) that computes the same numbers chunk by chunk; many streams in lock
step as the rows of one :class:`BatchStreamingExtractor`, a stream's :class:`StreamState` moving
between the two.
"""

from backchannel.features._audio import Audio, check_finite, read_audio, resample
from backchannel.features._batch import BatchStreamingExtractor
from backchannel.features._extract import (
    FeatureTable,
    check_output,
    extract_file,
    extract_frames,
    extract_states,
    write_table,
)
from backchannel.features._filters import hz_to_mel, mel_filterbank, mel_to_hz
from backchannel.features._frames import FrameCarry, StreamState, frame_features
from backchannel.features._functionals import STATISTICS, window_functionals
from backchannel.features._names import frame_feature_names, state_names
from backchannel.features._streaming import StreamingExtractor

__all__ = [
    "STATISTICS",
    "Audio",
    "BatchStreamingExtractor",
    "FeatureTable",
    "FrameCarry",
    "StreamState",
    "StreamingExtractor",
    "check_finite",
    "check_output",
    "extract_file",
    "extract_frames",
    "extract_states",
    "frame_feature_names",
    "frame_features",
    "hz_to_mel",
    "mel_filterbank",
    "mel_to_hz",
    "read_audio",
    "resample",
    "state_names",
    "window_functionals",
    "write_table",
]
