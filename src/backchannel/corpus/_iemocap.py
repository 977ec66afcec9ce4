"""IEMOCAP's own layout (``IEMOCAP_full_release/Session1..5``), read as the shared ``iemocap.md`` specifies.

Per dialog (``SessionN/dialog/wav/<dialog>.wav``, names starting with ``.`` skipped):

- speakers ``Ses0N_F`` and ``Ses0N_M``; the session (``Session N``) is the fold unit; the letter
  after the session number is the marker wearer;
- utterances from ``dialog/transcriptions``: timed lines (``XX`` lines kept, they are backchannels),
  untimed lines kept as untimed and reported, starts sorted, overlaps kept, an end before its start
  swapped and reported;
- laughs from the ``++LAUGHTER++`` rows of ``sentences/ForcedAlignment/<dialog>/<utt>.wdseg``
  (utterance start + frame / 100, the end frame inclusive); where that file is missing, the span
  of a laughter-only utterance; every laugh keeps its source;
- verbal backchannels: short utterances made only of words of a lexicon;
- nods and head shakes of the marker wearer from ``dialog/MOCAP_head`` (the partner has no head data);
- which channel of the stereo dialog wav is which speaker, decided from the data (the energy of each
  channel inside each speaker's solo speech), overridable, and reported;
- emotion labels from ``dialog/EmoEvaluation`` kept as metadata.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from backchannel.corpus._head import HeadGestureConfig, detect_head_gestures
from backchannel.corpus._model import AudioSource, Corpus, Dialog, Event, Problem, Speaker, UntimedLine, sorted_events
from backchannel.errors import DataError

__all__ = ["IemocapConfig", "decide_channels", "find_iemocap_root", "read_iemocap"]

DIALOG_RE = re.compile(r"^Ses0(?P<session>[1-9])(?P<wearer>[FM])_(?:impro\d\d[ab]?|script\d\d_\d[ab]?)$")
TIMED_RE = re.compile(
    r"^(?P<utt>(?P<dlg>\S+)_(?P<spk>[FM])(?P<idx>\d{3}|XX\d+))\s*\[(?P<start>\d+(?:\.\d*)?)-(?P<end>\d+(?:\.\d*)?)\]:\s?(?P<text>.*)$"
)
UNTIMED_RE = re.compile(r"^(?P<spk>[FM]) ?:\s?(?P<text>.*)$")
TAG_RE = re.compile(r"\[[^\]]*\]")
LAUGH_TAG_RE = re.compile(r"\[\s*(?:laughter|laughs?|laughing|chuckles?)\s*\]", re.IGNORECASE)
EMO_RE = re.compile(
    r"^\[(?P<start>\d+(?:\.\d+)?) - (?P<end>\d+(?:\.\d+)?)\]\t(?P<utt>\S+)\t(?P<emo>\w+)\t"
    r"\[(?P<v>[\d.]+), (?P<a>[\d.]+), (?P<d>[\d.]+)\]\s*$"
)

DEFAULT_LEXICON = (
    "uh-huh", "uh huh", "mhm", "mm-hmm", "mm hmm", "mm", "mmm", "hmm", "um-hum", "yeah", "yes", "yep", "yup",
    "okay", "ok", "right", "sure", "oh", "ah", "wow", "really", "i see", "uh", "huh",
)  # fmt: skip


@dataclass(frozen=True)
class IemocapConfig:
    """How the IEMOCAP reader turns the release's files into events."""

    backchannel_lexicon: tuple[str, ...] = DEFAULT_LEXICON
    """an utterance made only of these words (and repeats) is a verbal backchannel"""
    backchannel_max_s: float = 2.0
    """longest utterance that can be a backchannel (IEMOCAP segments are padded)"""
    backchannel_max_words: int = 4
    """most words a backchannel may have"""
    wdseg_offset_frames: int = 0
    """frames added to forced-alignment times (one group uses 2, a "20 ms reported delay")"""
    channel_probe_s: float = 10.0
    """seconds of each speaker's solo speech read to decide the channel map"""
    event_tolerance_s: float = 0.5
    """events may end this far past the end of the audio (clipped); further out they are dropped"""
    head: HeadGestureConfig = field(default_factory=HeadGestureConfig)
    """the nod / head-shake detector"""


@dataclass(frozen=True)
class ChannelDecision:
    """Which channel of a dialog wav holds which speaker, and how sure the data made us."""

    channels: dict[str, int]
    """speaker letter (F/M) -> channel"""
    score: float
    """log energy ratio in favour of the chosen map (0 = no evidence)"""
    probed_s: float
    """seconds of audio read to decide"""
    how: str
    """``data``, ``override``, ``mono`` or ``default``"""


def find_iemocap_root(path: Path) -> Path | None:
    """The ``IEMOCAP_full_release`` folder at or under ``path`` (holding ``Session*/dialog``), or None."""
    for candidate in (path, path / "IEMOCAP_full_release"):
        if candidate.is_dir() and any(
            (p / "dialog").is_dir() for p in candidate.glob("Session*") if not p.name.startswith(".")
        ):
            return candidate
    return None


def _read_lines(path: Path) -> list[str]:
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _solo(mine: Sequence[tuple[float, float]], theirs: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Parts of my intervals that no interval of theirs overlaps."""
    out = []
    for a, b in mine:
        pieces = [(a, b)]
        for c, d in theirs:
            nxt = []
            for x, y in pieces:
                if d <= x or c >= y:
                    nxt.append((x, y))
                else:
                    if c > x:
                        nxt.append((x, c))
                    if d < y:
                        nxt.append((d, y))
            pieces = nxt
        out += [(x, y) for x, y in pieces if y - x >= 0.2]
    return out


def decide_channels(
    wav: Path, intervals: Mapping[str, Sequence[tuple[float, float]]], *, probe_s: float = 10.0
) -> ChannelDecision:
    """Decide from the data which channel of a two-speaker wav is F and which is M.

    Reads only up to ``probe_s`` seconds of each speaker's solo speech (spread over the dialog) and
    compares the two maps by ``log(E[F on its channel] / E[F on the other]) + log(same for M)``.
    """
    info = sf.info(str(wav))
    if info.channels == 1:
        return ChannelDecision({"F": 0, "M": 0}, 0.0, 0.0, "mono")
    solo = {s: _solo(intervals.get(s, []), intervals.get("M" if s == "F" else "F", [])) for s in ("F", "M")}
    energy = {}
    probed = 0.0
    for s in ("F", "M"):
        segments = solo[s]
        total = sum(b - a for a, b in segments)
        if total == 0:
            return ChannelDecision({"F": 0, "M": 1}, 0.0, probed, "default")
        step = max(1, int(np.ceil(total / probe_s)))
        chosen = segments[::step]
        acc = np.zeros(info.channels)
        n = 0
        with sf.SoundFile(str(wav)) as f:
            for a, b in chosen:
                f.seek(int(a * info.samplerate))
                block = f.read(int((b - a) * info.samplerate), dtype="float32", always_2d=True)
                acc += np.sum(block.astype(np.float64) ** 2, axis=0)
                n += block.shape[0]
                probed += block.shape[0] / info.samplerate
        energy[s] = acc / max(n, 1) + 1e-12
    score = float(np.log(energy["F"][0] / energy["F"][1]) + np.log(energy["M"][1] / energy["M"][0]))
    if score >= 0:
        return ChannelDecision({"F": 0, "M": 1}, score, probed, "data")
    return ChannelDecision({"F": 1, "M": 0}, -score, probed, "data")


def _is_backchannel(text: str, duration: float, config: IemocapConfig) -> bool:
    words = re.sub(r"[^a-z' -]", " ", TAG_RE.sub(" ", text).lower()).split()
    if not words or len(words) > config.backchannel_max_words or duration > config.backchannel_max_s:
        return False
    joined = " ".join(words)
    lexicon = sorted(config.backchannel_lexicon, key=len, reverse=True)
    for entry in lexicon:  # multi-word entries first ("uh huh", "i see")
        joined = re.sub(rf"(?<![\w-]){re.escape(entry)}(?![\w-])", " ", joined)
    return not joined.strip()


def _laughter_only(text: str) -> bool:
    return bool(LAUGH_TAG_RE.search(text)) and not re.sub(r"[\W_]+", "", TAG_RE.sub("", text))


@dataclass
class _Utterance:
    utt: str
    speaker: str  # F or M
    start: float
    end: float
    text: str
    source: str
    xx: bool


def _parse_transcription(
    path: Path, dialog_id: str
) -> tuple[list[_Utterance], list[tuple[str, UntimedLine]], list[Problem]]:
    utterances: list[_Utterance] = []
    untimed: list[tuple[str, UntimedLine]] = []
    problems: list[Problem] = []
    for number, raw in enumerate(_read_lines(path), start=1):
        line = raw.rstrip("\n")
        if not line.strip():
            continue
        where = f"{path}:{number}"
        m = TIMED_RE.match(line.strip())
        if m:
            if m.group("dlg") != dialog_id:
                problems.append(
                    Problem(where, f"utterance {m.group('utt')} is not of dialog {dialog_id}; line skipped", "error")
                )
                continue
            start, end = float(m.group("start")), float(m.group("end"))
            if end < start:
                problems.append(Problem(where, f"ends ({end:.4f}) before it starts ({start:.4f}); times swapped"))
                start, end = end, start
            utterances.append(
                _Utterance(
                    m.group("utt"), m.group("spk"), start, end, m.group("text").strip(), where, "XX" in m.group("idx")
                )
            )
            continue
        m = UNTIMED_RE.match(line.strip())
        if m:
            untimed.append((m.group("spk"), UntimedLine(m.group("text").strip(), where)))
            continue
        expected = f"expected '<utt> [start-end]: text' or 'F: text', found {line.strip()[:80]!r}; line skipped"
        problems.append(Problem(where, expected, "error"))
    if untimed:
        problems.append(Problem(str(path), f"{len(untimed)} untimed line(s) kept as untimed (no times to place them)"))
    return sorted(utterances, key=lambda u: (u.start, u.end, u.utt)), untimed, problems


def _parse_wdseg(path: Path, offset_frames: int) -> tuple[list[tuple[float, float, int]], list[Problem]]:
    """``++LAUGHTER++`` spans (utterance-relative seconds, line) of a Sphinx-3 word segmentation."""
    laughs = []
    problems = []
    for number, line in enumerate(_read_lines(path), start=1):
        tokens = line.split()
        if not tokens or tokens[0] == "SFrm" or line.strip().startswith("Total score"):
            continue
        if len(tokens) < 4 or not all(re.fullmatch(r"-?\d+", t) for t in tokens[:3]):
            expected = f"expected 'SFrm EFrm SegAScr Word', found {line.strip()[:60]!r}; row skipped"
            problems.append(Problem(f"{path}:{number}", expected))
            continue
        if re.sub(r"\(\d+\)$", "", tokens[3]).upper() == "++LAUGHTER++":
            first, last = int(tokens[0]) + offset_frames, int(tokens[1]) + offset_frames
            laughs.append((first / 100.0, (last + 1) / 100.0, number))
    return laughs, problems


def _parse_emotions(path: Path, problems: list[Problem]) -> dict[str, dict[str, Any]]:
    """The EmoEvaluation summary of each utterance ({} where the file is missing, which ``problems`` says)."""
    emotions: dict[str, dict[str, Any]] = {}
    if not path.is_file():
        problems.append(Problem(str(path), "no EmoEvaluation file; no emotion labels"))
        return emotions
    for number, line in enumerate(_read_lines(path), start=1):
        if line.startswith("["):
            m = EMO_RE.match(line)
            if m:
                emotions[m.group("utt")] = {
                    "emotion": m.group("emo"),
                    "valence": float(m.group("v")),
                    "activation": float(m.group("a")),
                    "dominance": float(m.group("d")),
                }
            else:
                problems.append(
                    Problem(f"{path}:{number}", f"expected an EmoEvaluation summary line, found {line[:60]!r}")
                )
    return emotions


def _parse_mocap_head(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time, pitch and yaw columns (found by name in the first header line); ``NaN`` stays NaN."""
    with path.open("r", encoding="latin-1") as f:
        header = f.readline().split()
    try:
        columns = (header.index("Time"), header.index("pitch"), header.index("yaw"))
    except ValueError:
        raise DataError(
            f"{path}:1: expected a header with Time, pitch and yaw, found {' '.join(header)[:80]!r}"
        ) from None
    try:
        data = np.loadtxt(path, skiprows=2, usecols=columns, dtype=np.float64, ndmin=2, encoding="latin-1")
    except ValueError as exc:
        raise DataError(f"{path}: expected rows of numbers after 2 header lines ({exc})") from None
    return data[:, 0], data[:, 1], data[:, 2]


@dataclass(frozen=True)
class _DialogFiles:
    """Where one dialog's files are, and what its name and audio say."""

    id: str
    session: str
    """the session number, 1 to 5"""
    wearer: str
    """F or M: the marker wearer"""
    session_dir: Path
    wav: Path
    duration: float
    """seconds of audio"""

    @staticmethod
    def of(session_dir: Path, dialog_id: str) -> _DialogFiles:
        m = DIALOG_RE.match(dialog_id)
        if m is None:
            raise DataError(f"{dialog_id}: not an IEMOCAP dialog name (Ses0N[FM]_impro.. or _script..)")
        wav = session_dir / "dialog" / "wav" / f"{dialog_id}.wav"
        try:
            info = sf.info(str(wav))
        except (sf.SoundFileError, RuntimeError) as exc:
            raise DataError(f"{wav}: unreadable audio ({exc})") from None
        return _DialogFiles(dialog_id, m["session"], m["wearer"], session_dir, wav, info.frames / info.samplerate)

    def file(self, folder: str) -> Path:
        """The dialog's text file in ``dialog/<folder>``."""
        return self.session_dir / "dialog" / folder / f"{self.id}.txt"

    def speaker(self, letter: str) -> str:
        return f"Ses0{self.session}_{letter}"


def _read_dialog(
    session_dir: Path, dialog_id: str, config: IemocapConfig, override: Mapping[str, int] | None
) -> Dialog:
    """One dialog: its speakers' events on their channels, the problems found, the metadata (``iemocap.md``)."""
    files = _DialogFiles.of(session_dir, dialog_id)
    transcript = files.file("transcriptions")
    if not transcript.is_file():
        raise DataError(f"{transcript}: no transcription for this dialog")
    utterances, untimed, problems = _parse_transcription(transcript, dialog_id)
    events, without_alignment = _utterance_events(files, utterances, config, problems)
    if not utterances:
        problems.append(Problem(str(transcript), "no timed utterances", "error"))
    emotions = _parse_emotions(files.file("EmoEvaluation"), problems)
    head = _head_events(files, config, problems)
    events[files.wearer] += head
    decision = _channels(files, events, override, config, problems)
    speakers = [
        Speaker(
            files.speaker(letter),
            AudioSource(files.wav, decision.channels[letter]),
            sorted_events(_within_audio(events[letter], files.duration, config, problems)),
            tuple(u for s, u in untimed if s == letter),
        )
        for letter in ("F", "M")
    ]
    metadata = {
        "marker_wearer": files.speaker(files.wearer),
        "head_data": f"{files.speaker(files.wearer)} only (the partner wore no markers)",
        "head_events": len(head),
        "channels": {files.speaker(s): c for s, c in decision.channels.items()},
        "channel_decision": {
            "how": decision.how,
            "score": round(decision.score, 3),
            "probed_s": round(decision.probed_s, 1),
        },
        "emotions": emotions,
        "xx_utterances": sum(u.xx for u in utterances),
        "untimed_lines": len(untimed),
        "laughs_without_alignment": without_alignment,
    }
    session = f"Session{files.session}"
    return Dialog(dialog_id, session, (speakers[0], speakers[1]), metadata=metadata, problems=tuple(problems))


def _utterance_events(
    files: _DialogFiles, utterances: Sequence[_Utterance], config: IemocapConfig, problems: list[Problem]
) -> tuple[dict[str, list[Event]], int]:
    """Each speaker's utterances, verbal backchannels and laughs; and the laughter tags inside speech that
    no forced alignment places (reported in ``problems``, not counted as laughs)."""
    events: dict[str, list[Event]] = {"F": [], "M": []}
    without_alignment = 0
    for u in utterances:
        mine = events[u.speaker]
        mine.append(Event("utterance", u.start, u.end, u.source, text=u.text, label=u.utt))
        if _is_backchannel(u.text, u.end - u.start, config):
            mine.append(Event("backchannel", u.start, u.end, u.source, text=u.text, label=u.utt))
        wdseg = files.session_dir / "sentences" / "ForcedAlignment" / files.id / f"{u.utt}.wdseg"
        if not u.xx and wdseg.is_file():
            spans, found = _parse_wdseg(wdseg, config.wdseg_offset_frames)
            problems += found
            mine += [Event("laugh", u.start + a, u.start + b, f"{wdseg}:{n}", label=u.utt) for a, b, n in spans]
        elif LAUGH_TAG_RE.search(u.text):
            if _laughter_only(u.text):
                mine.append(Event("laugh", u.start, u.end, u.source, text=u.text, label=u.utt))
            else:
                without_alignment += 1
                message = "laughter tag inside speech but no forced alignment to place it; not counted as a laugh"
                problems.append(Problem(u.source, message))
    return events, without_alignment


def _head_events(files: _DialogFiles, config: IemocapConfig, problems: list[Problem]) -> list[Event]:
    """The marker wearer's nods and head shakes, detected in ``dialog/MOCAP_head``."""
    path = files.file("MOCAP_head")
    if not path.is_file():
        problems.append(Problem(str(path), "no MOCAP_head file; no nods or head shakes"))
        return []
    try:
        gestures = detect_head_gestures(*_parse_mocap_head(path), config.head)
    except DataError as exc:
        problems.append(Problem(str(path), f"{exc}; no nods or head shakes for this dialog", "error"))
        return []
    return [Event(kind, a, b, f"{path}", label="detected") for kind, a, b in gestures]  # type: ignore[arg-type]


def _channels(
    files: _DialogFiles,
    events: Mapping[str, Sequence[Event]],
    override: Mapping[str, int] | None,
    config: IemocapConfig,
    problems: list[Problem],
) -> ChannelDecision:
    """Which channel holds which speaker: ``override``, or decided from the speakers' solo speech."""
    if override is not None:
        return ChannelDecision(dict(override), 0.0, 0.0, "override")
    intervals = {s: [(e.start, e.end) for e in events[s] if e.kind == "utterance"] for s in ("F", "M")}
    decision = decide_channels(files.wav, intervals, probe_s=config.channel_probe_s)
    if decision.how == "mono":
        problems.append(Problem(str(files.wav), "mono dialog wav: both speakers share channel 0"))
    elif decision.how == "default":
        problems.append(Problem(str(files.wav), "no solo speech to decide the channel map; F=0, M=1 assumed"))
    elif decision.score < 1.0:
        problems.append(Problem(str(files.wav), f"channel map uncertain (log energy ratio {decision.score:.2f})"))
    return decision


def _within_audio(
    events: Sequence[Event], duration: float, config: IemocapConfig, problems: list[Problem]
) -> list[Event]:
    """The events clipped to the audio's end; those that start past it (beyond the tolerance) dropped."""
    kept = []
    for e in events:
        if e.start > duration + config.event_tolerance_s:
            message = f"{e.kind} at {e.start:.2f} s starts after the audio ends ({duration:.2f} s); dropped"
            problems.append(Problem(e.source, message, "error"))
        else:
            kept.append(e if e.end <= duration else Event(e.kind, e.start, duration, e.source, e.text, e.label))
    return kept


def read_iemocap(
    path: str | Path,
    *,
    config: IemocapConfig | None = None,
    channel_overrides: Mapping[str, Mapping[str, int]] | None = None,
) -> Corpus:
    """Read ``IEMOCAP_full_release`` (or the folder holding it); a broken dialog is reported and skipped.

    ``channel_overrides`` maps a dialog id to ``{"F": channel, "M": channel}`` where the automatic
    decision must not be used.
    """
    config = config or IemocapConfig()
    root = find_iemocap_root(Path(path))
    if root is None:
        raise DataError(f"{path}: expected IEMOCAP_full_release/ with Session*/dialog/ folders, found none")
    dialogs: list[Dialog] = []
    problems: list[Problem] = []
    sessions = sorted(p for p in root.glob("Session*") if p.is_dir() and not p.name.startswith("."))
    for session_dir in sessions:
        wav_dir = session_dir / "dialog" / "wav"
        if not wav_dir.is_dir():
            problems.append(Problem(str(wav_dir), "no dialog/wav folder; session skipped", "error"))
            continue
        for wav in sorted(wav_dir.glob("*.wav")):
            if wav.name.startswith("."):
                continue
            dialog_id = wav.stem
            try:
                override = (channel_overrides or {}).get(dialog_id)
                dialogs.append(_read_dialog(session_dir, dialog_id, config, override))
            except DataError as exc:
                problems.append(Problem(dialog_id, f"{exc}; dialog skipped", "error"))
    return Corpus(name="IEMOCAP", root=root, format="iemocap", dialogs=tuple(dialogs), problems=tuple(problems))
