"""The simulated world's dynamics, one 25 ms step at a time, for many dialogs at once (vectorised).

Each row of the arrays is one dialog with two persons (columns 0 and 1). Every row draws its random
numbers from its own generator in fixed blocks, so a row's history depends only on its own seed,
never on how many rows run beside it: a corpus is the same whatever the worker count, and a dialog
re-run alone retraces the recorded one exactly.

A person may be *controlled* (an agent's laugh decisions drive their laughs) or follow the recorded
behaviour model (laughs at some opportunities, late at others, now and then spontaneously).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from backchannel.actions import ACTION_KINDS
from backchannel.errors import ParameterError
from backchannel.reward import CE_KINDS, MUTUAL_KINDS
from backchannel.sim._config import SimConfig

__all__ = ["EventLog", "PersonParams", "StepOut", "World", "behavior_laugh_propensity", "response_hazard"]

_BLOCK = 256  # steps of random numbers drawn at a time per row
_K = 24  # uniforms per row per step

# columns of the per-step uniforms
(U_TURN, U_LEN, U_HUMOR, U_RESIDUE, U_SWITCH, U_GAP, U_PLAN, U_LATE, U_WHEN, U_LLEN) = range(10)
U_NOD, U_SHAKE, U_SMILE, U_BC, U_GAZE, U_SPONT = 11, 13, 15, 17, 19, 21  # two columns each (persons 0 and 1)
U_PAUSE = 10  # a plain turn's internal pause: whether and where (used only by the world of several kinds)
_KIND = {kind: k for k, kind in enumerate(CE_KINDS)}
# the codes of the backchannel kinds (their place in backchannel.actions.ACTION_KINDS + 1; 0 is none)
WORLD_CODE = {kind: i + 1 for i, kind in enumerate(ACTION_KINDS)}
LAUGH, NOD, SHAKE, SMILE, VERBAL = (WORLD_CODE[k] for k in ("laugh", "nod", "head_shake", "smile", "verbal"))
_SHARED = ("_hazard", "_kind_hazard")  # arrays every row shares (of any length, the row count included)
_PRIORITY = (LAUGH, VERBAL, SHAKE, NOD, SMILE)  # what a person "does" when several bouts overlap
_LISTENER_KINDS = (("nod", 0.5), ("head_shake", 0.6), ("smile", 1.5), ("backchannel", 0.4))  # and their lengths (s)
_MUTUAL = [_KIND[k] for k in MUTUAL_KINDS]  # counted once per step, though they stand in both persons' columns
_SINGLE = [_KIND[k] for k in CE_KINDS if k not in MUTUAL_KINDS]


def response_hazard(config: SimConfig) -> np.ndarray:
    """P(a person starts laughing k steps after the partner's opportunity opened | not yet since), k = 0..K-1.

    The recorded behaviour answers an opportunity with probability ``hit_prob``: in time (uniformly in
    the first 70 % of the window) or, with probability ``late_prob``, late (0.2 to 2 s after the window
    closes, out of place). As a per-step hazard :math:`h_k = p f_k / (1 - p F_{k-1})` with :math:`f` the
    pmf of the answer's offset, so a person's onset propensity at every step is known exactly (the
    oracle behaviour propensity of ``evaluate``).
    """
    c = config
    window = c.steps(c.opportunity_s)
    early = max(1, int(0.7 * window))
    late_lo, late_hi = window + c.steps(0.2), window + c.steps(2.0)
    f = np.zeros(late_hi + 1)
    f[:early] += (1 - c.late_prob) / early
    f[late_lo : late_hi + 1] += c.late_prob / (late_hi - late_lo + 1)
    before = np.concatenate([[0.0], np.cumsum(f)[:-1]])
    return np.asarray(np.clip(c.hit_prob * f / np.maximum(1 - c.hit_prob * before, 1e-12), 0.0, 1.0))


@dataclass(frozen=True)
class PersonParams:
    """A simulated person: a voice and a personality baseline."""

    f0: float
    """Hz, the voice's mean pitch"""
    formants: tuple[float, float, float]
    """Hz, the vocal tract's three resonances"""
    baseline: float
    """engagement the person relaxes to"""
    talkativeness: float = 1.0
    """factor on turn length"""


@dataclass
class EventLog:
    """Events and hidden traces of each row, for writing a corpus (not needed for rollouts)."""

    events: list[list[tuple[int, str, int, int]]] = field(default_factory=list)
    """per row: (person, kind, start step, end step)"""
    opportunities: list[list[tuple[int, int, int, bool]]] = field(default_factory=list)
    """per row: (owner, start step, end step, hit)"""
    engagement: list[list[np.ndarray]] = field(default_factory=list)
    """per row: one (2,) array of engagement per step"""
    cue: list[list[np.ndarray]] = field(default_factory=list)
    """per row: one (2,) array of cue strength per step (1 = full cue, the residue after it)"""
    ce: list[list[int]] = field(default_factory=list)
    """per row: connection events per step"""


@dataclass
class StepOut:
    """What one step produced, per row."""

    ce: np.ndarray  # (N,) int: connection events at this step (both persons' backchannels, mutual ones once)
    events: np.ndarray  # (N, len(CE_KINDS), 2) int: each kind's events of each person (a mutual kind in both)
    speaking: np.ndarray  # (N, 2) bool
    laughing: np.ndarray  # (N, 2) bool
    backchannel: np.ndarray  # (N, 2) bool, a verbal "mm-hmm"
    cue: np.ndarray  # (N, 2) float: the humour cue in this person's voice (0 none, 1 full)
    opportunity: np.ndarray  # (N, 2) bool: a laugh by the partner is welcome now (owner's window)
    engagement: np.ndarray  # (N, 2) float
    doing: np.ndarray | None = None
    """(N, 2) int: the backchannel code each person performs now (WORLD_CODE; the first of _PRIORITY
    when bouts overlap), in the world of several kinds; None in the laugh world"""
    opening: np.ndarray | None = None
    """(N, 2) int: the kind (WORLD_CODE) of the owner's opening now, 0 none (several kinds only)"""


class World:
    """N simulated dialogs advancing in lock step.

    Parameters
    ----------
    config : SimConfig
    persons : list of (PersonParams, PersonParams), one pair per row
    seeds : list of int or numpy SeedSequence, one per row
    controlled : (N, 2) bool, optional
        Persons whose laughs come from :meth:`step`'s ``actions`` instead of the behaviour model.
    log : bool
        Keep an :class:`EventLog` (for writing a corpus).
    """

    def __init__(
        self,
        config: SimConfig,
        persons: list[tuple[PersonParams, PersonParams]],
        seeds: Sequence[np.random.SeedSequence | int],
        *,
        controlled: np.ndarray | None = None,
        log: bool = False,
    ) -> None:
        self.c = config
        n = len(persons)
        self.n = n
        self.persons = persons
        self.generators = [np.random.default_rng(s) for s in seeds]
        self.controlled = np.zeros((n, 2), bool) if controlled is None else np.asarray(controlled, bool)
        c = config
        self.dt = c.step_s
        self.t = np.zeros(n, np.int64)
        self.baseline = np.array([[p.baseline for p in pair] for pair in persons])
        self.talk = np.array([[p.talkativeness for p in pair] for pair in persons])
        self.E = self.baseline.copy()
        self.A = np.zeros((n, 2))
        self.speaking = np.zeros((n, 2), bool)
        self.turn_start = np.zeros((n, 2), np.int64)
        self.turn_end = np.full((n, 2), -(10**9), np.int64)
        self.humor = np.zeros((n, 2), bool)
        self.cue_end = np.zeros((n, 2), np.int64)
        self.residue = np.zeros((n, 2))
        self.next_start = np.full(n, c.steps(0.5), np.int64)
        self.next_speaker = np.zeros(n, np.int64)
        self.last_turn_by = np.full(n, -1, np.int64)
        self.opp_start = np.full((n, 2), -1, np.int64)
        self.opp_end = np.full((n, 2), -1, np.int64)
        self.opp_hit = np.zeros((n, 2), bool)
        self.opp_open = np.full((n, 2), -(10**9), np.int64)  # step each person's latest opportunity opened
        self.responded = np.ones((n, 2), bool)  # the person laughed since the partner's latest opportunity
        self._hazard = response_hazard(config)
        self.laugh_until = np.zeros((n, 2), np.int64)
        self.laughing = np.zeros((n, 2), bool)
        self.laugh_end = np.full((n, 2), -(10**9), np.int64)  # step the person's last laugh ended
        self.nod_until = np.zeros((n, 2), np.int64)
        self.shake_until = np.zeros((n, 2), np.int64)
        self.smile_until = np.zeros((n, 2), np.int64)
        self.bc_until = np.zeros((n, 2), np.int64)
        self.gaze = np.zeros((n, 2), bool)
        # the world of several kinds: negative statements, turn-internal pauses, openings per kind
        self.negative = np.zeros((n, 2), bool)
        self.pause_start = np.full((n, 2), -1, np.int64)
        self.pause_end = np.full((n, 2), -1, np.int64)
        self.open_kind = np.zeros((n, 2), np.int64)
        self.open_start = np.full((n, 2), -1, np.int64)
        self.open_end = np.full((n, 2), -1, np.int64)
        self.open_hit = np.zeros((n, 2), bool)
        self.kind_responded = np.ones((n, 2), bool)  # the person answered the partner's latest opening
        self.last_code = np.zeros(n, np.int64)  # the controlled person's action at the last step
        self._kind_hazard = _opening_hazard(config)
        self._u = np.empty((n, _BLOCK, _K), np.float64)
        self._u_at = np.full(n, -1, np.int64)  # first step of each row's current block
        self.log = EventLog() if log else None
        if self.log is not None:
            for per_row in vars(self.log).values():
                per_row.extend([] for _ in range(n))
        self._open: dict[tuple[int, int, str], int] = {}  # (row, person, kind) -> start step

    @property
    def multi(self) -> bool:
        """The world of several backchannel kinds (``SimConfig.kinds``)."""
        return self.c.multi

    # -------------------------------------------------------------------------------- plumbing

    def _uniforms(self) -> np.ndarray:
        """(N, K) uniforms for this step, from each row's own generator in fixed blocks."""
        block = self.t // _BLOCK
        stale = np.flatnonzero(self._u_at != block)
        for i in stale:
            self._u[i] = self.generators[i].random((_BLOCK, _K))
            self._u_at[i] = block[i]
        return self._u[np.arange(self.n), self.t % _BLOCK]

    def reseed(self, rows: np.ndarray, seeds: Sequence[np.random.SeedSequence | int]) -> None:
        """Give ``rows`` new generators from now on (branch rollouts diverge from the recording here)."""
        for i, s in zip(rows, seeds, strict=True):
            self.generators[i] = np.random.default_rng(s)
            # the rest of the current block is redrawn so that the future is the new generator's
            self._u[i] = self.generators[i].random((_BLOCK, _K))
            self._u_at[i] = self.t[i] // _BLOCK

    def copy_rows(self, rows: np.ndarray | list[int]) -> World:
        """A new World whose rows are copies of ``rows`` of this one: states *and* generators, so a
        copy retraces its original exactly until :meth:`reseed`."""
        return World.concat([self], [np.asarray(rows)])

    @staticmethod
    def concat(worlds: list[World], rows: list[np.ndarray] | None = None) -> World:
        """Stack rows of several worlds (all of them, or ``rows[k]`` of ``worlds[k]``) into one."""
        rows = rows or [np.arange(w.n) for w in worlds]
        first = worlds[0]
        new = World.__new__(World)
        new.c, new.dt = first.c, first.dt
        new.n = int(sum(len(r) for r in rows))
        new.persons = [w.persons[i] for w, r in zip(worlds, rows, strict=True) for i in r]
        new.generators = [copy.deepcopy(w.generators[i]) for w, r in zip(worlds, rows, strict=True) for i in r]
        for name, value in vars(first).items():
            if isinstance(value, np.ndarray) and value.shape[:1] == (first.n,):
                setattr(new, name, np.concatenate([getattr(w, name)[r] for w, r in zip(worlds, rows, strict=True)]))
        for name in _SHARED:
            setattr(new, name, getattr(first, name))
        new.log = None
        new._open = {}
        return new

    def fork(self, parents: np.ndarray) -> None:
        """Append one row per entry of ``parents``: a copy of that row (state and generator), in place.

        Rows that have been fed the same actions from the same state are the same row; the truth's
        rollouts are kept as one row until their actions differ, then forked (``sim._truth``).
        """
        if self.log is not None:
            raise ParameterError("World.fork: a world that keeps an event log cannot fork")
        parents = np.asarray(parents, np.int64)
        n = self.n
        for name, value in list(vars(self).items()):
            if name not in _SHARED and isinstance(value, np.ndarray) and value.shape[:1] == (n,):
                setattr(self, name, np.concatenate([value, value[parents]]))
        self.persons = self.persons + [self.persons[i] for i in parents]
        self.generators = self.generators + [copy.deepcopy(self.generators[i]) for i in parents]
        self.n = n + len(parents)

    def _reopen_laugh(self, row: int, person: int) -> None:
        """Continue the person's last laugh: take its logged event back and keep it open."""
        start = int(self.t[row])
        if self.log is not None:
            events = self.log.events[row]
            for k in range(len(events) - 1, -1, -1):
                if events[k][0] == person and events[k][1] == "laugh":
                    start = events.pop(k)[2]
                    break
        self._open[(row, person, "laugh")] = start

    def _emit(
        self, row: int | np.integer, person: int | np.integer, kind: str, start: int | np.integer, end: int | np.integer
    ) -> None:
        if self.log is not None:
            self.log.events[int(row)].append((int(person), kind, int(start), int(end)))

    def _lognormal_steps(self, median_s: np.ndarray, sigma: float, u: np.ndarray) -> np.ndarray:
        z = math.sqrt(2.0) * _erfinv(2 * np.clip(u, 1e-6, 1 - 1e-6) - 1)
        return np.maximum(1, np.round(median_s * np.exp(sigma * z) / self.dt)).astype(np.int64)

    # -------------------------------------------------------------------------------- the step

    def step(self, actions: np.ndarray | None = None) -> StepOut:
        """Advance every row by one step; ``actions[i]`` (world codes) drives row i's controlled person."""
        n, t = self.n, self.t
        u = self._uniforms()
        codes = np.zeros(n, np.int64) if actions is None else np.asarray(actions, np.int64).reshape(n)
        events = np.zeros((n, len(CE_KINDS), 2), np.int64)
        self._end_turns()
        events[:, _KIND["adjacency_pair"], :] += self._start_turns(u)[:, None]
        self._close_opportunities()
        if self.multi:
            self._open_pauses()
        voiced = self.speaking & ~((t[:, None] >= self.pause_start) & (t[:, None] < self.pause_end))
        laughing = self._laughs_now(u, codes, acted=actions is not None)
        events[:, _KIND["laugh"], :] += self._laugh_onsets(laughing)
        self._relax()
        events += self._listener_backchannels(u, codes, self.speaking[:, ::-1] & ~voiced, laughing)
        events[:, _KIND["mutual_gaze"], :] += self._gaze(u)[:, None]
        ce = events[:, _MUTUAL, 0].sum(axis=1) + events[:, _SINGLE, :].sum(axis=(1, 2))
        out = self._out(ce, events, voiced, laughing)
        if self.log is not None:
            for i in range(n):
                self.log.engagement[i].append(self.E[i].astype(np.float32))
                self.log.cue[i].append(out.cue[i].astype(np.float32))
                self.log.ce[i].append(int(ce[i]))
        self.last_code = codes
        self.t = t + 1
        return out

    def _end_turns(self) -> None:
        """Turns that end now: a humorous one opens the partner's laugh opportunity, a plain one (several
        kinds) a nod's or, after a negative statement, a head shake's opening."""
        c, t = self.c, self.t
        ending = self.speaking & (t[:, None] >= self.turn_end)
        for i, p in zip(*np.nonzero(ending), strict=True):
            self.speaking[i, p] = False
            self._emit(i, p, "utterance", self.turn_start[i, p], t[i])
            if self.multi and not self.humor[i, p]:
                self._open_kind(int(i), int(p), SHAKE if self.negative[i, p] else NOD, c.steps(c.opening_s))
                self.negative[i, p] = False
            if self.humor[i, p]:
                self.opp_start[i, p] = t[i]
                self.opp_end[i, p] = t[i] + c.steps(c.opportunity_s)
                self.opp_hit[i, p] = False
                self.opp_open[i, p] = t[i]
                self.responded[i, 1 - p] = False

    def _start_turns(self, u: np.ndarray) -> np.ndarray:
        """Turns that start now; (N,) int: the adjacency pairs they make."""
        pairs = np.zeros(self.n, np.int64)
        for i in np.flatnonzero(self.t >= self.next_start):
            pairs[i] = self._start_turn(int(i), int(self.next_speaker[i]), u[i])
        return pairs

    def _close_opportunities(self) -> None:
        """Opportunities that close now; one left unanswered costs its owner engagement."""
        c, t = self.c, self.t
        closing = (self.opp_end >= 0) & (t[:, None] >= self.opp_end)
        for i, p in zip(*np.nonzero(closing), strict=True):
            if not self.opp_hit[i, p]:
                self.E[i, p] -= c.ignored_loss * self.E[i, p]
            if self.log is not None:
                self.log.opportunities[i].append(
                    (int(p), int(self.opp_start[i, p]), int(self.opp_end[i, p]), bool(self.opp_hit[i, p]))
                )
            self.opp_start[i, p] = self.opp_end[i, p] = -1

    def _open_pauses(self) -> None:
        """Several kinds: a turn-internal pause opens the floor for an "mm-hmm"; openings that end close."""
        c, t = self.c, self.t
        pausing = t[:, None] == self.pause_start
        for i, p in zip(*np.nonzero(pausing & self.speaking), strict=True):
            self._open_kind(int(i), int(p), VERBAL, c.steps(c.pause_s + 0.25))
        closing = (self.open_end >= 0) & (t[:, None] >= self.open_end)
        self.open_kind[closing] = 0
        self.open_start[closing] = self.open_end[closing] = -1

    def _laughs_now(self, u: np.ndarray, codes: np.ndarray, *, acted: bool) -> np.ndarray:
        """(N, 2) who laughs now: controlled persons as their actions say, the others by the behaviour's
        hazard (the response to the partner's latest opportunity and the spontaneous rate)."""
        c, t = self.c, self.t
        merge = c.steps(c.laugh_merge_s)
        spont = c.spontaneous_rate * self.dt
        for p in (0, 1):
            k = t - self.opp_open[:, 1 - p]
            pending = ~self.responded[:, p] & (k >= 0) & (k < len(self._hazard))
            h = np.where(pending, self._hazard[np.clip(k, 0, len(self._hazard) - 1)], 0.0)
            h = 1.0 - (1.0 - h) * (1.0 - spont)
            free = ~self.controlled[:, p] & (t >= self.laugh_until[:, p]) & (t - self.laugh_end[:, p] >= merge)
            go = free & (u[:, U_SPONT + p] < h)
            if go.any():
                drawn = self._lognormal_steps(np.array(c.laugh_median_s), 0.35, u[:, U_LLEN if p == 0 else U_WHEN])
                self.laugh_until[:, p] = np.where(go, t + drawn, self.laugh_until[:, p])
        laughing = t[:, None] < self.laugh_until
        if acted:
            a = codes == LAUGH if self.multi else codes > 0
            laughing = np.where(self.controlled, a[:, None], laughing)
        return laughing

    def _laugh_onsets(self, laughing: np.ndarray) -> np.ndarray:
        """Laughs that start and end now, and what they do to the partner; (N, 2) int: the new laughs.

        A laugh resumed within the merge gap is the same laugh after a breath: no new event, but annoying."""
        c, t = self.c, self.t
        merge = c.steps(c.laugh_merge_s)
        onset = laughing & ~self.laughing
        self.responded |= onset
        new = np.zeros((self.n, 2), np.int64)
        for i, p in zip(*np.nonzero(onset), strict=True):
            q = 1 - p
            if t[i] - self.laugh_end[i, p] < merge:
                self.A[i, q] += 0.5
                self._reopen_laugh(int(i), int(p))
                continue
            new[i, p] = 1
            in_window = self.opp_start[i, q] >= 0 and self.opp_start[i, q] <= t[i] < self.opp_end[i, q]
            if in_window and not self.opp_hit[i, q]:
                self.E[i, q] += c.hit_gain * (1 - self.E[i, q])
                self.opp_hit[i, q] = True
            else:
                self.E[i, q] -= c.out_of_place_loss * self.E[i, q]
            if self.multi and self._negative_now(int(i), int(q)):  # laughing at bad news
                self.E[i, q] -= c.wrong_kind_loss * self.E[i, q]
            self.A[i, q] += 1.0
            self._open[(int(i), int(p), "laugh")] = int(t[i])
        for i, p in zip(*np.nonzero(self.laughing & ~laughing), strict=True):
            self._emit(i, p, "laugh", self._open.pop((int(i), int(p), "laugh"), t[i] - 1), t[i])
            self.laugh_end[i, p] = t[i]
        self.laughing = laughing
        return new

    def _relax(self) -> None:
        """Engagement relaxes to the baseline; annoyance decays and, above its threshold, wears it down."""
        c, dt = self.c, self.dt
        self.E += (self.baseline - self.E) * (dt / c.drift_tau_s)
        self.A *= math.exp(-dt / c.annoyance_tau_s)
        self.E -= c.annoyance_rate * np.maximum(0.0, self.A - c.annoyance_threshold) * dt
        np.clip(self.E, 0.0, 1.0, out=self.E)

    def _listener_backchannels(
        self, u: np.ndarray, codes: np.ndarray, listening: np.ndarray, laughing: np.ndarray
    ) -> np.ndarray:
        """Nods, head shakes, smiles and "mm-hmm"s that start now; (N, len(CE_KINDS), 2) their events.

        A bout lasts its kind's length; in the world of several kinds a controlled person's bout lasts
        while its action does, and every onset acts on the partner (:meth:`_kind_effects`)."""
        c, t = self.c, self.t
        kind_codes = {WORLD_CODE[x] for x in c.kinds}
        events = np.zeros((self.n, len(CE_KINDS), 2), np.int64)
        for p in (0, 1):
            onsets = self._listener_onsets(p, listening[:, p], laughing, u, codes, kind_codes)
            for mask, until, (kind, length) in zip(onsets, self._untils(), _LISTENER_KINDS, strict=True):
                steps = c.steps(length)
                code = WORLD_CODE["verbal" if kind == "backchannel" else kind]
                own = self.controlled[:, p] & (code in kind_codes)
                held = own & (codes == code)
                until[held, p] = t[held] + 1
                fresh = mask & ~own
                until[fresh, p] = t[fresh] + steps
                if self.multi:
                    self._kind_effects(p, mask, code)
                if kind != "backchannel":
                    events[:, _KIND[kind], p] += mask
                for i in np.flatnonzero(mask):
                    self._emit(i, p, kind, t[i], t[i] + steps)
        return events

    def _untils(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The step each person's nod, head shake, smile and "mm-hmm" ends (the order of _LISTENER_KINDS)."""
        return self.nod_until, self.shake_until, self.smile_until, self.bc_until

    def _gaze(self, u: np.ndarray) -> np.ndarray:
        """Gaze toggles; (N,) bool: a mutual-gaze onset, the moment both look at each other."""
        c, t, e = self.c, self.t, self.E
        mutual_before = self.gaze[:, 0] & self.gaze[:, 1]
        for p in (0, 1):
            stop_rate = 1.0 / (c.gaze_on_s + c.gaze_on_gain_s * e[:, p])
            start_rate = 1.0 / np.maximum(0.3, c.gaze_off_s - c.gaze_off_gain_s * e[:, p])
            flip = u[:, U_GAZE + p] < np.where(self.gaze[:, p], stop_rate, start_rate) * self.dt
            for i in np.flatnonzero(flip & self.gaze[:, p]):
                self._emit(i, p, "gaze", self._open.pop((int(i), p, "gaze"), t[i]), t[i])
            for i in np.flatnonzero(flip & ~self.gaze[:, p]):
                self._open[(int(i), p, "gaze")] = int(t[i])
            self.gaze[:, p] ^= flip
        return np.asarray((self.gaze[:, 0] & self.gaze[:, 1]) & ~mutual_before)

    def _out(self, ce: np.ndarray, events: np.ndarray, voiced: np.ndarray, laughing: np.ndarray) -> StepOut:
        """What this step produced: the events, what each person does and the cue in their voice."""
        c, t = self.c, self.t
        cue = np.zeros((self.n, 2))
        for p in (0, 1):
            s = self.speaking[:, p] & self.humor[:, p]
            cue[:, p] = np.where(s & (t < self.cue_end[:, p]), 1.0, np.where(s, self.residue[:, p], 0.0))
            if self.multi:  # a negative statement sounds the other way, all through
                cue[:, p] = np.where(self.speaking[:, p] & self.negative[:, p], -c.negative_cue, cue[:, p])
        doing = opening = None
        if self.multi:
            active = {
                code: t[:, None] < until
                for code, until in zip((NOD, SHAKE, SMILE, VERBAL), self._untils(), strict=True)
            }
            active[LAUGH] = laughing
            doing = np.zeros((self.n, 2), np.int64)
            for code in _PRIORITY[::-1]:
                doing = np.where(active[code], code, doing)
            opening = np.where((self.open_start >= 0) & (t[:, None] >= self.open_start), self.open_kind, 0)
        opportunity = (self.opp_start >= 0) & (t[:, None] >= self.opp_start) & (t[:, None] < self.opp_end)
        return StepOut(
            ce=ce,
            events=events,
            speaking=voiced.copy(),
            laughing=laughing.copy(),
            backchannel=t[:, None] < self.bc_until,
            cue=cue,
            opportunity=opportunity,
            engagement=self.E.copy(),
            doing=doing,
            opening=opening,
        )

    def finish(self) -> None:
        """Close the events still open at the end (turns, laughs, gaze) in the log."""
        if self.log is None:
            return
        for i in range(self.n):
            for p in (0, 1):
                if self.speaking[i, p]:
                    self._emit(i, p, "utterance", self.turn_start[i, p], self.t[i])
        for (i, p, kind), start in list(self._open.items()):
            self._emit(i, p, kind, start, self.t[i])
        self._open.clear()
        for i, p in zip(*np.nonzero(self.opp_start >= 0), strict=True):  # still open at the end
            self.log.opportunities[i].append(
                (int(p), int(self.opp_start[i, p]), int(self.opp_end[i, p]), bool(self.opp_hit[i, p]))
            )

    # -------------------------------------------------------------------------------- helpers

    def _start_turn(self, i: int, p: int, u: np.ndarray) -> int:
        """Person ``p`` of row ``i`` starts a turn; 1 where it answers the partner's (an adjacency pair), else 0."""
        c = self.c
        t = int(self.t[i])
        q = 1 - p
        adjacency = int(self.last_turn_by[i] == q and t - self.turn_end[i, q] <= c.steps(c.adjacency_gap_s))
        e = self.E[i, p]
        median = c.turn_log_median_s * self.talk[i, p] * (1 + c.turn_engagement_gain * (e - 0.5))
        length = int(self._lognormal_steps(np.array(median), c.turn_log_sigma, np.array(u[U_LEN])))
        humor_draw = u[U_HUMOR]
        humorous = humor_draw < c.humor_prob * (0.5 + e)
        if humorous:  # a humorous turn runs on past its cue: the minimum, plus part of a usual turn
            length = c.steps(c.cue_s + c.min_gap_after_cue_s) + length // 2
            self.cue_end[i, p] = t + c.steps(c.cue_s)
            self.residue[i, p] = u[U_RESIDUE] * c.cue_residue_max
        self.pause_start[i, p] = self.pause_end[i, p] = -1
        if self.multi and not humorous:
            self.negative[i, p] = humor_draw < c.humor_prob * (0.5 + e) + c.negative_prob
            pause = u[U_PAUSE] < c.pause_prob
            if pause and not self.negative[i, p] and length * c.step_s >= 3.0:
                where = 0.4 + 0.3 * u[U_PAUSE] / c.pause_prob  # in the middle of the turn
                self.pause_start[i, p] = t + int(where * length)
                self.pause_end[i, p] = self.pause_start[i, p] + c.steps(c.pause_s)
        elif self.multi:
            self.negative[i, p] = False
            # a smile is welcome while the humorous turn is told, and in its laugh opportunity
            self._open_kind(i, p, SMILE, length + c.steps(c.opportunity_s), start=t)
        if self.speaking[i, p]:  # the same person goes on: the previous turn ends here
            self._emit(i, p, "utterance", self.turn_start[i, p], t)
        self.speaking[i, p] = True
        self.humor[i, p] = humorous
        self.turn_start[i, p] = t
        self.turn_end[i, p] = t + length
        self.last_turn_by[i] = p
        nxt = q if u[U_SWITCH] < c.switch_prob else p
        responder_e = self.E[i, nxt]
        z = math.sqrt(2.0) * float(_erfinv(2 * min(max(u[U_GAP], 1e-6), 1 - 1e-6) - 1))
        gap = c.gap_mean_s - c.gap_engagement_gain_s * (responder_e - 0.5) + c.gap_sd_s * z
        if nxt == p:
            gap = max(gap, 0.3)
        gap = max(gap, -0.4 * length * c.step_s)  # overlaps, but never over most of the turn
        self.next_speaker[i] = nxt
        self.next_start[i] = t + length + int(round(gap / c.step_s))
        self.next_start[i] = max(self.next_start[i], t + 1)
        return adjacency

    def _open_kind(self, i: int, p: int, kind: int, steps: int, *, start: int | None = None) -> None:
        """Open person ``p``'s opening of ``kind`` (WORLD_CODE) for ``steps`` from now (or ``start``)."""
        t0 = int(self.t[i]) if start is None else start
        self.open_kind[i, p] = kind
        self.open_start[i, p] = t0
        self.open_end[i, p] = t0 + steps
        self.open_hit[i, p] = False
        self.kind_responded[i, 1 - p] = False

    def _negative_now(self, i: int, q: int) -> bool:
        """Whether ``q`` is telling, or has just told, a negative statement."""
        return bool((self.speaking[i, q] and self.negative[i, q]) or self.open_kind[i, q] == SHAKE)

    def _listener_onsets(
        self, p: int, lp: np.ndarray, laughing: np.ndarray, u: np.ndarray, codes: np.ndarray, kind_codes: set[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Onsets of person ``p``'s nods, shakes, smiles and "mm-hmm"s (``lp``: p listens now).

        The recorded behaviour has spontaneous rates; in the world of several kinds it adds an answer to
        the partner's opening of each kind (:func:`_opening_hazard`), and a controlled person's kinds of
        the world follow its action codes instead (an onset where its code turns to the kind).
        """
        c, dt, t, e = self.c, self.dt, self.t, self.E[:, p]
        q = 1 - p
        if self.multi:
            k = t - self.open_start[:, q]
            live = (self.open_start[:, q] >= 0) & (k >= 0) & (k < len(self._kind_hazard)) & ~self.kind_responded[:, p]
            h = np.where(live, self._kind_hazard[np.clip(k, 0, len(self._kind_hazard) - 1)], 0.0)
            opened = self.open_kind[:, q]

        def rate(spont: np.ndarray, kind: int) -> np.ndarray:
            return 1.0 - (1.0 - spont) * (1.0 - np.where(opened == kind, h, 0.0)) if self.multi else spont

        nod = lp & (t >= self.nod_until[:, p]) & (u[:, U_NOD + p] < rate((c.nod_base + c.nod_gain * e**2) * dt, NOD))
        shake = lp & (t >= self.shake_until[:, p]) & (u[:, U_SHAKE + p] < rate(c.shake_rate * (1.5 - e) * dt, SHAKE))
        smile = (t >= self.smile_until[:, p]) & (
            u[:, U_SMILE + p] < rate((c.smile_base + c.smile_gain * e) * dt, SMILE)
        )
        bc = (
            lp
            & (t >= self.bc_until[:, p])
            & ~laughing[:, p]
            & (u[:, U_BC + p] < rate(c.listener_backchannel_rate * e * dt, VERBAL))
        )
        controlled = self.controlled[:, p]
        out = []
        for mask, kind in ((nod, NOD), (shake, SHAKE), (smile, SMILE), (bc, VERBAL)):
            if kind in kind_codes:  # an onset where the code turns to the kind
                mask = np.where(controlled, (codes == kind) & (self.last_code != kind), mask)
            out.append(np.asarray(mask, bool))
        return out[0], out[1], out[2], out[3]

    def _kind_effects(self, p: int, onset: np.ndarray, kind: int) -> None:
        """What person ``p``'s onsets of ``kind`` do to the partner's engagement (the world of several kinds)."""
        c, t = self.c, self.t
        q = 1 - p
        for i in np.flatnonzero(onset):
            opened = self.open_kind[i, q] if self.open_start[i, q] <= t[i] < self.open_end[i, q] else 0
            fresh = opened != 0 and not self.open_hit[i, q]
            e = self.E[i, q]
            if opened:
                self.kind_responded[i, p] = True
            gain = 0.0
            loss = 0.0
            if kind == NOD:
                gain = c.nod_hit_gain if opened == NOD else c.nod_hit_gain / 2 if opened == VERBAL else 0.0
                loss = c.misplaced_loss if not opened else c.wrong_kind_loss / 2 if opened == SHAKE else 0.0
            elif kind == SHAKE:
                gain = c.shake_hit_gain if opened == SHAKE else 0.0
                loss = 0.0 if opened == SHAKE else c.wrong_kind_loss
            elif kind == VERBAL:
                gain = c.verbal_hit_gain if opened == VERBAL else c.verbal_hit_gain / 2 if opened == NOD else 0.0
                loss = c.misplaced_loss if opened in (0, SHAKE) and self.speaking[i, q] else 0.0
            elif kind == SMILE:
                gain = c.smile_hit_gain if opened == SMILE else 0.0
                loss = c.wrong_kind_loss if self._negative_now(int(i), q) else 0.0
            if fresh and gain > 0:
                self.E[i, q] += gain * (1 - e)
                self.open_hit[i, q] = True
            elif loss > 0:
                self.E[i, q] -= loss * e

    def release(self, person: int) -> None:
        """Hand ``person`` back to the behaviour model in every row (its hazard knows what is pending:
        the partner's latest opportunity and whether the person laughed since)."""
        self.controlled[:, person] = False


def _opening_hazard(config: SimConfig) -> np.ndarray:
    """P(answer k steps into the partner's opening | not yet), k = 0..K-1: the recorded behaviour answers
    an opening of a kind with probability ``kind_hit_prob``, uniformly in its first 70 %."""
    c = config
    early = max(1, int(0.7 * c.steps(c.opening_s)))
    f = np.full(early, c.kind_hit_prob / early)
    before = np.concatenate([[0.0], np.cumsum(f)[:-1]])
    return np.asarray(np.clip(f / np.maximum(1 - before, 1e-12), 0.0, 1.0))


def _erfinv(y: np.ndarray | float) -> np.ndarray:
    """Inverse error function (scipy's), for turning uniforms into normals without another draw."""
    import scipy.special

    return np.asarray(scipy.special.erfinv(y))


def behavior_laugh_propensity(
    config: SimConfig, opportunity_starts: np.ndarray, actions: np.ndarray, *, first_step: int = 0
) -> np.ndarray:
    """The recorded behaviour's true P(laughing at step t | its history), for one agent over one dialog.

    ``opportunity_starts`` are the steps at which the *user's* opportunities opened (the hidden
    truth of the corpus), ``actions`` the agent's logged laughing (rows from ``first_step`` on).
    Inside a laugh: the continuation hazard of the world's log-normal lengths; within the merge gap
    after a laugh: 0; otherwise the response hazard to the latest opportunity (:func:`response_hazard`,
    0 once the agent laughed since it) combined with the spontaneous rate. This is exactly the rule
    the world draws the behaviour's laughs with (the oracle of ``evaluate --behavior oracle``).
    """
    from backchannel.actions import ActionModel, ActionsConfig, gate_trace

    c = config
    model = ActionModel(
        ActionsConfig(lengths="lognormal", median_s=c.laugh_median_s, sigma=0.35, min_gap_s=c.laugh_merge_s), c.step_s
    )
    a = np.asarray(actions, np.uint8)
    n = len(a)
    _, elapsed, silent = gate_trace(a, np.array([n]))
    t = first_step + np.arange(n)
    starts = np.sort(np.asarray(opportunity_starts, np.int64))
    idx = np.searchsorted(starts, t, side="right") - 1
    t0 = np.where(idx >= 0, starts[np.maximum(idx, 0)], -(10**9)) if len(starts) else np.full(n, -(10**9))
    onset_steps = t[(a > 0) & (elapsed == 0)]
    # responded: an onset at a step in [t0, t)
    before = np.searchsorted(onset_steps, t, side="left")
    since = np.searchsorted(onset_steps, t0, side="left")
    responded = before > since
    hazard = response_hazard(c)
    k = t - t0
    pending = ~responded & (k >= 0) & (k < len(hazard))
    h = np.where(pending, hazard[np.clip(k, 0, len(hazard) - 1)], 0.0)
    h = 1.0 - (1.0 - h) * (1.0 - c.spontaneous_rate * c.step_s)
    return np.asarray(model.probabilities(h, (elapsed > 0).astype(np.int64), elapsed, silent)[:, 1])
