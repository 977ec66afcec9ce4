"""Actions, connection events and the engagement reward of one trajectory (DESIGN.md's definitions).

Connection events (CEs) are points in time: mutual facial gaze onsets, adjacency pairs (a turn that
starts within ``adjacency_gap_s`` of the partner's turn end, overlaps included), and backchannel
onsets (laugh, smile, nod, head shake). The reward at every step is the pace, the number of CEs in a
window of ``window_s`` divided by ``window_s``; the window lies in the future by default.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from backchannel.config import config_from_dict, config_to_dict
from backchannel.corpus import Dialog, Event, Speaker
from backchannel.errors import ParameterError

__all__ = ["CE_KINDS", "RewardConfig", "actions_of", "connection_events", "pace"]

CE_KINDS = ("mutual_gaze", "adjacency_pair", "laugh", "smile", "nod", "head_shake")


@dataclass(frozen=True)
class RewardConfig:
    r"""Which connection events count and how they become the reward.

    .. math:: r_t = \frac{|\{\text{CE} \in [t, t + T)\}|}{T} \quad (\text{pace} = 1 / \text{MTBCE})

    References:
        C. Rich et al., "Recognizing engagement in human-robot interaction", HRI 2010.
        N. Hussain et al., ACII 2019 (T = 15 s, both participants' events).
    """

    kinds: tuple[str, ...] = CE_KINDS
    """connection-event kinds that count (any of mutual_gaze, adjacency_pair, laugh, smile, nod, head_shake)"""
    whose: Literal["both", "environment", "agent"] = "both"
    """whose backchannels count (mutual gaze and adjacency pairs belong to both)"""
    adjacency_gap_s: float = 0.5
    """a turn starting at most this long after the partner's turn ends is an adjacency pair"""
    window_s: float = 15.0
    """T, the pace window"""
    alignment: Literal["future", "past", "centered"] = "future"
    """where the window lies: [t, t + T), (t - T, t], or [t - T / 2, t + T / 2)"""
    laugh_merge_s: float = 0.75
    """a laugh starting within this of the same person's previous laugh continues it (one event)"""

    def __post_init__(self) -> None:
        unknown = sorted(set(self.kinds) - set(CE_KINDS))
        if unknown or not self.kinds:
            raise ParameterError(f"RewardConfig.kinds={self.kinds!r}: expected a non-empty subset of {CE_KINDS}")
        if self.whose not in ("both", "environment", "agent"):
            raise ParameterError(f"RewardConfig.whose={self.whose!r} must be both|environment|agent")
        if self.alignment not in ("future", "past", "centered"):
            raise ParameterError(f"RewardConfig.alignment={self.alignment!r} must be future|past|centered")
        if not self.window_s > 0:
            raise ParameterError(f"RewardConfig.window_s={self.window_s!r} must be > 0")
        if self.adjacency_gap_s < 0 or self.laugh_merge_s < 0:
            raise ParameterError("RewardConfig.adjacency_gap_s and laugh_merge_s must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        d = config_to_dict(self)
        d["kinds"] = list(self.kinds)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RewardConfig:
        """Inverse of :meth:`to_dict`."""
        data = dict(data)
        if "kinds" in data:
            data["kinds"] = tuple(data["kinds"])
        return config_from_dict(cls, data)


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


def connection_events(
    dialog: Dialog, *, environment: str, agent: str, config: RewardConfig | None = None
) -> dict[str, list[float]]:
    """Times (seconds) of the connection events of each counted kind in ``dialog``."""
    c = config or RewardConfig()
    env, ag = dialog.speaker(environment), dialog.speaker(agent)
    whose = {"both": (env, ag), "environment": (env,), "agent": (ag,)}[c.whose]
    out: dict[str, list[float]] = {}
    for kind in c.kinds:
        if kind == "mutual_gaze":
            out[kind] = _mutual_gaze_onsets(env, ag)
        elif kind == "adjacency_pair":
            out[kind] = _adjacency_pairs(env, ag, c.adjacency_gap_s)
        elif kind == "laugh":
            out[kind] = sorted(t for s in whose for t in _merged_onsets(s.of("laugh"), c.laugh_merge_s))
        else:
            out[kind] = sorted(e.start for s in whose for e in s.of(kind))  # type: ignore[arg-type]
    return out


def _steps(times: Sequence[float], step_s: float, n_steps: int) -> np.ndarray:
    """CE counts per step (a CE at time x belongs to step floor(x / step_s))."""
    idx = np.floor(np.asarray(times, np.float64) / step_s + 1e-6).astype(np.int64)
    idx = idx[(idx >= 0) & (idx < n_steps)]
    return np.bincount(idx, minlength=n_steps)


def pace(ce_per_step: np.ndarray, *, step_s: float, config: RewardConfig | None = None) -> np.ndarray:
    """The reward at every step from CE counts per step: CEs in the window / its length in seconds.

    Windows are truncated at the ends of the dialog (the count is of what exists; the divisor stays T).
    """
    c = config or RewardConfig()
    n = len(ce_per_step)
    w = max(1, int(round(c.window_s / step_s)))
    cum = np.concatenate([[0], np.cumsum(ce_per_step)])
    t = np.arange(n)
    if c.alignment == "future":
        lo, hi = t, t + w
    elif c.alignment == "past":
        lo, hi = t - w + 1, t + 1
    else:
        lo, hi = t - w // 2, t - w // 2 + w
    lo, hi = np.clip(lo, 0, n), np.clip(hi, 0, n)
    out: np.ndarray = ((cum[hi] - cum[lo]) / c.window_s).astype(np.float32)
    return out


def actions_of(speaker: Speaker, *, n_steps: int, step_s: float) -> np.ndarray:
    """1 at every step that the speaker's laugh overlaps, else 0: (n_steps,) uint8."""
    a = np.zeros(n_steps, np.uint8)
    for e in speaker.of("laugh"):
        first = int(math.floor(e.start / step_s + 1e-6))
        last = int(math.ceil(e.end / step_s - 1e-6)) if e.end > e.start else first + 1
        a[max(0, first) : min(n_steps, max(last, first + 1))] = 1
    return a


def ce_per_step(events: dict[str, list[float]], *, step_s: float, n_steps: int) -> np.ndarray:
    """All counted CEs as counts per step."""
    total = np.zeros(n_steps, np.int64)
    for times in events.values():
        total += _steps(times, step_s, n_steps)
    return total
