"""backchannel: learn when a conversational agent should backchannel, from recorded dialogs.

The public API, box by box (see docs/design.md): configuration and errors, then the feature pipeline.
Later boxes (corpus, sim, dataset, learn, evaluate, report, agent) are imported as subpackages.
"""

from backchannel._version import __version__
from backchannel.config import FeatureConfig
from backchannel.errors import BackchannelError, CheckpointError, DataError, ParameterError
from backchannel.features import (
    StreamingExtractor,
    extract_file,
    extract_frames,
    extract_states,
    frame_feature_names,
    read_audio,
    state_names,
)

__all__ = [
    "BackchannelError",
    "CheckpointError",
    "DataError",
    "FeatureConfig",
    "ParameterError",
    "StreamingExtractor",
    "__version__",
    "extract_file",
    "extract_frames",
    "extract_states",
    "frame_feature_names",
    "read_audio",
    "state_names",
]
