"""User annotations laid over a corpus: gaze, smiles, extra laughs, from events.csv or ELAN/TextGrid files.

IEMOCAP has no gaze and no smiles; a user who annotated them keeps one file per dialog in a folder
(``<dialog>.csv`` in the events.csv format, or ``<dialog>.eaf`` / ``<dialog>.TextGrid`` with a
``tiers.toml`` holding a ``[tiers]`` table as in corpus.toml). A speaker may be named by its id or by
any unique ending of it (``F`` for ``Ses01_F``).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

from backchannel.corpus._annotations import TierRule, map_annotations, read_annotation_file
from backchannel.corpus._folder import _check_span, _read_events_csv
from backchannel.corpus._model import Corpus, Dialog, Event, Problem, Speaker, sorted_events
from backchannel.errors import DataError

__all__ = ["overlay_annotations"]


def _alias_map(dialog: Dialog) -> dict[str, str]:
    """Speaker id and every unique ending of it after a separator -> the id."""
    out: dict[str, str] = {}
    for s in dialog.speakers:
        out[s.id] = s.id
        for sep in ("_", "-", "."):
            if sep in s.id:
                tail = s.id.rsplit(sep, 1)[1]
                if all(not other.id.endswith(sep + tail) for other in dialog.speakers if other is not s):
                    out[tail] = s.id
    return out


def _rules(folder: Path) -> list[TierRule]:
    path = folder / "tiers.toml"
    if not path.exists():
        return []
    try:
        table = tomllib.loads(path.read_text()).get("tiers", {})
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{path}: expected TOML with a [tiers] table ({exc})") from None
    return [
        TierRule(
            pattern=k,
            kind=str(v["kind"] if isinstance(v, dict) else v),
            speaker=v.get("speaker") if isinstance(v, dict) else None,
        )
        for k, v in table.items()
    ]


def overlay_annotations(corpus: Corpus, folder: str | Path, *, tolerance_s: float = 0.5) -> Corpus:
    """A new corpus with the annotations of ``folder`` added to the dialogs they name."""
    base = Path(folder)
    if not base.is_dir():
        raise DataError(f"{base}: no such overlay folder")
    rules = _rules(base)
    known = {d.id for d in corpus.dialogs}
    problems = list(corpus.problems)
    for path in sorted(base.iterdir()):
        if path.name.startswith(".") or path.name == "tiers.toml":
            continue
        if path.stem not in known:
            problems.append(Problem(str(path), f"names no dialog of the corpus ({path.stem!r}); ignored"))
    dialogs = []
    for dialog in corpus.dialogs:
        aliases = _alias_map(dialog)
        added: dict[str, list[Event]] = {s.id: [] for s in dialog.speakers}
        found: list[Problem] = []
        durations = {s.id: s.audio.duration for s in dialog.speakers}
        csv_path = base / f"{dialog.id}.csv"
        if csv_path.exists():
            alias_durations = {a: durations[i] for a, i in aliases.items()}
            events, more = _read_events_csv(csv_path, list(aliases), alias_durations, tolerance_s)
            found += more
            for alias, e in events:
                added[aliases[alias]].append(e)
        for suffix in (".eaf", ".TextGrid", ".textgrid"):
            path = base / f"{dialog.id}{suffix}"
            if not path.exists():
                continue
            try:
                mapped, more = map_annotations(read_annotation_file(path), rules, list(aliases), path)
            except DataError as exc:
                found.append(Problem(str(path), f"{exc}; file skipped", "error"))
                continue
            found += more
            for alias, kind, a in mapped:
                sid = aliases[alias]
                try:
                    start, end, problem = _check_span(a.start, a.end, durations[sid], tolerance_s, a.source)
                except DataError as exc:
                    found.append(Problem(a.source, f"{exc}; annotation skipped", "error"))
                    continue
                if problem:
                    found.append(problem)
                added[sid].append(Event(kind, start, end, a.source, label=a.value or None))  # type: ignore[arg-type]
        if not any(added.values()) and not found:
            dialogs.append(dialog)
            continue
        speakers = tuple(
            Speaker(s.id, s.audio, sorted_events(list(s.events) + added[s.id]), s.untimed) for s in dialog.speakers
        )
        dialogs.append(
            dataclasses.replace(dialog, speakers=speakers, problems=dialog.problems + tuple(found))  # type: ignore[arg-type]
        )
    return dataclasses.replace(corpus, dialogs=tuple(dialogs), problems=tuple(problems))
