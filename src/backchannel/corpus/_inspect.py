"""What is in a corpus: counts, hours, events per speaker, laugh steps, connection events, problems.

The summary has a stable, documented schema (``docs/corpus-format.md``, "inspect --json"), named and
versioned in its ``schema`` field; fields are only ever added.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from backchannel.corpus._model import EVENT_KINDS, Corpus, Dialog

__all__ = ["CONNECTION_EVENT_KINDS", "SCHEMA", "laugh_steps", "summarize"]

SCHEMA = "backchannel.corpus.inspect/1"
STEP_S = 0.025
CONNECTION_EVENT_KINDS = ("mutual_gaze", "adjacency_pair", "laugh", "smile", "nod", "head_shake")
"""The connection events of the reward (DESIGN.md): mutual facial gaze, adjacency pairs, backchannels."""


def laugh_steps(dialog: Dialog, speaker_id: str, *, step_s: float = STEP_S) -> tuple[int, int]:
    """(steps overlapping a laugh of the speaker, steps in the dialog) on the 25 ms grid."""
    n = int(dialog.duration / step_s)
    marked = np.zeros(n, bool)
    for e in dialog.speaker(speaker_id).of("laugh"):
        a = int(np.floor(e.start / step_s))
        b = int(np.ceil(e.end / step_s)) if e.end > e.start else a + 1
        marked[max(0, a) : min(n, b)] = True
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
    counts = summary["problem_counts"]
    lines += ["", f"problems: {counts['error']} errors, {counts['warning']} warnings"]
    for p in summary["problems"][:max_problems]:
        lines.append(f"  {p['severity']}: {p['where']}: {p['message']}")
    if len(summary["problems"]) > max_problems:
        lines.append(f"  ... {len(summary['problems']) - max_problems} more (--json lists all)")
    return "\n".join(lines)
