"""The folder format: ``corpus.toml`` plus one folder per dialog (audio, ``events.csv``, annotations).

Documented in ``docs/corpus-format.md``. The reader validates everything and reports each problem as
``file:line: what``; a broken line or dialog is skipped and the rest is read. The writer is what the
simulator and the tests use: each dialog folder appears atomically, then ``corpus.toml`` is
rewritten atomically, so an interrupted writer leaves a readable corpus of the dialogs it finished.
"""

from __future__ import annotations

import csv
import math
import os
import shutil
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf
import tomli_w

from backchannel._io import atomic_binary, atomic_folder, remove_temporaries
from backchannel.corpus._annotations import TierRule, map_annotations, read_annotation_file
from backchannel.corpus._model import EVENT_KINDS, AudioSource, Corpus, Dialog, Event, Problem, Speaker, sorted_events
from backchannel.errors import DataError

__all__ = [
    "CORPUS_FILE",
    "DialogRecord",
    "EventRecord",
    "FolderCorpusWriter",
    "read_folder_corpus",
    "write_dialog_folder",
]

CORPUS_FILE = "corpus.toml"
FORMAT_NAME = "backchannel-folder"
FORMAT_VERSION = 1
EVENTS_HEADER = ["speaker", "kind", "start", "end", "text"]
DEFAULT_TOLERANCE_S = 0.5


# ---------------------------------------------------------------------------------------- reading


def _load_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"{path}: no such file; a folder corpus needs a {CORPUS_FILE}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: expected TOML ({exc})") from None


def _tier_rules(table: Mapping[str, Any], where: Path) -> list[TierRule]:
    rules = []
    for pattern, spec in table.items():
        if isinstance(spec, str):
            spec = {"kind": spec}
        if not isinstance(spec, Mapping) or "kind" not in spec:
            raise DataError(f"{where}: [tiers] {pattern!r} must be a kind or {{speaker = ..., kind = ...}}")
        rules.append(TierRule(pattern=pattern, kind=str(spec["kind"]), speaker=spec.get("speaker")))
    return rules


def _audio_sources(
    entry: Mapping[str, Any], speakers: Sequence[str], folder: Path, where: str
) -> dict[str, AudioSource]:
    """Per speaker, the file and channel: ``audio = {A = "a.wav"}``, ``audio.A = {file, channel}``,
    or ``audio = "mix.wav"`` with ``channels = {A = 0, B = 1}``."""
    audio = entry.get("audio")
    channels = entry.get("channels", {})
    sources: dict[str, AudioSource] = {}
    given = [*(channels.values() if isinstance(channels, Mapping) else [])]
    if isinstance(audio, Mapping):
        given += [spec["channel"] for spec in audio.values() if isinstance(spec, Mapping) and "channel" in spec]
    for channel in given:
        if isinstance(channel, bool) or not isinstance(channel, int):
            raise DataError(f"{where}: channel = {channel!r}; expected a channel number (0, 1, ...)")
    if isinstance(audio, str):
        if not isinstance(channels, Mapping) or set(channels) != set(speakers):
            raise DataError(f"{where}: audio = {audio!r} is one file; give channels = {{speaker = N}} for {speakers}")
        for s in speakers:
            sources[s] = AudioSource(folder / audio, int(channels[s]))
    elif isinstance(audio, Mapping):
        for s in speakers:
            spec = audio.get(s)
            if isinstance(spec, str):
                sources[s] = AudioSource(folder / spec, int(channels.get(s, 0)))
            elif isinstance(spec, Mapping) and "file" in spec:
                sources[s] = AudioSource(folder / str(spec["file"]), int(spec.get("channel", 0)))
            else:
                raise DataError(f'{where}: no audio for speaker {s!r} (audio.{s} = "file" or {{file, channel}})')
    else:
        raise DataError(f"{where}: audio must be a file name or a table of speaker -> file")
    chosen = set(channels) if isinstance(channels, Mapping) else set()
    if isinstance(audio, Mapping):
        chosen |= {s for s, spec in audio.items() if isinstance(spec, Mapping) and "channel" in spec}
    for s, src in sources.items():
        if not src.path.is_file():
            raise DataError(f"{where}: audio of {s}: no such file {src.path}")
        info = src.info()
        if s not in chosen and info.channels > 1:  # which of its channels is this speaker's is not ours to guess
            raise DataError(
                f"{where}: audio of {s}: {src.path.name} has {info.channels} channels; say which is {s}'s "
                f'(audio.{s} = {{file = "{src.path.name}", channel = N}})'
            )
        if not 0 <= src.channel < info.channels:
            raise DataError(
                f"{where}: audio of {s}: channel {src.channel} of {src.path.name} does not exist "
                f"(it has {info.channels})"
            )
        try:
            src.check()  # a truncated WAV or NaN samples: found here, not as a short or poisoned trajectory
        except DataError as exc:
            raise DataError(f"{where}: audio of {s}: {exc}") from None
    return sources


def _check_span(
    start: float, end: float, duration: float, tolerance: float, where: str
) -> tuple[float, float, Problem | None]:
    """Events must lie inside the audio, within a tolerance: clip a little over, drop far out."""
    if start > duration + tolerance:  # the caller reports it at ``where``
        raise DataError(f"event at {start:.3f} s starts after the audio ends ({duration:.3f} s)")
    if start < -tolerance:
        raise DataError(f"event starts at {start:.3f} s, before the audio")
    if end > duration:
        problem = None
        if end > duration + tolerance:
            problem = Problem(where, f"event ends at {end:.3f} s, after the audio ({duration:.3f} s); clipped")
        return max(0.0, start), duration, problem
    return max(0.0, start), end, None


def _read_events_csv(
    path: Path, speakers: Sequence[str], durations: Mapping[str, float], tolerance: float
) -> tuple[list[tuple[str, Event]], list[Problem]]:
    events: list[tuple[str, Event]] = []
    problems: list[Problem] = []
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        return [], [Problem(str(path), f"expected UTF-8 text ({exc}); file skipped", "error")]
    rows = csv.reader(text.splitlines())
    header = next(rows, None)
    if header is None:
        return [], []
    header = [h.strip().lower() for h in header]
    if header[:4] != EVENTS_HEADER[:4]:
        return [], [
            Problem(f"{path}:1", f"expected the header {','.join(EVENTS_HEADER)}, found {','.join(header)}", "error")
        ]
    for line, row in enumerate(rows, start=2):
        where = f"{path}:{line}"
        if not row or all(not cell.strip() for cell in row):
            continue
        try:
            if len(row) < 4:
                raise DataError(f"expected speaker,kind,start,end[,text], found {','.join(row)!r}")
            speaker, kind = row[0].strip(), row[1].strip()
            if speaker not in speakers:
                raise DataError(f"unknown speaker {speaker!r}; this dialog has {', '.join(speakers)}")
            if kind not in EVENT_KINDS:
                raise DataError(f"unknown event kind {kind!r}; expected one of {', '.join(EVENT_KINDS)}")
            try:
                start, end = float(row[2]), float(row[3] or row[2])
            except ValueError:
                raise DataError(f"expected start and end in seconds, found {row[2]!r}, {row[3]!r}") from None
            if not (math.isfinite(start) and math.isfinite(end)):
                raise DataError(f"times must be finite, found {row[2]!r}, {row[3]!r}")
            if end < start:
                raise DataError(f"end {end} is before start {start}")
            start, end, problem = _check_span(start, end, durations[speaker], tolerance, where)
            if problem:
                problems.append(problem)
            text_value = ",".join(row[4:]) if len(row) > 4 else ""
            events.append((speaker, Event(kind, start, end, where, text=text_value or None)))  # type: ignore[arg-type]
        except DataError as exc:
            problems.append(Problem(where, f"{exc}; line skipped", "error"))
    return events, problems


def _read_dialog(
    root: Path, dialog_id: str, entry: Mapping[str, Any], rules: Sequence[TierRule], tolerance: float
) -> Dialog:
    where = f"{root / CORPUS_FILE}: [dialogs.{dialog_id}]"
    folder = root / str(entry.get("folder", dialog_id))
    if not folder.is_dir():
        raise DataError(f"{where}: no dialog folder {folder}")
    speakers = entry.get("speakers")
    if not isinstance(speakers, list) or len(speakers) != 2 or not all(isinstance(s, str) for s in speakers):
        raise DataError(f"{where}: speakers must be a list of two speaker ids, found {speakers!r}")
    session = str(entry.get("session", dialog_id))
    sources = _audio_sources(entry, speakers, folder, where)
    durations = {s: src.duration for s, src in sources.items()}
    problems: list[Problem] = []
    per_speaker: dict[str, list[Event]] = {s: [] for s in speakers}

    events_path = folder / "events.csv"
    if events_path.exists():
        events, found = _read_events_csv(events_path, speakers, durations, tolerance)
        problems += found
        for s, e in events:
            per_speaker[s].append(e)
    for name in entry.get("annotations", []):
        path = folder / str(name)
        try:
            mapped, found = map_annotations(read_annotation_file(path), rules, speakers, path)
        except DataError as exc:  # the message starts with the file, which is already the problem's place
            problems.append(Problem(str(path), f"{str(exc).removeprefix(f'{path}: ')}; file skipped", "error"))
            continue
        problems += found
        for s, kind, a in mapped:
            try:
                start, end, problem = _check_span(a.start, a.end, durations[s], tolerance, a.source)
                per_speaker[s].append(Event(kind, start, end, a.source, label=a.value or None))  # type: ignore[arg-type]
                if problem:
                    problems.append(problem)
            except DataError as exc:
                problems.append(Problem(a.source, f"{exc}; annotation skipped", "error"))
    metadata = dict(entry.get("metadata", {}))
    return Dialog(
        id=dialog_id,
        session=session,
        speakers=(
            Speaker(speakers[0], sources[speakers[0]], sorted_events(per_speaker[speakers[0]])),
            Speaker(speakers[1], sources[speakers[1]], sorted_events(per_speaker[speakers[1]])),
        ),
        metadata=metadata,
        problems=tuple(problems),
    )


def read_folder_corpus(root: str | os.PathLike[str]) -> Corpus:
    """Read a corpus in the folder format; broken dialogs are reported (``Corpus.problems``) and skipped."""
    base = Path(root)
    config = _load_toml(base / CORPUS_FILE)
    where = base / CORPUS_FILE
    fmt = config.get("format", FORMAT_NAME)
    if fmt != FORMAT_NAME:
        raise DataError(f"{where}: format = {fmt!r}; expected {FORMAT_NAME!r}")
    version = config.get("version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise DataError(f"{where}: version = {version!r}; this toolkit reads version {FORMAT_VERSION}")
    rules = _tier_rules(config.get("tiers", {}), where)
    tolerance = config.get("tolerance_s", DEFAULT_TOLERANCE_S)
    if isinstance(tolerance, bool) or not isinstance(tolerance, int | float) or not tolerance >= 0:
        raise DataError(f"{where}: tolerance_s = {tolerance!r}; expected seconds >= 0")
    dialogs_table = config.get("dialogs", {})
    if not isinstance(dialogs_table, Mapping):
        raise DataError(f"{where}: [dialogs] must be a table of dialog id -> entry")
    dialogs: list[Dialog] = []
    problems: list[Problem] = []
    for dialog_id, entry in dialogs_table.items():
        try:
            if not isinstance(entry, Mapping):
                raise DataError(f"{where}: [dialogs.{dialog_id}] must be a table")
            dialogs.append(_read_dialog(base, dialog_id, entry, rules, tolerance))
        except DataError as exc:
            problems.append(Problem(dialog_id, f"{exc}; dialog skipped", "error"))
    return Corpus(
        name=str(config.get("name", base.name)),
        root=base,
        format="folder",
        dialogs=tuple(dialogs),
        problems=tuple(problems),
    )


# ---------------------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class EventRecord:
    """One row of ``events.csv``."""

    speaker: str
    kind: str
    start: float
    end: float
    text: str = ""


@dataclass(frozen=True)
class DialogRecord:
    """A dialog to write: audio per speaker as arrays, and its events."""

    id: str
    session: str
    speakers: tuple[str, str]
    audio: Mapping[str, np.ndarray]  # speaker -> (n_samples,) float32 in [-1, 1]
    sample_rate: int
    events: Sequence[EventRecord] = ()
    stereo: bool = False
    """write one two-channel file (``dialog.wav``, channel map in corpus.toml) instead of one per speaker"""
    metadata: Mapping[str, Any] = field(default_factory=dict)


class FolderCorpusWriter:
    """Write a corpus in the folder format, dialog by dialog, each one atomically.

    Re-opening an existing corpus (``resume=True``) keeps the dialogs already written, so a killed
    generator continues where it stopped; :attr:`written` says which those are.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        name: str,
        tiers: Mapping[str, Any] | None = None,
        metadata: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        resume: bool = False,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            if overwrite:
                shutil.rmtree(self.root)
            elif not (resume and (self.root / CORPUS_FILE).exists()):
                raise DataError(f"{self.root}: exists and is not empty; pass overwrite (or resume a corpus)")
        self.root.mkdir(parents=True, exist_ok=True)
        self._config: dict[str, Any] = {
            "name": name,
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "tolerance_s": DEFAULT_TOLERANCE_S,
            "metadata": dict(metadata or {}),
            "tiers": dict(tiers or {}),
            "dialogs": {},
        }
        if resume and (self.root / CORPUS_FILE).exists():
            self._config["dialogs"] = dict(_load_toml(self.root / CORPUS_FILE).get("dialogs", {}))
            remove_temporaries(self.root)  # of a write that was killed (a dialog folder, corpus.toml)
            for leftover in self.root.glob(".*.*"):  # and those of older versions (no .tmp suffix)
                if leftover.is_dir() and leftover.name[1:].split(".")[0] not in self._config["dialogs"]:
                    shutil.rmtree(leftover, ignore_errors=True)
        self._save()

    @property
    def written(self) -> set[str]:
        """Ids of the dialogs already in the corpus."""
        return set(self._config["dialogs"])

    def _save(self) -> None:
        with atomic_binary(self.root / CORPUS_FILE) as f:
            tomli_w.dump(self._config, f)

    def write(self, record: DialogRecord) -> None:
        """Write one dialog's folder (atomically) and list it in corpus.toml."""
        self.add(record.id, write_dialog_folder(self.root, record))

    def add(self, dialog_id: str, entry: dict[str, Any]) -> None:
        """List a dialog folder already written (by :func:`write_dialog_folder`, perhaps elsewhere)."""
        self._config["dialogs"][dialog_id] = entry
        self._config["dialogs"] = dict(sorted(self._config["dialogs"].items()))
        self._save()


def write_dialog_folder(root: Path, record: DialogRecord) -> dict[str, Any]:
    """Write ``root/<id>/`` (audio, events.csv) atomically; return its corpus.toml entry.

    Safe to call from worker processes: it touches nothing but its own folder.
    """
    entry: dict[str, Any] = {"session": record.session, "speakers": list(record.speakers)}
    with atomic_folder(root / record.id) as tmp:
        if record.stereo:
            data = np.stack([record.audio[s] for s in record.speakers], axis=1)
            sf.write(tmp / "dialog.wav", data, record.sample_rate, subtype="PCM_16")
            entry["audio"] = "dialog.wav"
            entry["channels"] = {s: i for i, s in enumerate(record.speakers)}
        else:
            entry["audio"] = {}
            for s in record.speakers:
                sf.write(tmp / f"{s}.wav", record.audio[s], record.sample_rate, subtype="PCM_16")
                entry["audio"][s] = f"{s}.wav"
        with (tmp / "events.csv").open("w", newline="", encoding="utf-8") as f:
            out = csv.writer(f, lineterminator="\n")
            out.writerow(EVENTS_HEADER)
            for e in sorted(record.events, key=lambda e: (e.start, e.end, e.speaker, e.kind)):
                out.writerow([e.speaker, e.kind, f"{e.start:.6f}", f"{e.end:.6f}", e.text])
        if record.metadata:
            entry["metadata"] = dict(record.metadata)
    return entry
