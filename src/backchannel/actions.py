r"""The action model: laughs as a person performs them (pure numpy, low in the order; sim, evaluate, agent share it).

A person does not laugh in 25 ms flickers. Under the default ``bout`` model a policy decides laugh
*onsets*; a laugh, once begun, lasts a human length, and after it ends no new laugh starts for
``min_gap_s``. Decisions happen only at *ready* steps (not laughing, the gap passed). The length is
not drawn once at the onset but continued step by step with the discrete hazard of the length
distribution, so the probability of every logged action given the agent's own action history is
known exactly:

.. math::

    \pi(a_t = 1 \mid h_t) = \begin{cases}
        S(d + 1) / S(d) & \text{laughing for } d \ge 1 \text{ steps (continuation)} \\
        0 & \text{inside the gap after a laugh} \\
        p_{\text{onset}}(s_t) & \text{ready}
    \end{cases}, \qquad S(d) = P(\text{length} \ge d).

When the target policy and the behaviour propensity use the same length distribution (the agent
speakers' laugh lengths in the training split), their ratio inside a laugh is exactly 1 and the
importance weights come from the onset decisions alone. A policy that chooses to laugh starts with
the hazard :math:`\lambda` per ready step (``onset_rate``: a person's laugh comes a few hundred
milliseconds after the moment invites it, not at one exact 25 ms step), and targets explore by
mixing: :math:`p_{\text{onset}} = (1 - \varepsilon)\, \lambda\, \mathbb 1[\text{choose}] + \varepsilon\, h_0`,
with :math:`h_0` the data's onset rate per ready step (random bouts at the data's rate), so the policy
is the same, exactly known object in off-policy evaluation, in the simulator's truth and in the
live agent. The paper's per-step policies (0.95 on the choice at every step) are the ``step`` model.

:class:`BoutGate` is the vectorised state (``reset(n)``, ``observe(laughing)``, a ``ready`` mask,
:meth:`BoutGate.laugh_probability`); :func:`gate_trace` gives the same state for every row of logged
trajectories at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numba
import numpy as np

from backchannel.config import config_from_dict, config_to_dict
from backchannel.errors import ParameterError

__all__ = [
    "ActionModel",
    "ActionModelConfig",
    "BoutGate",
    "LaughLengths",
    "bouts",
    "gate_trace",
    "lognormal_length_pmf",
]

_NEVER = 1 << 30  # silent steps before the first laugh: the gap has long passed


@dataclass(frozen=True)
class ActionModelConfig:
    """How a policy's laugh decisions become laughs (see the module docstring)."""

    kind: Literal["bout", "step"] = "bout"
    """bout: decide onsets, laughs of human lengths, a gap after each; step: the paper's per-step choice"""
    min_gap_s: float = 0.75
    """no new laugh within this long after a laugh ends (0.75 s: a laugh resumed sooner is the same laugh)"""
    lengths: Literal["data", "lognormal"] = "data"
    """laugh lengths: the agent speakers' laughs in the training split, or the log-normal below"""
    median_s: float = 1.2
    """log-normal median length (the prior of the data's lengths, and the lengths when ``lognormal``)"""
    sigma: float = 0.35
    """log-normal sigma of log length"""
    prior_laughs: float = 5.0
    """pseudo-laughs of the log-normal added to the data's length histogram (no length gets probability 0)"""
    max_s: float = 10.0
    """longest laugh length modelled; longer laughs continue with the last modelled hazard"""
    onset_rate: float = 0.1
    """lambda: P(start now) at a ready step where the policy chooses to laugh (0.1: within 0.25 s on average).
    A choice that held at 0.95 for many steps would leave only windows where the data laughed at its very
    first step with any weight; the gentler hazard is also how a person times a laugh"""
    explore: float = 0.05
    """epsilon: at a ready step the target onsets with (1 - eps) x lambda x its choice + eps x the data's onset
    rate; the step model's policies put 1 - eps on the choice at every step (the paper's 0.95)"""

    def __post_init__(self) -> None:
        if self.kind not in ("bout", "step"):
            raise ParameterError(f"ActionModelConfig.kind={self.kind!r} must be bout|step")
        if self.lengths not in ("data", "lognormal"):
            raise ParameterError(f"ActionModelConfig.lengths={self.lengths!r} must be data|lognormal")
        for name in ("min_gap_s", "prior_laughs"):
            if not getattr(self, name) >= 0:
                raise ParameterError(f"ActionModelConfig.{name}={getattr(self, name)!r} must be >= 0")
        for name in ("median_s", "sigma", "max_s"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"ActionModelConfig.{name}={getattr(self, name)!r} must be > 0")
        if not 0 < self.onset_rate <= 1:
            raise ParameterError(f"ActionModelConfig.onset_rate={self.onset_rate!r} must be in (0, 1]")
        if not 0 < self.explore <= 0.5:
            raise ParameterError(f"ActionModelConfig.explore={self.explore!r} must be in (0, 0.5]")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionModelConfig:
        return config_from_dict(cls, data)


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


@numba.njit(cache=True)
def _advance(elapsed: int, silent: int, laughed: bool) -> tuple[int, int]:  # pragma: no cover - compiled
    """The gate's state after one step (the rule :meth:`BoutGate.observe` applies to arrays)."""
    if laughed:
        return elapsed + 1, 0
    return 0, min(silent + 1, _NEVER)


@numba.njit(cache=True)
def _trace(
    actions: np.ndarray, lengths: np.ndarray, elapsed: np.ndarray, silent: np.ndarray
) -> None:  # pragma: no cover - compiled
    row = 0
    for n in lengths:
        e, s = 0, _NEVER
        for _ in range(n):
            elapsed[row] = e
            silent[row] = s
            e, s = _advance(e, s, actions[row] != 0)
            row += 1


@numba.njit(cache=True)
def _act(
    onset: np.ndarray,
    u: np.ndarray,
    lengths: np.ndarray,
    cont: np.ndarray,
    gap: int,
    max_steps: int,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    row = 0
    for n in lengths:
        e, s = 0, _NEVER
        for _ in range(n):
            if e > 0:
                p = cont[min(e, max_steps)]
            elif s >= gap:
                p = onset[row]
            else:
                p = 0.0
            a = u[row] < p
            out[row] = a
            e, s = _advance(e, s, a)
            row += 1


def gate_trace(actions: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The gate's state before each logged action: (elapsed, silent) per row of concatenated trajectories.

    ``elapsed`` is the steps laughed so far in the current laugh (0: not laughing), ``silent`` the
    non-laughing steps since the last laugh ended (large before the first). Each trajectory starts fresh.
    """
    a = np.ascontiguousarray(actions, np.uint8)
    n = np.ascontiguousarray(lengths, np.int64)
    if int(n.sum()) != len(a):
        raise ParameterError(f"gate_trace: lengths sum to {int(n.sum())}, but there are {len(a)} actions")
    elapsed = np.zeros(len(a), np.int64)
    silent = np.zeros(len(a), np.int64)
    _trace(a, n, elapsed, silent)
    return elapsed, silent


@dataclass(frozen=True)
class ActionModel:
    """An :class:`ActionModelConfig` made concrete: the laugh lengths and the data's onset rate, in steps."""

    config: ActionModelConfig = field(default_factory=ActionModelConfig)
    step_s: float = 0.025
    lengths: LaughLengths | None = None
    """None: the configured log-normal"""
    base_onset: float = 0.0005
    """h0, the data's onset rate per ready step (exploration, random bouts at the data's rate)"""

    def __post_init__(self) -> None:
        if self.lengths is None:
            pmf = lognormal_length_pmf(self.config.median_s, self.config.sigma, self.step_s, self.max_steps)
            object.__setattr__(self, "lengths", LaughLengths(pmf))
        if not 0 < self.base_onset < 1:
            raise ParameterError(f"ActionModel.base_onset={self.base_onset!r} must be in (0, 1)")
        cont = self.laugh_lengths.continuation()
        object.__setattr__(self, "_cont", cont)

    @property
    def laugh_lengths(self) -> LaughLengths:
        assert self.lengths is not None
        return self.lengths

    @property
    def max_steps(self) -> int:
        return max(2, int(round(self.config.max_s / self.step_s)))

    @property
    def gap(self) -> int:
        """The minimum gap in steps."""
        return int(round(self.config.min_gap_s / self.step_s))

    @property
    def continuation(self) -> np.ndarray:
        return self._cont  # type: ignore[attr-defined, no-any-return]

    @classmethod
    def fit(
        cls, actions: np.ndarray, lengths: np.ndarray, *, config: ActionModelConfig | None = None, step_s: float = 0.025
    ) -> ActionModel:
        """The lengths and onset rate of the logged laughs ``actions`` (concatenated trajectories ``lengths``)."""
        c = config or ActionModelConfig()
        base = cls(c, step_s)
        runs = bouts(actions, lengths)
        laugh_lengths = None
        if c.lengths == "data":
            counts = np.bincount(np.minimum(runs, base.max_steps), minlength=base.max_steps + 1).astype(np.float64)
            counts += c.prior_laughs * base.laugh_lengths.pmf
            counts[0] = 0.0
            laugh_lengths = LaughLengths(counts / counts.sum())
        elapsed, silent = gate_trace(actions, lengths)
        ready = (elapsed == 0) & (silent >= base.gap)
        onsets = ready & (np.asarray(actions) > 0)
        h0 = (onsets.sum() + 0.5) / (ready.sum() + 1.0)
        return cls(c, step_s, laugh_lengths, float(h0))

    def laugh_probability(self, onset: np.ndarray, elapsed: np.ndarray, silent: np.ndarray) -> np.ndarray:
        """pi(laugh | h_t) from the onset probability at ready steps and the gate's state (bout model)."""
        d = np.minimum(np.asarray(elapsed, np.int64), self.max_steps)
        cont = self.continuation[d]
        ready_p = np.where(np.asarray(silent) >= self.gap, onset, 0.0)
        return np.asarray(np.where(d > 0, cont, ready_p), np.float64)

    def chosen_onset(self, choose: np.ndarray) -> np.ndarray:
        """A policy's own onset probability at ready steps, without exploration: lambda where it chooses."""
        return np.asarray(self.config.onset_rate * np.asarray(choose, np.float64))

    def target_onset(self, choose: np.ndarray) -> np.ndarray:
        """A target's onset probability at ready steps: (1 - eps) x lambda on its choice + eps x the data's rate."""
        eps = self.config.explore
        return np.asarray((1 - eps) * self.chosen_onset(choose) + eps * self.base_onset)

    def target_laugh(self, choose: np.ndarray, actions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """pi(laugh | h_t) of a target policy at every logged row, given its choice there.

        ``bout``: the gate over the logged actions and the mixed onset; ``step``: 1 - eps on the choice.
        """
        if self.config.kind == "step":
            eps = self.config.explore
            return np.where(np.asarray(choose, bool), 1 - eps, eps).astype(np.float64)
        elapsed, silent = gate_trace(actions, lengths)
        return self.laugh_probability(self.target_onset(choose), elapsed, silent)

    def realised_laughing(self, onset: np.ndarray, lengths: np.ndarray, *, seed: int = 0) -> np.ndarray:
        """The laughs (bool per row) of a policy with onset probability ``onset`` at every row, acting
        through the gate over concatenated trajectories ``lengths``: how often it would really laugh."""
        u = np.random.default_rng(seed).random(len(onset))
        out = np.zeros(len(onset), np.uint8)
        _act(
            np.ascontiguousarray(onset, np.float64),
            u,
            np.ascontiguousarray(lengths, np.int64),
            self.continuation,
            self.gap,
            self.max_steps,
            out,
        )
        return out.astype(bool)

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": self.config.to_dict(),
            "step_s": self.step_s,
            "lengths": self.laugh_lengths.to_dict(),
            "base_onset": self.base_onset,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionModel:
        return cls(
            ActionModelConfig.from_dict(data["config"]),
            float(data["step_s"]),
            LaughLengths.from_dict(data["lengths"]),
            float(data["base_onset"]),
        )


class BoutGate:
    """The bout model's state for N rows acting step by step (the simulator, the live agent).

    Each step: :meth:`observe` the action just taken (the agent's laughing at the last step), then
    :meth:`laugh_probability` of the next one from the onset probability at ready rows.
    """

    def __init__(self, model: ActionModel) -> None:
        self.model = model
        self.reset(0)

    def reset(self, n: int) -> None:
        self.elapsed = np.zeros(n, np.int64)
        self.silent = np.full(n, _NEVER, np.int64)

    @property
    def ready(self) -> np.ndarray:
        """Rows that may start a laugh now."""
        return np.asarray((self.elapsed == 0) & (self.silent >= self.model.gap))

    @property
    def laughing(self) -> np.ndarray:
        return np.asarray(self.elapsed > 0)

    def observe(self, laughing: np.ndarray) -> None:
        """Advance by one step in which each row laughed (True) or not."""
        a = np.asarray(laughing, bool)
        self.elapsed = np.where(a, self.elapsed + 1, 0)
        self.silent = np.where(a, 0, np.minimum(self.silent + 1, _NEVER))

    def laugh_probability(self, onset: np.ndarray) -> np.ndarray:
        """pi(laugh now) per row (see :meth:`ActionModel.laugh_probability`)."""
        return self.model.laugh_probability(onset, self.elapsed, self.silent)
