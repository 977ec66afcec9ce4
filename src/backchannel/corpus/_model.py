"""The dialog data model: dialogs, speakers, lazily read audio, event tracks, and problems.

Every record is frozen and validated when built. Times are seconds on the dialog's clock (the start
of its audio). Each event keeps where it came from (``file:line``), so any number computed from a
corpus can be traced back to the annotation that produced it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import soundfile as sf

from backchannel._io import check_wav_complete
from backchannel.errors import DataError
from backchannel.features import check_finite, resample

__all__ = ["EVENT_KINDS", "AudioSource", "Corpus", "Dialog", "Event", "EventKind", "Problem", "Speaker", "UntimedLine"]

EventKind = Literal["utterance", "laugh", "smile", "nod", "head_shake", "gaze", "backchannel"]
"""What an event is. ``gaze``: the speaker looks at the partner's face; ``backchannel``: a short
verbal backchannel ("uh-huh", "yeah"); ``utterance``: a (possibly overlapping) turn segment."""

EVENT_KINDS: tuple[str, ...] = get_args(EventKind)


@dataclass(frozen=True)
class Problem:
    """Something wrong in the input, found while reading: the reader reports it and goes on."""

    where: str
    """``file:line``, ``file`` or a dialog id"""
    message: str
    """what was expected, what was found, and what the reader did about it"""
    severity: Literal["warning", "error"] = "warning"
    """``error``: data was dropped (a line, an event, a dialog); ``warning``: read, with a caveat"""

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


@dataclass(frozen=True)
class Event:
    """An interval (or, with ``start == end``, a point) on one speaker's track."""

    kind: EventKind
    start: float
    """seconds"""
    end: float
    """seconds, >= start"""
    source: str
    """``file:line`` it came from"""
    text: str | None = None
    """the words, for utterances and backchannels"""
    label: str | None = None
    """an id from the source (an IEMOCAP utterance id, an ELAN annotation value)"""

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise DataError(
                f"{self.source}: unknown event kind {self.kind!r}; expected one of {', '.join(EVENT_KINDS)}"
            )
        if not (math.isfinite(self.start) and math.isfinite(self.end)):
            raise DataError(f"{self.source}: event times must be finite, found {self.start}..{self.end}")
        if self.end < self.start:
            raise DataError(f"{self.source}: event ends ({self.end:.4f} s) before it starts ({self.start:.4f} s)")

    @property
    def duration(self) -> float:
        """Seconds."""
        return self.end - self.start


@dataclass(frozen=True)
class UntimedLine:
    """A transcript line with no times (IEMOCAP has 152: short backchannels like ``M: Yeah.``)."""

    text: str
    source: str


@dataclass(frozen=True)
class AudioSource:
    """One speaker's channel of an audio file, read only when asked (never a corpus in memory)."""

    path: Path
    channel: int = 0

    def info(self) -> Any:
        """The file's header (rate, frames, channels) without reading samples."""
        try:
            return sf.info(str(self.path))
        except (sf.SoundFileError, RuntimeError) as exc:
            raise DataError(f"{self.path}: expected readable WAV/FLAC audio ({exc})") from None

    @property
    def duration(self) -> float:
        """Seconds, from the header."""
        info = self.info()
        return float(info.frames / info.samplerate)

    def check(self) -> None:
        """A DataError naming the file if its samples cannot be used: a truncated WAV, or NaN/Inf samples.

        Cheap where the format allows: the truncation is read from the header; only files of float
        samples (which alone can hold NaN or Inf) are scanned, block by block, so a corpus of 16-bit
        recordings costs no sample reads.
        """
        check_wav_complete(self.path)
        info = self.info()
        if info.subtype not in ("FLOAT", "DOUBLE"):
            return
        start = 0
        for block in sf.blocks(str(self.path), blocksize=1 << 16, dtype="float32", always_2d=True):
            check_finite(block[:, self.channel], sample_rate=int(info.samplerate), where=str(self.path), offset=start)
            start += block.shape[0]

    def read(self, *, start: float = 0.0, stop: float | None = None, sample_rate: int | None = 16000) -> np.ndarray:
        """Samples of this channel between ``start`` and ``stop`` seconds, float32, resampled.

        Seeks, so a short segment of a long file costs only that segment. A truncated WAV or a NaN
        or infinite sample is a DataError naming the file (never a silently short or poisoned dialog).
        """
        check_wav_complete(self.path)
        info = self.info()
        if self.channel >= info.channels:
            raise DataError(f"{self.path}: channel {self.channel} does not exist; the file has {info.channels}")
        first = max(0, int(round(start * info.samplerate)))
        last = info.frames if stop is None else min(info.frames, int(round(stop * info.samplerate)))
        data, rate = sf.read(str(self.path), start=first, stop=max(first, last), dtype="float32", always_2d=True)
        samples = np.ascontiguousarray(data[:, self.channel])
        check_finite(samples, sample_rate=int(rate), where=str(self.path), offset=first)
        if sample_rate is None or sample_rate == rate:
            return samples
        return resample(samples, source_rate=int(rate), target_rate=sample_rate)


@dataclass(frozen=True)
class Speaker:
    """One participant of a dialog: an id, their audio, and their events sorted by start."""

    id: str
    audio: AudioSource
    events: tuple[Event, ...] = ()
    untimed: tuple[UntimedLine, ...] = ()

    def __post_init__(self) -> None:
        starts = [e.start for e in self.events]
        if starts != sorted(starts):
            raise DataError(f"speaker {self.id}: events must be sorted by start time")

    def of(self, kind: EventKind) -> tuple[Event, ...]:
        """This speaker's events of one kind."""
        return tuple(e for e in self.events if e.kind == kind)


@dataclass(frozen=True)
class Dialog:
    """A recorded conversation of two speakers; ``session`` is the unit of cross-validation folds."""

    id: str
    session: str
    speakers: tuple[Speaker, Speaker]
    metadata: dict[str, Any] = field(default_factory=dict, compare=False)
    """anything else the source carries (IEMOCAP: marker wearer, emotion labels, channel decision)"""
    problems: tuple[Problem, ...] = ()

    def __post_init__(self) -> None:
        if len(self.speakers) != 2:
            raise DataError(f"{self.id}: a dialog needs exactly 2 speakers, found {len(self.speakers)}")
        if self.speakers[0].id == self.speakers[1].id:
            raise DataError(f"{self.id}: the two speakers have the same id {self.speakers[0].id!r}")

    def speaker(self, speaker_id: str) -> Speaker:
        """The speaker with this id."""
        for s in self.speakers:
            if s.id == speaker_id:
                return s
        raise DataError(f"{self.id}: no speaker {speaker_id!r}; it has {self.speakers[0].id}, {self.speakers[1].id}")

    def partner(self, speaker_id: str) -> Speaker:
        """The other speaker."""
        me = self.speaker(speaker_id)
        return self.speakers[1] if me is self.speakers[0] else self.speakers[0]

    @property
    def duration(self) -> float:
        """Seconds: the longer of the two speakers' audio."""
        return max(s.audio.duration for s in self.speakers)


@dataclass(frozen=True)
class Corpus:
    """A set of dialogs read from one place, with everything the reader had to say about it."""

    name: str
    root: Path
    format: str
    """``folder``, ``iemocap`` or ``sim``"""
    dialogs: tuple[Dialog, ...]
    problems: tuple[Problem, ...] = ()
    """corpus-level problems (each dialog also carries its own)"""

    def __iter__(self) -> Iterator[Dialog]:
        return iter(self.dialogs)

    def __len__(self) -> int:
        return len(self.dialogs)

    def dialog(self, dialog_id: str) -> Dialog:
        """The dialog with this id."""
        for d in self.dialogs:
            if d.id == dialog_id:
                return d
        raise DataError(f"{self.root}: no dialog {dialog_id!r} (there are {len(self.dialogs)})")

    @property
    def sessions(self) -> list[str]:
        """Session ids in first-seen order."""
        return list(dict.fromkeys(d.session for d in self.dialogs))

    def all_problems(self) -> list[Problem]:
        """Corpus-level problems, then every dialog's."""
        return list(self.problems) + [p for d in self.dialogs for p in d.problems]


def sorted_events(events: Iterable[Event]) -> tuple[Event, ...]:
    """Events ordered by start, then end, then kind (a stable, total order)."""
    return tuple(sorted(events, key=lambda e: (e.start, e.end, e.kind, e.source)))
