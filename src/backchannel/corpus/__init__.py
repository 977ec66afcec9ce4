"""Corpora of dyadic dialogs: the data model and its readers (IEMOCAP, the folder format, ELAN/TextGrid).

``read_corpus(path)`` reads either format; every problem is reported with its file and line, and a
broken dialog never stops a corpus. ``FolderCorpusWriter`` writes the folder format (the simulator
and the tests use it).
"""

from backchannel.corpus._annotations import TierRule
from backchannel.corpus._folder import (
    CORPUS_FILE,
    DialogRecord,
    EventRecord,
    FolderCorpusWriter,
    read_folder_corpus,
    write_dialog_folder,
)
from backchannel.corpus._head import HeadGestureConfig, detect_head_gestures
from backchannel.corpus._iemocap import IemocapConfig, decide_channels, read_iemocap
from backchannel.corpus._inspect import CONNECTION_EVENT_KINDS, SCHEMA, format_summary, laugh_steps, summarize
from backchannel.corpus._model import (
    EVENT_KINDS,
    AudioSource,
    Corpus,
    Dialog,
    Event,
    EventKind,
    Problem,
    Speaker,
    UntimedLine,
)
from backchannel.corpus._overlay import overlay_annotations
from backchannel.corpus._plot import plot_dialog
from backchannel.corpus._read import detect_format, read_corpus

__all__ = [
    "CONNECTION_EVENT_KINDS",
    "CORPUS_FILE",
    "EVENT_KINDS",
    "SCHEMA",
    "AudioSource",
    "Corpus",
    "Dialog",
    "DialogRecord",
    "Event",
    "EventKind",
    "EventRecord",
    "FolderCorpusWriter",
    "HeadGestureConfig",
    "IemocapConfig",
    "Problem",
    "Speaker",
    "TierRule",
    "UntimedLine",
    "decide_channels",
    "detect_format",
    "detect_head_gestures",
    "format_summary",
    "laugh_steps",
    "overlay_annotations",
    "plot_dialog",
    "read_corpus",
    "read_folder_corpus",
    "read_iemocap",
    "summarize",
    "write_dialog_folder",
]
