"""What is in a corpus: counts, hours, events per speaker, laugh steps, connection events, problems.

It also says, per backchannel kind the policy can act with (:data:`ACTION_KINDS`), what the corpus
offers to learn that action from: how many bouts, from how many speakers, how long, and whether the
speaker was listening or speaking when each began, with a verdict (:func:`action_verdict`).

The summary has a stable, documented schema (``docs/corpus-format.md``, "inspect --json"), named and
versioned in its ``schema`` field; fields are only ever added.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from backchannel.actions import ACTION_KINDS as KIND_NAMES
from backchannel.actions import CORPUS_EVENT, step_span
from backchannel.corpus._model import EVENT_KINDS, Corpus, Dialog, EventKind, Speaker
from backchannel.reward import CE_KINDS as CONNECTION_EVENT_KINDS  # the reward's connection events

__all__ = [
    "ABSENT",
    "ACTION_EVENT_KIND",
    "ACTION_KINDS",
    "CONNECTION_EVENT_KINDS",
    "LEARNABLE",
    "LEARNABLE_MIN_BOUTS",
    "LEARNABLE_MIN_SPEAKERS",
    "SCHEMA",
    "TOO_FEW",
    "action_verdict",
    "format_summary",
    "laugh_steps",
    "summarize",
]

SCHEMA = "backchannel.corpus.inspect/1"
STEP_S = 0.025

ACTION_EVENT_KIND: Mapping[str, EventKind] = MappingProxyType(CORPUS_EVENT)
"""The policy's backchannel action kinds and the corpus event kind each is learned from. ``verbal`` is the
corpus's ``backchannel`` event: a short verbal backchannel ("mm-hmm", "yeah") the readers find with their
lexicon; the other kinds have the same name in both."""
ACTION_KINDS: tuple[str, ...] = KIND_NAMES
"""The action kinds (:data:`backchannel.actions.ACTION_KINDS`), in the order ``inspect`` reports them."""

LEARNABLE_MIN_BOUTS = 20
"""Fewest bouts of a kind for it to be ``learnable``: below this there are too few onsets to fit when an
action starts, let alone check it on held-out dialogs."""
LEARNABLE_MIN_SPEAKERS = 2
"""Fewest distinct speakers with a bout for a kind to be ``learnable``: one person's habit is not a
listener's behaviour, and leave-one-speaker-out evaluation needs another speaker to test on."""
LEARNABLE = "learnable"
"""Verdict: at least :data:`LEARNABLE_MIN_BOUTS` bouts from at least :data:`LEARNABLE_MIN_SPEAKERS` speakers."""
TOO_FEW = "too few"
"""Verdict: some bouts, but fewer bouts or speakers than ``learnable`` needs."""
ABSENT = "absent"
"""Verdict: no bout of the kind in the corpus (the reader or the annotation does not provide it)."""


def laugh_steps(dialog: Dialog, speaker_id: str, *, step_s: float = STEP_S) -> tuple[int, int]:
    """(steps overlapping a laugh of the speaker, steps in the dialog) on the 25 ms grid."""
    n = int(dialog.duration / step_s)
    marked = np.zeros(n, bool)
    for e in dialog.speaker(speaker_id).of("laugh"):
        first, last = step_span(e.start, e.end, step_s, n)
        marked[first:last] = True
    return int(marked.sum()), n


def _ce_present(corpus: Corpus) -> dict[str, int]:
    """Dialogs in which each connection-event kind can be found."""
    counts = dict.fromkeys(CONNECTION_EVENT_KINDS, 0)
    for d in corpus.dialogs:
        a, b = d.speakers
        if a.of("gaze") and b.of("gaze"):
            counts["mutual_gaze"] += 1
        if a.of("utterance") and b.of("utterance"):
            counts["adjacency_pair"] += 1
        for kind in ("laugh", "smile", "nod", "head_shake"):
            if a.of(kind) or b.of(kind):
                counts[kind] += 1
    return counts


def _dialog_entry(d: Dialog) -> dict[str, Any]:
    """One dialog as ``inspect --json`` lists it: where each speaker's audio is, the channel map, counts, problems."""
    entry: dict[str, Any] = {
        "id": d.id,
        "session": d.session,
        "duration_s": round(d.duration, 3),
        "speakers": [
            {
                "id": s.id,
                "audio": str(s.audio.path),
                "channel": s.audio.channel,
                "events": {k: n for k in EVENT_KINDS if (n := len(s.of(k)))},  # type: ignore[arg-type]
            }
            for s in d.speakers
        ],
        "problems": [{"where": p.where, "message": p.message, "severity": p.severity} for p in d.problems],
    }
    # IEMOCAP decides which channel of the stereo wav is which speaker from the audio: say how sure it was
    if "channels" in d.metadata:
        entry["channel_map"] = d.metadata["channels"]
    if "channel_decision" in d.metadata:
        entry["channel_decision"] = d.metadata["channel_decision"]
    return entry


def action_verdict(bouts: int, speakers: int) -> str:
    """Whether an action kind can be learned from ``bouts`` bouts by ``speakers`` distinct speakers.

    :data:`LEARNABLE` with at least :data:`LEARNABLE_MIN_BOUTS` bouts from at least
    :data:`LEARNABLE_MIN_SPEAKERS` speakers, :data:`ABSENT` with none, :data:`TOO_FEW` in between.
    """
    if bouts <= 0:
        return ABSENT
    if bouts >= LEARNABLE_MIN_BOUTS and speakers >= LEARNABLE_MIN_SPEAKERS:
        return LEARNABLE
    return TOO_FEW


def _speech_spans(speaker: Speaker) -> np.ndarray:
    """(start, end) of the speaker's own utterances that are speech, shape (n, 2).

    An utterance with the same start and end as one of the speaker's bouts is that bout, not speech
    around it: IEMOCAP makes an utterance of every timed transcript line, so an "mm-hmm" line is both
    an ``utterance`` and a ``backchannel``, and a ``[LAUGHTER]`` line both an ``utterance`` and a
    ``laugh``. Counting those as speech would put every such bout "while speaking".
    """
    bout_spans = {(e.start, e.end) for e in speaker.events if e.kind in ACTION_EVENT_KIND.values()}
    spans = [(e.start, e.end) for e in speaker.of("utterance") if (e.start, e.end) not in bout_spans]
    return np.asarray(spans, dtype=float).reshape(-1, 2)


def _action_kinds(corpus: Corpus) -> dict[str, dict[str, Any]]:
    """Per action kind (:data:`ACTION_KINDS`), what the corpus offers to learn it from.

    A bout is one event of the kind's corpus event kind (:data:`ACTION_EVENT_KIND`). It is ``speaking``
    when it begins inside one of the same speaker's own speech utterances (``start <= onset < end``, see
    :func:`_speech_spans`), ``listening`` otherwise: the policy decides onsets, so the onset is what says
    in which state the action was chosen. Speakers are counted by id across dialogs, as ``per_speaker``
    counts them. ``median_s`` is ``None`` when there are no bouts.
    """
    lengths: dict[str, list[float]] = {k: [] for k in ACTION_KINDS}
    speakers: dict[str, set[str]] = {k: set() for k in ACTION_KINDS}
    speaking = dict.fromkeys(ACTION_KINDS, 0)
    for d in corpus.dialogs:
        for s in d.speakers:
            spans = _speech_spans(s)
            for kind, event_kind in ACTION_EVENT_KIND.items():
                bouts = s.of(event_kind)
                if not bouts:
                    continue
                speakers[kind].add(s.id)
                lengths[kind] += [e.duration for e in bouts]
                onsets = np.array([e.start for e in bouts])[:, None]
                inside = (spans[:, 0] <= onsets) & (onsets < spans[:, 1])
                speaking[kind] += int(inside.any(axis=1).sum())
    out: dict[str, dict[str, Any]] = {}
    for kind, event_kind in ACTION_EVENT_KIND.items():
        n = len(lengths[kind])
        out[kind] = {
            "event_kind": event_kind,
            "bouts": n,
            "speakers": len(speakers[kind]),
            "seconds": round(float(sum(lengths[kind])), 3),
            "median_s": round(float(np.median(lengths[kind])), 3) if n else None,
            "listening": n - speaking[kind],
            "speaking": speaking[kind],
            "verdict": action_verdict(n, len(speakers[kind])),
        }
    return out


def summarize(corpus: Corpus) -> dict[str, Any]:
    """The inspect summary as a JSON-ready dict (schema :data:`SCHEMA`)."""
    per_speaker: dict[str, dict[str, Any]] = {}
    seconds = 0.0
    laugh_total = [0, 0]
    untimed = 0
    for d in corpus.dialogs:
        seconds += d.duration
        for s in d.speakers:
            entry = per_speaker.setdefault(
                s.id,
                {
                    "dialogs": 0,
                    "sessions": [],
                    "events": {k: {"count": 0, "seconds": 0.0} for k in EVENT_KINDS},
                    "laugh_steps": 0,
                    "steps": 0,
                    "untimed_lines": 0,
                },
            )
            entry["dialogs"] += 1
            if d.session not in entry["sessions"]:
                entry["sessions"].append(d.session)
            for e in s.events:
                entry["events"][e.kind]["count"] += 1
                entry["events"][e.kind]["seconds"] += e.duration
            hit, n = laugh_steps(d, s.id)
            entry["laugh_steps"] += hit
            entry["steps"] += n
            entry["untimed_lines"] += len(s.untimed)
            laugh_total[0] += hit
            laugh_total[1] += n
            untimed += len(s.untimed)
    totals = {k: {"count": 0, "seconds": 0.0} for k in EVENT_KINDS}
    for entry in per_speaker.values():
        entry["laugh_step_fraction"] = entry["laugh_steps"] / entry["steps"] if entry["steps"] else 0.0
        for k, v in entry["events"].items():
            v["seconds"] = round(v["seconds"], 3)
            totals[k]["count"] += v["count"]
            totals[k]["seconds"] += v["seconds"]
    for v in totals.values():
        v["seconds"] = round(v["seconds"], 3)
    ce = _ce_present(corpus)
    problems = corpus.all_problems()
    return {
        "schema": SCHEMA,
        "name": corpus.name,
        "format": corpus.format,
        "root": str(corpus.root),
        "dialogs": len(corpus.dialogs),
        "sessions": corpus.sessions,
        "speakers": sorted(per_speaker),
        "hours": round(seconds / 3600, 4),
        "events": totals,
        "laugh_step_fraction": laugh_total[0] / laugh_total[1] if laugh_total[1] else 0.0,
        "untimed_lines": untimed,
        "per_speaker": per_speaker,
        "connection_events": {
            "dialogs_with": ce,
            "present": [k for k, v in ce.items() if v],
            "missing": [k for k, v in ce.items() if not v],
        },
        "action_kinds": _action_kinds(corpus),
        "problems": [{"where": p.where, "message": p.message, "severity": p.severity} for p in problems],
        "per_dialog": [_dialog_entry(d) for d in corpus.dialogs],
        "problem_counts": {
            "error": sum(p.severity == "error" for p in problems),
            "warning": sum(p.severity == "warning" for p in problems),
        },
    }


def format_summary(summary: dict[str, Any], *, max_problems: int = 20) -> str:
    """The summary as text for a terminal."""
    lines = [
        f"{summary['name']} ({summary['format']}): {summary['dialogs']} dialogs, {len(summary['sessions'])} sessions, "
        f"{len(summary['speakers'])} speakers, {summary['hours']:.2f} h",
        f"laugh steps (25 ms): {100 * summary['laugh_step_fraction']:.2f} % of speaker-steps; "
        f"untimed lines: {summary['untimed_lines']}",
        f"connection events present: {', '.join(summary['connection_events']['present']) or 'none'}; "
        f"missing: {', '.join(summary['connection_events']['missing']) or 'none'}",
        "",
        f"{'speaker':<14}{'dialogs':>8}" + "".join(f"{k:>20}" for k in EVENT_KINDS) + f"{'laugh %':>9}",
    ]
    for sid, entry in summary["per_speaker"].items():
        cells = "".join(f"{v['count']:>9} / {v['seconds']:>7.1f}s" for v in entry["events"].values())
        lines.append(f"{sid:<14}{entry['dialogs']:>8}{cells}{100 * entry['laugh_step_fraction']:>8.2f}")
    lines += _format_action_kinds(summary.get("action_kinds", {}))
    counts = summary["problem_counts"]
    lines += ["", f"problems: {counts['error']} errors, {counts['warning']} warnings"]
    for p in summary["problems"][:max_problems]:
        lines.append(f"  {p['severity']}: {p['where']}: {p['message']}")
    if len(summary["problems"]) > max_problems:
        lines.append(f"  ... {len(summary['problems']) - max_problems} more (--json lists all)")
    return "\n".join(lines)


def _format_action_kinds(kinds: dict[str, dict[str, Any]]) -> list[str]:
    """One line per action kind (with a blank line and a heading before them); none for a summary without them.

    A summary read back from an older ``--json`` may lack ``action_kinds``: it then prints as it did.
    """
    if not kinds:
        return []
    lines = ["", "as agent actions (bouts, speakers, seconds, median length; onsets while listening / speaking):"]
    for kind, v in kinds.items():
        name = kind if v["event_kind"] == kind else f"{kind} ({v['event_kind']})"
        median = "-" if v["median_s"] is None else f"{v['median_s']:.2f} s"
        lines.append(
            f"  {name:<22}{v['bouts']:>7} bouts{v['speakers']:>5} speakers{v['seconds']:>9.1f} s  median {median:>7}"
            f"{v['listening']:>7} listening{v['speaking']:>7} speaking  {v['verdict']}"
        )
    return lines
