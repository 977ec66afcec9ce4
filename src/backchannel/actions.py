r"""The action model: backchannels as a person performs them (pure numpy, low in the order; every box shares it).

An action is ``none`` (code 0) or one of the configured kinds (codes 1..K, in the order of
:attr:`ActionsConfig.actions`); the paper's action set is laughs alone (K = 1), and every laugh
formula here is the one-kind case of the general one.

A person does not laugh (or nod) in 25 ms flickers. Under the default ``bout`` model a policy
decides *onsets*; a bout, once begun, lasts a length drawn from its kind's length distribution,
continued step by step with the discrete hazard of that distribution, and the agent does one thing
at a time: no onset of kind k while any bout lasts or within ``gap_k`` steps after one ended. Kinds
not in :attr:`ActionsConfig.while_speaking` may only start while the agent listens (a nod or an
"mm-hmm" is a listener's response; laughs and smiles co-occur with speech). With the gate's state
(current kind, steps into it, steps since the last bout) the probability of every logged action is
known exactly:

.. math::

    \pi(a_t = j \mid h_t) = \begin{cases}
        S_k(d + 1) / S_k(d) \; [j = k], \; 1 - S_k(d + 1) / S_k(d) \; [j = 0] & \text{in a bout of kind } k
            \text{ for } d \ge 1 \text{ steps} \\
        p_j(s_t)\, \mathbb 1[\text{ready}_j], \; 1 - \sum_k p_k(s_t)\, \mathbb 1[\text{ready}_k] \; [j = 0]
            & \text{otherwise,}
    \end{cases} \qquad S_k(d) = P(\text{length}_k \ge d).

When the target policy and the behaviour propensity use the same length distributions (the agent
speakers' bouts in the training split), their ratio inside a bout is exactly 1 and the importance
weights come from the onset decisions alone. A policy that chooses kind k starts it with the hazard
:math:`\lambda` per ready step (``onset_rate``: a person's laugh comes a few hundred milliseconds
after the moment invites it, not at one exact 25 ms step), and targets explore by mixing:
:math:`p_k = (1 - \varepsilon)\, \lambda\, \mathbb 1[\text{choose } k] + \varepsilon\, h_k`, with
:math:`h_k` the data's onset rate of kind k per ready step, so the policy is the same, exactly known
object in off-policy evaluation, in the simulator's truth and in the live agent. The paper's
per-step policies (``1 - eps`` on the choice at every step, no gate) are the ``step`` model.

The logged actions of a recorded agent come from its events by :func:`logged_actions`: each event
of a configured kind is a bout; a listening-only bout that begins while the agent speaks is not a
backchannel and is dropped; of overlapping bouts (or bouts closer than the later one's gap) the kind
earlier in :attr:`ActionsConfig.priority` is kept whole, so the logged sequence is one the gate can
produce. :class:`Gate` is the vectorised state for acting step by step (``reset(n)``,
``observe(codes)``, :meth:`Gate.probabilities`), :func:`gate_step` one row of it acting on its own
choice (the live agent's stream); :func:`gate_trace` gives the same state for every row of logged
trajectories at once; :func:`draw` turns probabilities into codes.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numba
import numpy as np

from backchannel.config import config_from_dict, config_to_dict
from backchannel.errors import ParameterError, field_error_if

if TYPE_CHECKING:
    from backchannel.corpus._model import EventKind

__all__ = [
    "ACTION_KINDS",
    "CORPUS_EVENT",
    "ActionModel",
    "ActionsConfig",
    "GATE_START",
    "Gate",
    "LaughLengths",
    "bouts",
    "draw",
    "gate_step",
    "gate_trace",
    "logged_actions",
    "lognormal_length_pmf",
    "step_span",
]

ACTION_KINDS = ("laugh", "nod", "head_shake", "smile", "verbal")
"""every backchannel kind a policy can choose"""
CORPUS_EVENT: dict[str, EventKind] = {
    "laugh": "laugh",
    "nod": "nod",
    "head_shake": "head_shake",
    "smile": "smile",
    "verbal": "backchannel",
}
"""the corpus event kind (:mod:`backchannel.corpus`) each action kind is read from"""
KIND_MEDIAN_S = {"laugh": 1.2, "nod": 0.5, "head_shake": 0.6, "smile": 1.5, "verbal": 0.4}
"""prior median length of each kind (the simulated world's lengths; a log-normal prior on the data's)"""
KIND_GAP_S = {"laugh": 0.75, "nod": 0.5, "head_shake": 0.5, "smile": 1.0, "verbal": 0.5}
"""default minimum gap before a bout of each kind (after any bout ended)"""

_NEVER = 1 << 30  # silent steps before the first bout: the gap has long passed
_OLD_NAMES = {"ActionModelConfig", "KindsConfig"}  # the two configs this one merges (their dicts still load)


@dataclass(frozen=True)
class ActionsConfig:
    """Which backchannel kinds a policy chooses among, and how its decisions become a person's actions."""

    actions: tuple[str, ...] = ("laugh",)
    """the kinds, codes 1..K in this order (0 is none); ("laugh",) is the paper's action"""
    model: Literal["bout", "step"] = "bout"
    """bout: decide onsets, bouts of human lengths, a gap after each; step: the paper's per-step choice"""
    min_gap_s: float | tuple[float, ...] = ()
    """no onset of a kind within this long after any bout ended: one value for every kind, one per kind
    (in ``actions`` order), or empty for :data:`KIND_GAP_S` (0.75 s for laughs: one resumed sooner is the same)"""
    lengths: Literal["data", "lognormal"] = "data"
    """bout lengths: the agent speakers' bouts in the training split, or the log-normal prior below"""
    median_s: float | tuple[float, ...] = ()
    """the log-normal prior's median length: one value, one per kind, or empty for :data:`KIND_MEDIAN_S`"""
    sigma: float = 0.35
    """log-normal sigma of log length"""
    prior_laughs: float = 5.0
    """pseudo-bouts of the log-normal added to the data's length histogram (no length gets probability 0)"""
    max_s: float = 10.0
    """longest bout length modelled; longer bouts continue with the last modelled hazard"""
    onset_rate: float = 0.1
    """lambda: P(start now) at a ready step where the policy chooses a kind (0.1: within 0.25 s on average).
    A choice that held at 0.95 for many steps would leave only windows where the data laughed at its very
    first step with any weight; the gentler hazard is also how a person times a laugh"""
    explore: float = 0.05
    """epsilon: at a ready step the target onsets with (1 - eps) x lambda x its choice + eps x the data's onset
    rate; the step model's policies put 1 - eps on the choice at every step (the paper's 0.95)"""
    priority: tuple[str, ...] = ("laugh", "verbal", "head_shake", "nod", "smile")
    """of overlapping logged bouts the kind earlier here is kept (audible before visual, smiles last)"""
    while_speaking: tuple[str, ...] = ("laugh", "smile")
    """kinds that may start while the agent speaks; the others only while it listens"""

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not self.actions or len(set(self.actions)) != len(self.actions):
            raise ParameterError(f"{name}.actions={self.actions!r} must be distinct kinds, at least one")
        for part in ("actions", "priority", "while_speaking"):
            bad = [k for k in getattr(self, part) if k not in ACTION_KINDS]
            if bad:
                raise ParameterError(f"{name}.{part}: unknown kind(s) {bad}; known: {', '.join(ACTION_KINDS)}")
        missing = [k for k in self.actions if k not in self.priority]
        if missing:
            raise ParameterError(f"{name}.priority must rank every action; missing {missing}")
        if self.model not in ("bout", "step"):
            raise ParameterError(f"{name}.model={self.model!r} must be bout|step")
        if self.lengths not in ("data", "lognormal"):
            raise ParameterError(f"{name}.lengths={self.lengths!r} must be data|lognormal")
        for part, positive in (("min_gap_s", False), ("median_s", True)):
            value = self._per_kind(part)
            if any(not (v > 0 if positive else v >= 0) for v in value):
                raise ParameterError(f"{name}.{part}={getattr(self, part)!r} must be {'> 0' if positive else '>= 0'}")
        if not self.prior_laughs >= 0:
            raise ParameterError(f"{name}.prior_laughs={self.prior_laughs!r} must be >= 0")
        for part in ("sigma", "max_s"):
            if not getattr(self, part) > 0:
                raise ParameterError(f"{name}.{part}={getattr(self, part)!r} must be > 0")
        if not 0 < self.onset_rate <= 1:
            raise ParameterError(f"{name}.onset_rate={self.onset_rate!r} must be in (0, 1]")
        if not 0 < self.explore <= 0.5:
            raise ParameterError(f"{name}.explore={self.explore!r} must be in (0, 0.5]")

    def _per_kind(self, part: str) -> tuple[float, ...]:
        """``min_gap_s`` or ``median_s`` as given (one number, one per kind, or empty), stored canonically."""
        raw = getattr(self, part)
        if isinstance(raw, int | float) and not isinstance(raw, bool):
            value: tuple[float, ...] | float = float(raw)
            object.__setattr__(self, part, value)
            return (float(raw),) * len(self.actions)
        if not isinstance(raw, list | tuple) or not all(isinstance(v, int | float) for v in raw):
            raise ParameterError(f"{type(self).__name__}.{part}={raw!r}: expected a number or a list of numbers")
        value = tuple(float(v) for v in raw)
        if value and len(value) != len(self.actions):
            raise ParameterError(
                f"{type(self).__name__}.{part} needs one value per action ({len(self.actions)}), found {len(value)}"
            )
        object.__setattr__(self, part, value)
        return value

    @property
    def multi(self) -> bool:
        """More than the paper's single laugh action."""
        return self.actions != ("laugh",)

    @property
    def names(self) -> tuple[str, ...]:
        """Action names by code: ("none", *actions)."""
        return ("none", *self.actions)

    def gap_s(self, kind: str) -> float:
        """The minimum gap before a bout of ``kind``, in seconds."""
        return _one_of(self.min_gap_s, self.actions.index(kind), KIND_GAP_S[kind])

    def median(self, kind: str) -> float:
        """The prior's median length of ``kind``, in seconds."""
        return _one_of(self.median_s, self.actions.index(kind), KIND_MEDIAN_S[kind])

    def with_kinds(self, kinds: ActionsConfig) -> ActionsConfig:
        """This config with the kinds, their gaps, medians and logging rules of ``kinds`` (a dataset's ``[kinds]``)."""
        parts = ("actions", "priority", "while_speaking", "min_gap_s", "median_s")
        return dataclasses.replace(self, **{p: getattr(kinds, p) for p in parts})

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionsConfig:
        """From :meth:`to_dict`, or from a dict of either config it merges (ActionModelConfig, KindsConfig)."""
        data = dict(data)
        if data.get("type") in _OLD_NAMES:
            data["type"] = cls.__name__
            if "kind" in data:
                data["model"] = data.pop("kind")
        return config_from_dict(cls, data)


def _one_of(value: float | tuple[float, ...], index: int, default: float) -> float:
    if isinstance(value, tuple):
        return value[index] if value else default
    return float(value)


def step_span(start: float, end: float, step_s: float, n_steps: int) -> tuple[int, int]:
    """The steps [first, last) an event from ``start`` to ``end`` seconds overlaps, clipped to ``n_steps``.

    An event at x belongs to step floor(x / step_s) (within 1e-6 of a step edge counts as on it); an
    instant event covers one step. The one rounding every reader of events into steps uses.
    """
    first = int(math.floor(start / step_s + 1e-6))
    last = int(math.ceil(end / step_s - 1e-6)) if end > start else first + 1
    first = max(0, first)
    return first, min(n_steps, max(last, first + 1))


def lognormal_length_pmf(median_s: float, sigma: float, step_s: float, max_steps: int) -> np.ndarray:
    """(max_steps + 1,) P(length = n steps) of a log-normal length rounded to whole steps (at least 1).

    Index 0 is 0. The world's recorded laughs are drawn this way (``round(length / step)``, at least 1).
    """
    n = np.arange(max_steps + 2)
    edges = np.where(n == 0, 0.0, (n - 0.5) * step_s)  # length n covers [(n - 0.5) step, (n + 0.5) step)
    with np.errstate(divide="ignore"):
        z = np.where(edges > 0, np.log(np.maximum(edges, 1e-300) / median_s) / sigma, -np.inf)
    cdf = np.array([0.5 * (1 + math.erf(v / math.sqrt(2))) if np.isfinite(v) else 0.0 for v in z])
    pmf = np.zeros(max_steps + 1)
    pmf[1] = cdf[2]  # everything below 1.5 steps rounds up to 1
    pmf[2:] = np.diff(cdf[2:])
    pmf[-1] += 1.0 - cdf[-1]  # the tail piles on the last length
    return np.asarray(pmf / pmf.sum())


@dataclass(frozen=True)
class LaughLengths:
    """A distribution of laugh lengths in steps, and its continuation hazard."""

    pmf: np.ndarray
    """(max_steps + 1,) P(length = n); pmf[0] = 0"""

    def __post_init__(self) -> None:
        p = np.asarray(self.pmf, np.float64)
        if p.ndim != 1 or len(p) < 2 or p[0] != 0 or (p < 0).any() or not np.isclose(p.sum(), 1.0):
            raise ParameterError("LaughLengths.pmf must be (max + 1,) probabilities summing to 1 with pmf[0] = 0")
        object.__setattr__(self, "pmf", p)

    @property
    def max_steps(self) -> int:
        return len(self.pmf) - 1

    @property
    def mean(self) -> float:
        """Mean length in steps."""
        return float(np.dot(np.arange(len(self.pmf)), self.pmf))

    def continuation(self) -> np.ndarray:
        """(max_steps + 1,) P(length > d | length >= d) for d = 0..max (index 0 unused), inside (0, 1)."""
        survival = np.concatenate([np.cumsum(self.pmf[::-1])[::-1], [0.0]])  # S(d) = P(length >= d)
        with np.errstate(invalid="ignore", divide="ignore"):
            cont = np.where(survival[:-1] > 0, survival[1:] / np.where(survival[:-1] > 0, survival[:-1], 1.0), 0.0)
        last = cont[-2] if len(cont) > 2 else 0.5  # past the modelled lengths: the last modelled hazard
        cont[-1] = last
        return np.asarray(np.clip(cont, 1e-6, 1 - 1e-6))

    def to_dict(self) -> dict[str, Any]:
        return {"pmf": [float(x) for x in self.pmf]}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LaughLengths:
        return cls(np.asarray(data["pmf"], np.float64))


def bouts(actions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Lengths (steps) of the laughs (runs of 1) in concatenated trajectories; a run never crosses a trajectory."""
    a = np.asarray(actions).astype(np.int8)
    out = []
    offset = 0
    for n in np.asarray(lengths, np.int64):
        x = np.concatenate([[0], a[offset : offset + n], [0]])
        d = np.diff(x)
        out.append(np.flatnonzero(d == -1) - np.flatnonzero(d == 1))
        offset += n
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)


def logged_actions(
    bouts: Mapping[str, Sequence[tuple[float, float]]],
    speaking: np.ndarray,
    *,
    config: ActionsConfig,
    n_steps: int,
    step_s: float,
) -> np.ndarray:
    """(n_steps,) uint8 action codes of a recorded agent from its bouts (start, end seconds) per kind.

    ``speaking`` (n_steps,) bool is the agent's own speech. See the module docstring for the rules.
    """
    speaking = np.asarray(speaking, bool)
    rank = {k: i for i, k in enumerate(config.priority)}
    candidates = []
    for kind in config.actions:
        for start, end in bouts.get(kind, ()):
            first, last = step_span(start, end, step_s, n_steps)
            if first >= n_steps or last <= first:
                continue
            if kind not in config.while_speaking and speaking[first]:
                continue
            candidates.append((rank[kind], first, last, kind))
    kept: list[tuple[int, int, str]] = []  # (first, last, kind), sorted by first
    for _, first, last, kind in sorted(candidates):
        i = bisect.bisect_left(kept, first, key=lambda b: b[0])
        gap = int(round(config.gap_s(kind) / step_s))
        before = kept[i - 1] if i > 0 else None
        after = kept[i] if i < len(kept) else None
        if before is not None and first - before[1] < gap:
            continue
        if after is not None and after[0] - last < int(round(config.gap_s(after[2]) / step_s)):
            continue
        kept.insert(i, (first, last, kind))
    codes = np.zeros(n_steps, np.uint8)
    for first, last, kind in kept:
        codes[first:last] = config.actions.index(kind) + 1
    return codes


@numba.njit(cache=True)
def _advance(k: int, e: int, s: int, a: int) -> tuple[int, int, int]:  # pragma: no cover - compiled
    """The gate's (current, elapsed, silent) after a step that took code ``a`` (what :meth:`Gate.observe` does)."""
    if a != 0 and a == k:
        return k, e + 1, s
    if a != 0:
        return a, 1, 0
    return 0, 0, min(s + 1, _NEVER)  # s is 0 while a bout lasts


GATE_START = (0, 0, _NEVER)
"""(current, elapsed, silent) of a row before its first step: no bout, the gap long passed"""


def gate_step(
    state: tuple[int, int, int],
    taken: int,
    q: Sequence[float],
    speaking: bool,
    margin: float,
    u: float,
    gaps: Sequence[int],
    while_speaking: Sequence[bool],
    cont: Sequence[Sequence[float]],
    onset_rate: float,
) -> tuple[tuple[int, int, int], int, int]:
    """One row of the gate acting on its own choice: what :class:`Gate` and a deterministic policy do for N
    rows (observe the code ``taken``, as the compiled gate's own transition; among the kinds ready now,
    :meth:`ActionModel.ready`, the first of largest advantage Q(k) - Q(none), where it exceeds ``margin``;
    lambda on it, or the bout's hazard; one draw, :func:`draw`'s CDF), for one stream in Python scalars
    (the live agent steps each stream with it: a NumPy call per step would cost more than the whole step).

    ``q`` (K + 1,) holds Q(none), Q(1..K), NaN where there is no state yet (nothing is chosen); ``gaps``,
    ``while_speaking``, ``cont`` are :attr:`ActionModel.gaps`, :attr:`~ActionModel.speaking_allowed` and
    :attr:`~ActionModel.continuations` as lists. Returns (the state after ``taken``, the choice, the code now).
    """
    k, e, s = _advance.py_func(state[0], state[1], state[2], taken)
    choice, top = 0, -math.inf
    if k == 0:
        for i, gap in enumerate(gaps):
            if s >= gap and (while_speaking[i] or not speaking) and q[i + 1] - q[0] > top:
                choice, top = i + 1, q[i + 1] - q[0]
        if not top > margin:
            choice = 0
    j, p = (k, cont[k][min(e, len(cont[k]) - 1)]) if k else (choice, onset_rate if choice else 0.0)
    return (k, e, s), choice, j if u < p else 0


@numba.njit(cache=True)
def _trace(
    codes: np.ndarray, lengths: np.ndarray, current: np.ndarray, elapsed: np.ndarray, silent: np.ndarray
) -> None:  # pragma: no cover - compiled
    row = 0
    for n in lengths:
        k, e, s = 0, 0, _NEVER
        for _ in range(n):
            current[row], elapsed[row], silent[row] = k, e, s
            k, e, s = _advance(k, e, s, codes[row])
            row += 1


@numba.njit(cache=True)
def _act(
    onset: np.ndarray, levels: np.ndarray, u: np.ndarray, lengths: np.ndarray, cont: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """Act through the gate: ``onset`` (N, L, K) at each row for the ready level l (silent >= levels[l])."""
    width = cont.shape[1]
    row = 0
    for n in lengths:
        k, e, s = 0, 0, _NEVER
        for _ in range(n):
            a = 0
            if k > 0:
                if u[row] < cont[k, min(e, width - 1)]:
                    a = k
            else:
                level = -1
                for i in range(len(levels)):
                    if s >= levels[i]:
                        level = i
                if level >= 0:
                    total = onset[row, level].sum()
                    scale = 1.0 / total if total > 1.0 else 1.0
                    c = 0.0
                    for j in range(onset.shape[2]):
                        c += onset[row, level, j] * scale
                        if u[row] < c:
                            a = j + 1
                            break
            out[row] = a
            k, e, s = _advance(k, e, s, a)
            row += 1


def gate_trace(codes: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gate's state before each logged action: (current kind, elapsed, silent) per row.

    ``current`` is the code of the bout under way (0: none), ``elapsed`` its steps so far, ``silent``
    the steps without a bout since the last one ended (large before the first); each trajectory of
    ``lengths`` starts fresh. A direct switch from one kind to another counts as a bout ending and the
    next beginning with no gap (a sequence the gate gives probability 0, which :func:`logged_actions`
    never writes).
    """
    a = np.ascontiguousarray(codes, np.uint8)
    n = np.ascontiguousarray(lengths, np.int64)
    if int(n.sum()) != len(a):
        raise ParameterError(f"gate_trace: lengths sum to {int(n.sum())}, but there are {len(a)} actions")
    current = np.zeros(len(a), np.int64)
    elapsed = np.zeros(len(a), np.int64)
    silent = np.zeros(len(a), np.int64)
    _trace(a, n, current, elapsed, silent)
    return current, elapsed, silent


def draw(probabilities: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(N,) the codes drawn from (N, K + 1) probabilities with uniforms ``u`` (N,) by inverse CDF.

    The kinds come first and none last, so with one kind a row laughs exactly where ``u < P(laugh)``.
    """
    p = np.asarray(probabilities, np.float64)
    below = (np.asarray(u)[:, None] >= np.cumsum(p[:, 1:], axis=1)).sum(axis=1)
    return np.asarray(np.where(below < p.shape[1] - 1, below + 1, 0), np.int64)


def _onsets(onset: np.ndarray, n: int, k: int) -> np.ndarray:
    """(N, K) onset probabilities from (N, K), (N,) or a scalar (one kind)."""
    o = np.asarray(onset, np.float64)
    return np.broadcast_to(o.reshape(n, k) if o.size == n * k else o, (n, k))


@dataclass(frozen=True)
class ActionModel:
    """An :class:`ActionsConfig` made concrete: per kind its lengths, gap and the data's onset rate, in steps."""

    config: ActionsConfig = field(default_factory=ActionsConfig)
    step_s: float = 0.025
    lengths: tuple[LaughLengths, ...] = ()
    """per kind; empty: each kind's log-normal prior"""
    base_onset: tuple[float, ...] = ()
    """h0_k, the data's onset rate of each kind per ready step (exploration, random bouts); empty: 0.0005 each"""

    def __post_init__(self) -> None:
        k = len(self.config.actions)
        if not self.lengths:
            object.__setattr__(self, "lengths", tuple(LaughLengths(self._prior(kind)) for kind in self.config.actions))
        if not self.base_onset:
            object.__setattr__(self, "base_onset", (0.0005,) * k)
        if len(self.lengths) != k or len(self.base_onset) != k:
            raise ParameterError(f"ActionModel needs lengths and base_onset for each of the {k} kinds")
        field_error_if(not all(0 < h < 1 for h in self.base_onset), self, "base_onset", "must lie in (0, 1)")
        width = max(len(x.pmf) for x in self.lengths)
        cont = np.zeros((k + 1, width))
        for i, x in enumerate(self.lengths):
            c = x.continuation()
            cont[i + 1, : len(c)] = c
            cont[i + 1, len(c) :] = c[-1]
        object.__setattr__(self, "_cont", cont)

    def _prior(self, kind: str) -> np.ndarray:
        return lognormal_length_pmf(self.config.median(kind), self.config.sigma, self.step_s, self.max_steps)

    @property
    def k(self) -> int:
        return len(self.config.actions)

    @property
    def names(self) -> tuple[str, ...]:
        return self.config.names

    @property
    def max_steps(self) -> int:
        return max(2, int(round(self.config.max_s / self.step_s)))

    @property
    def gaps(self) -> np.ndarray:
        """(K,) minimum gap of each kind in steps."""
        return np.array([int(round(self.config.gap_s(k) / self.step_s)) for k in self.config.actions], np.int64)

    def with_min_gap(self, min_gap_s: float | tuple[float, ...]) -> ActionModel:
        """This model with ``min_gap_s`` as its kinds' minimum gaps (one value, or one per kind), all else kept:
        a policy's own longer gap after its bouts (a refractory period) acts through it."""
        config = dataclasses.replace(self.config, min_gap_s=min_gap_s)
        return ActionModel(config, self.step_s, self.lengths, self.base_onset)

    @property
    def speaking_allowed(self) -> np.ndarray:
        """(K,) bool: kinds that may start while the agent speaks."""
        return np.array([k in self.config.while_speaking for k in self.config.actions], bool)

    @property
    def continuations(self) -> np.ndarray:
        """(K + 1, width) P(the bout of code k continues | d steps into it); row 0 (none) is 0."""
        return self._cont  # type: ignore[attr-defined, no-any-return]

    @property
    def world_codes(self) -> np.ndarray:
        """(K + 1,) the toolkit-wide code of each action (none 0, a kind its place in ACTION_KINDS + 1):
        the codes the simulated world acts on, whatever kinds and order this model has."""
        return np.array([0, *(ACTION_KINDS.index(k) + 1 for k in self.config.actions)], np.int64)

    def own_codes(self, world: np.ndarray) -> np.ndarray:
        """This model's codes of toolkit-wide codes ``world`` (a kind it does not have reads as none)."""
        table = np.zeros(len(ACTION_KINDS) + 1, np.int64)
        table[self.world_codes] = np.arange(self.k + 1)
        return np.asarray(table[np.asarray(world, np.int64)])

    @property
    def h0(self) -> np.ndarray:
        return np.asarray(self.base_onset, np.float64)

    @classmethod
    def fit(
        cls,
        codes: np.ndarray,
        lengths: np.ndarray,
        speaking: np.ndarray | None = None,
        *,
        config: ActionsConfig | None = None,
        step_s: float = 0.025,
    ) -> ActionModel:
        """Each kind's lengths (the data's histogram plus the prior) and onset rate from logged codes
        (concatenated trajectories ``lengths``; ``speaking``, the agent's own speech, None: never)."""
        c = config or ActionsConfig()
        base = cls(c, step_s)
        current, _, silent = gate_trace(codes, lengths)
        ready = base.ready(current, silent, speaking)
        codes = np.asarray(codes)
        fitted, rates = [], []
        for i in range(base.k):
            runs = bouts((codes == i + 1).astype(np.uint8), lengths)
            counts = np.bincount(np.minimum(runs, base.max_steps), minlength=base.max_steps + 1).astype(np.float64)
            counts += c.prior_laughs * base.lengths[i].pmf
            counts[0] = 0.0
            fitted.append(LaughLengths(counts / counts.sum()) if c.lengths == "data" else base.lengths[i])
            onsets = ready[:, i] & (codes == i + 1)
            rates.append(float((onsets.sum() + 0.5) / (ready[:, i].sum() + 1.0)))
        return cls(c, step_s, tuple(fitted), tuple(rates))

    def ready(self, current: np.ndarray, silent: np.ndarray, speaking: np.ndarray | None = None) -> np.ndarray:
        """(N, K) bool: rows where a bout of each kind may start now (``speaking`` None: the agent listens)."""
        free = (np.asarray(current) == 0)[:, None] & (np.asarray(silent)[:, None] >= self.gaps[None, :])
        if speaking is None:
            return np.asarray(free)
        talk = np.asarray(speaking, bool)[:, None]
        return np.asarray(free & (~talk | self.speaking_allowed[None, :]))

    def probabilities(
        self,
        onset: np.ndarray,
        current: np.ndarray,
        elapsed: np.ndarray,
        silent: np.ndarray,
        speaking: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, K + 1) pi(a | h) from per-kind onset probabilities (N, K) at ready steps and the gate's state."""
        current = np.asarray(current, np.int64)
        n = len(current)
        p = np.where(self.ready(current, silent, speaking), _onsets(onset, n, self.k), 0.0)
        total = p.sum(axis=1, keepdims=True)
        p = np.where(total > 1.0, p / np.maximum(total, 1e-300), p)
        out = np.zeros((n, self.k + 1))
        out[:, 1:] = p
        out[:, 0] = 1.0 - p.sum(axis=1)
        inside = current > 0
        if inside.any():
            d = np.minimum(np.asarray(elapsed, np.int64)[inside], self.continuations.shape[1] - 1)
            cont = self.continuations[current[inside], d]
            rows = np.flatnonzero(inside)
            out[rows] = 0.0
            out[rows, current[inside]] = cont
            out[rows, 0] = 1.0 - cont
        return out

    def chosen_onset(self, choice: np.ndarray) -> np.ndarray:
        """(N, K) a policy's own onset probabilities: lambda on the kind it chooses (choice 0: none;
        with one kind a bool choice is the laugh's)."""
        choice = np.asarray(choice, np.int64)
        return np.asarray(self.config.onset_rate * (choice[:, None] == np.arange(1, self.k + 1)[None, :]), np.float64)

    def target_onset(self, choice: np.ndarray) -> np.ndarray:
        """(N, K) a target's onset: (1 - eps) x lambda on its choice + eps x each kind's data rate."""
        eps = self.config.explore
        return np.asarray((1 - eps) * self.chosen_onset(choice) + eps * self.h0[None, :])

    def target_probabilities(
        self, choice: np.ndarray, codes: np.ndarray, lengths: np.ndarray, speaking: np.ndarray | None = None
    ) -> np.ndarray:
        """(N, K + 1) pi(a | h_t) of a target policy at every logged row, given its choice (codes) there.

        ``bout``: the gate over the logged codes and the mixed onset; ``step``: 1 - eps on the choice at
        every step, eps shared evenly by the other actions.
        """
        if self.config.model == "step":
            eps = self.config.explore
            chosen = np.asarray(choice, np.int64)[:, None] == np.arange(self.k + 1)[None, :]
            return np.where(chosen, 1 - eps, eps / self.k).astype(np.float64)
        current, elapsed, silent = gate_trace(codes, lengths)
        return self.probabilities(self.target_onset(choice), current, elapsed, silent, speaking)

    def realised_actions(
        self,
        choose: Callable[[np.ndarray, np.ndarray], np.ndarray],
        lengths: np.ndarray,
        speaking: np.ndarray | None = None,
        *,
        deterministic: bool = False,
        seed: int = 0,
    ) -> np.ndarray:
        """(N,) the codes a policy takes acting through the gate over concatenated trajectories ``lengths``.

        Its choice at every row is ``choose(rows, allowed) -> codes`` given the kinds the gate allows
        there (N, K); it onsets as a target (or, ``deterministic``, as its choice alone).
        """
        n = int(np.sum(lengths))
        rows = np.arange(n)
        levels = np.unique(self.gaps)
        talk = np.zeros(n, bool) if speaking is None else np.asarray(speaking, bool)
        listening = ~talk[:, None] | self.speaking_allowed[None, :]
        onset = np.zeros((n, len(levels), self.k))
        for i, level in enumerate(levels):
            allowed = listening & (self.gaps <= level)[None, :]
            choice = choose(rows, allowed)
            mixed = self.chosen_onset(choice) if deterministic else self.target_onset(choice)
            onset[:, i] = np.where(allowed, mixed, 0.0)
        return self._realise(onset, levels, lengths, seed)

    def realised(self, onset: np.ndarray, lengths: np.ndarray, *, seed: int = 0) -> np.ndarray:
        """(N,) the codes of a policy with onset probabilities ``onset`` (N, K) at every row, acting through
        the gate over concatenated trajectories ``lengths``: how often it would really act."""
        levels = np.unique(self.gaps)
        allowed = self.gaps[None, :] <= levels[:, None]  # (levels, K)
        table = np.where(allowed[None], _onsets(onset, int(np.sum(lengths)), self.k)[:, None, :], 0.0)
        return self._realise(np.ascontiguousarray(table), levels, lengths, seed)

    def shares_of(self, codes: np.ndarray) -> np.ndarray:
        """(K + 1,) the share of steps in each action of ``codes`` (say, :meth:`realised_actions`)."""
        codes = np.asarray(codes, np.int64)
        return np.asarray(np.bincount(codes, minlength=self.k + 1) / max(1, len(codes)))

    def _realise(self, onset: np.ndarray, levels: np.ndarray, lengths: np.ndarray, seed: int) -> np.ndarray:
        out = np.zeros(len(onset), np.int64)
        u = np.random.default_rng(seed).random(len(onset))
        _act(onset, np.asarray(levels, np.int64), u, np.ascontiguousarray(lengths, np.int64), self.continuations, out)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": self.config.to_dict(),
            "step_s": self.step_s,
            "lengths": [x.to_dict() for x in self.lengths],
            "base_onset": list(self.base_onset),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionModel:
        """From :meth:`to_dict`, or from an older laugh-only ``ActionModel`` or K-kind ``KindModel`` dict."""
        config = ActionsConfig.from_dict(data["config"])
        if "kinds" in data:  # a KindModel's: its kinds part beside the laugh config
            config = config.with_kinds(ActionsConfig.from_dict(data["kinds"]))
        lengths, onset = data["lengths"], data["base_onset"]
        return cls(
            config,
            float(data["step_s"]),
            tuple(LaughLengths.from_dict(x) for x in (lengths if isinstance(lengths, list) else [lengths])),
            tuple(float(x) for x in (onset if isinstance(onset, list) else [onset])),
        )


class Gate:
    """The action model's state for N rows acting step by step (the simulator; :func:`gate_step` is one row).

    Each step: :meth:`observe` the codes just taken (0: none), then :meth:`probabilities` of the next
    action from the onset probabilities at ready rows.
    """

    def __init__(self, model: ActionModel) -> None:
        self.model = model
        self.reset(0)

    def reset(self, n: int) -> None:
        self.current = np.zeros(n, np.int64)
        self.elapsed = np.zeros(n, np.int64)
        self.silent = np.full(n, _NEVER, np.int64)

    @property
    def ready(self) -> np.ndarray:
        """(N,) rows that may start some bout now (no bout under way, the shortest gap passed)."""
        return np.asarray((self.current == 0) & (self.silent >= self.model.gaps.min()))

    def allowed(self, speaking: np.ndarray | None = None) -> np.ndarray:
        """(N, K) the kinds each row may start now (:meth:`ActionModel.ready`)."""
        return self.model.ready(self.current, self.silent, speaking)

    def observe(self, codes: np.ndarray) -> None:
        """Advance by one step in which each row took action ``codes`` (0: none; with one kind a bool)."""
        a = np.asarray(codes, np.int64)
        same = (a != 0) & (a == self.current)
        self.elapsed = np.where(same, self.elapsed + 1, np.where(a != 0, 1, 0))
        self.silent = np.where(a != 0, 0, np.minimum(self.silent + 1, _NEVER))  # 0 while a bout lasts
        self.current = a

    def probabilities(self, onset: np.ndarray, speaking: np.ndarray | None = None) -> np.ndarray:
        """(N, K + 1) pi(a now) per row (see :meth:`ActionModel.probabilities`)."""
        return self.model.probabilities(onset, self.current, self.elapsed, self.silent, speaking)
