"""Actions, connection events and the engagement reward of one trajectory (docs/design.md's definitions).

Connection events (CEs) are points in time: mutual facial gaze onsets, adjacency pairs (a turn that
starts within ``adjacency_gap_s`` of the partner's turn end, overlaps included), and backchannel
onsets (laugh, smile, nod, head shake). The reward at every step is the pace, the number of CEs in a
window of ``window_s`` divided by ``window_s``; the window lies in the future by default.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from backchannel.actions import step_span
from backchannel.corpus import Dialog, Event, Speaker
from backchannel.reward import CE_KINDS, MUTUAL_KINDS, RewardConfig, pace

__all__ = ["CE_KINDS", "RewardConfig", "actions_of", "agent_speaking", "connection_events", "events_per_step", "pace"]


def _merged_onsets(events: Sequence[Event], merge_s: float) -> list[float]:
    """Starts of laughs, a laugh resumed within ``merge_s`` of the previous one's end not counted."""
    onsets = []
    last_end = -math.inf
    for e in sorted(events, key=lambda e: e.start):
        if e.start - last_end >= merge_s - 1e-9:
            onsets.append(e.start)
        last_end = max(last_end, e.end)
    return onsets


def _mutual_gaze_onsets(a: Speaker, b: Speaker) -> list[float]:
    onsets = []
    for x in a.of("gaze"):
        for y in b.of("gaze"):
            start, end = max(x.start, y.start), min(x.end, y.end)
            if end > start:
                onsets.append(start)
    return sorted(set(onsets))


def _adjacency_pairs(a: Speaker, b: Speaker, gap: float) -> list[float]:
    """Turn starts that follow the partner's latest-started turn within ``gap`` of its end."""
    turns = sorted([(e.start, e.end, 0) for e in a.of("utterance")] + [(e.start, e.end, 1) for e in b.of("utterance")])
    out = []
    for (s0, e0, w0), (s1, _, w1) in zip(turns, turns[1:], strict=False):
        del s0
        if w1 != w0 and s1 - e0 <= gap + 1e-9:
            out.append(s1)
    return out


def _person_events(
    dialog: Dialog, *, environment: str, agent: str, config: RewardConfig
) -> dict[str, tuple[list[float], list[float]]]:
    """Per CE kind: the times of the user's and of the agent's events (a mutual kind's in both)."""
    env, ag = dialog.speaker(environment), dialog.speaker(agent)
    out: dict[str, tuple[list[float], list[float]]] = {}
    for kind in CE_KINDS:
        if kind == "mutual_gaze":
            both = _mutual_gaze_onsets(env, ag)
            out[kind] = (both, both)
        elif kind == "adjacency_pair":
            both = _adjacency_pairs(env, ag, config.adjacency_gap_s)
            out[kind] = (both, both)
        elif kind == "laugh":
            out[kind] = tuple(_merged_onsets(s.of("laugh"), config.laugh_merge_s) for s in (env, ag))  # type: ignore[assignment]
        else:
            out[kind] = tuple(sorted(e.start for e in s.of(kind)) for s in (env, ag))  # type: ignore[assignment,arg-type]
    return out


def connection_events(
    dialog: Dialog, *, environment: str, agent: str, config: RewardConfig | None = None
) -> dict[str, list[float]]:
    """Times (seconds) of the connection events of each counted kind in ``dialog``."""
    c = config or RewardConfig()
    out: dict[str, list[float]] = {}
    for kind, (user, partner) in _person_events(dialog, environment=environment, agent=agent, config=c).items():
        if kind not in c.kinds:
            continue
        if kind in MUTUAL_KINDS or c.whose == "environment":
            out[kind] = list(user)
        elif c.whose == "agent":
            out[kind] = list(partner)
        else:
            out[kind] = sorted(user + partner)
    return out


def events_per_step(
    dialog: Dialog, *, environment: str, agent: str, step_s: float, n_steps: int, config: RewardConfig | None = None
) -> np.ndarray:
    """(n_steps, len(CE_KINDS), 2) uint8: every CE kind's count per step, of the user (0) and the agent (1).

    A mutual kind stands in both columns; :func:`backchannel.reward.counted_events` turns this into
    what a :class:`RewardConfig` counts. Stored in the dataset so that estimators can weight each event.
    """
    c = config or RewardConfig()
    out = np.zeros((n_steps, len(CE_KINDS), 2), np.uint8)
    for k, kind in enumerate(CE_KINDS):
        for p, times in enumerate(_person_events(dialog, environment=environment, agent=agent, config=c)[kind]):
            out[:, k, p] = np.minimum(_steps(times, step_s, n_steps), 255)
    return out


def _steps(times: Sequence[float], step_s: float, n_steps: int) -> np.ndarray:
    """CE counts per step (a CE at time x belongs to step floor(x / step_s))."""
    idx = np.floor(np.asarray(times, np.float64) / step_s + 1e-6).astype(np.int64)
    idx = idx[(idx >= 0) & (idx < n_steps)]
    return np.bincount(idx, minlength=n_steps)


def actions_of(speaker: Speaker, *, n_steps: int, step_s: float) -> np.ndarray:
    """1 at every step that the speaker's laugh overlaps, else 0: (n_steps,) uint8."""
    a = np.zeros(n_steps, np.uint8)
    for e in speaker.of("laugh"):
        first, last = step_span(e.start, e.end, step_s, n_steps)
        a[first:last] = 1
    return a


def agent_speaking(speaker: Speaker, *, n_steps: int, step_s: float) -> np.ndarray:
    """(n_steps,) bool: steps inside the speaker's own utterances, not counting an utterance that is itself
    a backchannel or a laugh (IEMOCAP writes an "mm-hmm" line as both an utterance and a backchannel,
    and its listener would otherwise seem to speak)."""
    own = {(e.start, e.end) for kind in ("backchannel", "laugh") for e in speaker.of(kind)}
    out = np.zeros(n_steps, bool)
    for e in speaker.of("utterance"):
        if (e.start, e.end) in own:
            continue
        first = int(math.floor(e.start / step_s + 1e-6))
        last = int(math.ceil(e.end / step_s - 1e-6))
        out[max(0, first) : min(n_steps, max(last, first))] = True
    return out


def ce_per_step(events: dict[str, list[float]], *, step_s: float, n_steps: int) -> np.ndarray:
    """All counted CEs as counts per step."""
    total = np.zeros(n_steps, np.int64)
    for times in events.values():
        total += _steps(times, step_s, n_steps)
    return total
