r"""Off-policy estimators over windows of H steps that start at every step of every trajectory.

The evaluation data are trajectories (one dialog seen from one role) of 25 ms steps, concatenated
row by row. A *window* is H consecutive steps of one trajectory; windows start at every step
(paper: "trajectories of length 200 samples with shifts at every sample"), so they overlap by
H - 1 steps. Window i's importance weight at its step t is

.. math::

    \rho_t^{(i)} = \prod_{k=0}^{t} \frac{\pi(a_k \mid s_k)}{\pi_b(a_k \mid s_k)},

and each estimator's docstring gives its formula over the windows (:func:`step_wis`, paper eq. 6, and
the others of :data:`ESTIMATORS`). The behaviour data's own value is step-WIS with :math:`\pi = \pi_b`:
the mean discounted return of a window.

**Windows that would run past a trajectory's end** (``OPEConfig.partial_windows``): ``"drop"`` (the
default) keeps only full windows, starts ``0 .. length - H``, so a trajectory shorter than H gives
none. ``"truncate"`` starts a window at every step and cuts it at the trajectory's end; every sum
and every normalisation at step t then runs over the windows *alive* at t (``1/n`` becomes
``1/n_t``, and :math:`w_{t-1}` is normalised over the windows alive at t). That treats a cut
window's missing steps as like the others' (missing at random), not as zero reward. With only full
windows both modes give the same numbers.

**Log space.** At 40 Hz a product of 200 ratios easily leaves float64 (a laugh where
:math:`\pi_b(\text{laugh}) = 0.015` and :math:`\pi = 0.95` is a ratio of 63; 200 steps of 0.05 / 0.985
are 1e-259). The weights are therefore kept as :math:`\log \rho_t = \sum_{k \le t} \log(\pi / \pi_b)`,
summed in each window, and every sum over windows at a step t is taken as
:math:`e^{M_t} \sum_i e^{\log \rho_t^{(i)} - M_t}` with :math:`M_t` the largest log-weight at t, so
the normalised weights never under- or overflow. A zero target probability gives a log-weight of
-inf (weight 0); a step at which every window has weight 0 adds nothing to a weighted estimate
(its effective sample size is 0). The unweighted estimators (PDIS, per-decision DR) multiply by
:math:`e^{M_t}` at the end and are ``inf`` when that is beyond float64: the estimate itself is.

**Per-trajectory statistics.** One compiled pass over each trajectory gives, per step t, the
largest log-weight and the scaled sums :math:`\sum_i e^{\log\rho - m}`, :math:`\sum_i e^{2(\log\rho - m)}`
and :math:`\sum_i e^{\log\rho - m} x_t^{(i)}` over that trajectory's windows. Every estimate, on
the full data or on a bootstrap resample of trajectories, is a rescaled weighted sum of these
(J, H) arrays, so a resample costs O(J H), not O(N H). The compiled pass and the combination of its
sums are in :mod:`backchannel.evaluate._ope_kernels`.

References:
    D. Precup, R. S. Sutton, S. Singh, "Eligibility traces for off-policy policy evaluation", ICML 2000.
    P. S. Thomas, E. Brunskill, "Data-efficient off-policy policy evaluation for reinforcement
    learning", ICML 2016 (weighted doubly robust).
    N. Jiang, L. Li, "Doubly robust off-policy value evaluation for reinforcement learning", ICML 2016.
    L. Kish, "Survey Sampling", 1965 (effective sample size).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal, Protocol

import numpy as np

from backchannel.errors import ParameterError, field_error_if
from backchannel.evaluate._ope_kernels import (
    FINAL,
    PREVIOUS,
    STEP,
    Combined,
    Sums,
    combine,
    plain_mean,
    weighted_mean,
    window_sums,
)

__all__ = [
    "DOUBLY_ROBUST",
    "ESTIMATORS",
    "estimate_many",
    "causal_wdr",
    "causal_wis",
    "OPEConfig",
    "OPEData",
    "OPEEstimator",
    "OPEResult",
    "behavior_value",
    "per_decision_dr",
    "per_decision_is",
    "step_wis",
    "trajectory_wis",
    "weighted_dr",
]

# Resamples combined at once: bounds the (resamples, trajectories, H) temporaries.
_BOOTSTRAP_CHUNK = 32


@dataclass(frozen=True)
class OPEConfig:
    """How the windows are cut and how the confidence interval is drawn.

    The defaults are the paper's: windows of 200 steps (5 s at 40 Hz) starting at every step,
    gamma = 0.99. The interval is a percentile bootstrap over trajectories (see :func:`step_wis`).
    """

    horizon: int = 200
    """H, steps per window (200 = 5 s at 25 ms a step)"""
    gamma: float = 0.99
    """discount per step, in (0, 1]"""
    partial_windows: Literal["drop", "truncate"] = "drop"
    """drop: only full windows (starts 0 .. length - H); truncate: a window at every start, cut at the
    trajectory's end, each step normalised over the windows alive at it"""
    n_bootstrap: int = 200
    """bootstrap resamples of the trajectories for the confidence interval (0: no interval)"""
    confidence: float = 0.95
    """coverage of the percentile interval, in (0, 1)"""
    seed: int = 0
    """seed of the bootstrap's resampling"""
    window: int = 600
    """W, the reward's pace window in steps (15 s); the causal estimators spread each event over it"""
    window_s: float = 15.0
    """T, the pace window in seconds (the pace divides by it)"""
    min_ess: float = 30.0
    """an estimate whose effective sample size at the window's last step is below this is flagged (unsupported)"""
    min_ess_share: float = 0.05
    """... or below this share of the windows: windows overlap by H - 1 steps, so an ESS of a few hundred
    windows out of tens of thousands is a handful of independent stretches of dialog"""
    max_top10_share: float = 0.5
    """... as is one whose ten largest window weights carry more than this share"""

    def __post_init__(self) -> None:
        for name, least in (("horizon", 1), ("n_bootstrap", 0), ("seed", 0), ("window", 1)):
            value = getattr(self, name)
            whole = isinstance(value, int) and not isinstance(value, bool)
            field_error_if(not whole or value < least, self, name, f"must be an integer >= {least}")
        discount = isinstance(self.gamma, int | float) and 0 < self.gamma <= 1
        field_error_if(not discount, self, "gamma", "must be in (0, 1]")
        partial = self.partial_windows not in ("drop", "truncate")
        field_error_if(partial, self, "partial_windows", "must be 'drop' or 'truncate'")
        confident = isinstance(self.confidence, int | float) and 0 < self.confidence < 1
        field_error_if(not confident, self, "confidence", "must be in (0, 1)")
        field_error_if(not self.window_s > 0, self, "window_s", "must be > 0")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OPEConfig:
        return cls(**data)


def _vector(name: str, value: Any, n: int | None, dtype: type, owner: str = "OPEData") -> np.ndarray:
    array: np.ndarray = np.ascontiguousarray(value, dtype=dtype)
    if array.ndim != 1 or (n is not None and array.shape[0] != n):
        expected = "(N,)" if n is None else f"(N,) = ({n},)"
        raise ParameterError(f"{owner}.{name} has shape {array.shape}; expected {expected}")
    return array


def _matrix(name: str, value: Any, n: int, actions: int | None) -> np.ndarray:
    array: np.ndarray = np.ascontiguousarray(value, dtype=np.float64)
    if array.ndim != 2 or array.shape[0] != n or array.shape[1] < 1 or actions not in (None, array.shape[1]):
        a = "A" if actions is None else str(actions)
        raise ParameterError(f"OPEData.{name} has shape {array.shape}; expected (N, A) = ({n}, {a})")
    _first_bad(name, ~np.isfinite(array).all(axis=1), array, "finite")
    return array


def _first_bad(name: str, bad: np.ndarray, values: np.ndarray, expected: str, owner: str = "OPEData") -> None:
    if bad.any():
        row = int(np.argmax(bad))
        raise ParameterError(f"{owner}.{name} must be {expected}; found {values[row].tolist()!r} at row {row}")


def _action_indices(value: Any, n: int, count: int | None) -> np.ndarray:
    """The logged actions as int64 indices into the A actions (whole numbers of any dtype accepted)."""
    raw = _vector("actions", value, n, np.float64)
    whole = np.isfinite(raw) & (raw == np.round(raw)) & (raw >= 0)
    _first_bad("actions", ~whole, raw, "action indices (whole numbers >= 0)")
    if count is not None:
        _first_bad("actions", raw >= count, raw, f"< A = {count} (the columns of target_probs / q_hat)")
    return raw.astype(np.int64)


_PROBABILITY_SUM_TOLERANCE = 1e-6
_TAKEN_TOLERANCE = 1e-9
_ROUNDING = 1e-12  # a probability this far outside [0, 1] (1 - a sum of the others) is rounding: clipped


def _probabilities(value: Any, n: int) -> np.ndarray:
    """target_probs (N, A) checked: finite, in [0, 1] (to rounding, then clipped), rows summing to 1."""
    probs = _matrix("target_probs", value, n, None)
    inside = np.all((probs >= -_ROUNDING) & (probs <= 1 + _ROUNDING), axis=1)
    _first_bad("target_probs", ~inside, probs, "in [0, 1]")
    sums = probs.sum(axis=1)
    off = np.abs(sums - 1) > _PROBABILITY_SUM_TOLERANCE
    if off.any():
        row = int(np.argmax(off))
        raise ParameterError(f"OPEData.target_probs rows must sum to 1; row {row} sums to {float(sums[row])!r}")
    if (probs < 0).any() or (probs > 1).any():
        probs = np.clip(probs, 0.0, 1.0)  # a copy: the caller's array is left as it was
    return probs


@dataclass(frozen=True, eq=False)
class OPEData:
    """The evaluation rows: concatenated trajectories and the probability of each logged action
    under the target and the behaviour policy.

    The importance ratios need only the logged action's two probabilities, so these rows serve any
    action set (a laugh or not, or K kinds of backchannel). The doubly robust estimators also need
    the target's probabilities of every action and a model of its Q-values, with the logged
    action's index. Arrays are converted (float64, contiguous) and checked on construction; give the
    rows another target policy with :meth:`with_target` (checked again). :meth:`binary` builds them
    from laugh probabilities.

    Parameters
    ----------
    rewards : np.ndarray [shape=(N,)]
        r_t, finite.
    target_taken : np.ndarray [shape=(N,)]
        pi(a_t | s_t) of the evaluated policy at the logged action, in [0, 1].
    behavior_taken : np.ndarray [shape=(N,)]
        pi_b(a_t | s_t), in (0, 1]: the ratios divide by it.
    lengths : np.ndarray [shape=(n_trajectories,)]
        steps per trajectory, each >= 1, in row order; they sum to N.
    actions : np.ndarray [shape=(N,)] or None
        a_t, the logged action's index in [0, A); needed with ``target_probs`` and ``q_hat``.
    events : np.ndarray [shape=(N,)] or None
        the connection events counted at each step (whose pace the rewards are); needed by the causal
        estimators only.
    target_probs : np.ndarray [shape=(N, A)] or None
        pi(a | s_t) of every action, each row summing to 1, and equal to ``target_taken`` at a_t;
        needed by the doubly robust estimators (with ``q_hat``).
    q_hat : np.ndarray [shape=(N, A)] or None
        Q^pi(s_t, a) from a fitted-Q evaluation of the target policy; needed by the doubly robust
        estimators only (and needs ``target_probs``).
    """

    rewards: np.ndarray  # (N,) float64
    target_taken: np.ndarray  # (N,) float64 in [0, 1]
    behavior_taken: np.ndarray  # (N,) float64 in (0, 1]
    lengths: np.ndarray  # (n_trajectories,) int64
    _: dataclasses.KW_ONLY
    actions: np.ndarray | None = None  # (N,) int64 in [0, A)
    events: np.ndarray | None = None  # (N,) float64, counted CEs per step
    target_probs: np.ndarray | None = None  # (N, A) float64, rows summing to 1
    q_hat: np.ndarray | None = None  # (N, A) float64

    def __post_init__(self) -> None:
        rewards = _vector("rewards", self.rewards, None, np.float64)
        n = rewards.shape[0]
        if n == 0:
            raise ParameterError("OPEData has no rows")
        _first_bad("rewards", ~np.isfinite(rewards), rewards, "finite")
        target = _vector("target_taken", self.target_taken, n, np.float64)
        _first_bad("target_taken", ~((target >= 0) & (target <= 1)), target, "in [0, 1]")
        behavior = _vector("behavior_taken", self.behavior_taken, n, np.float64)
        _first_bad(
            "behavior_taken",
            ~((behavior > 0) & (behavior <= 1)),
            behavior,
            "in (0, 1] (the importance ratios divide by it)",
        )
        lengths = self._checked_lengths(n)
        events = None
        if self.events is not None:
            events = _vector("events", self.events, n, np.float64)
            _first_bad("events", ~((events >= 0) & np.isfinite(events)), events, "finite counts >= 0")
        probs, q_hat, actions = self._checked_model(n, target)
        for name, value in (
            ("rewards", rewards),
            ("target_taken", target),
            ("behavior_taken", behavior),
            ("lengths", lengths),
            ("actions", actions),
            ("events", events),
            ("target_probs", probs),
            ("q_hat", q_hat),
        ):
            object.__setattr__(self, name, value)

    def _checked_lengths(self, n: int) -> np.ndarray:
        raw = np.asarray(self.lengths)
        if raw.ndim != 1 or raw.shape[0] == 0:
            raise ParameterError(f"OPEData.lengths has shape {raw.shape}; expected (n_trajectories,)")
        if not np.issubdtype(raw.dtype, np.integer):
            raise ParameterError(f"OPEData.lengths must be integers; found dtype {raw.dtype}")
        lengths = np.ascontiguousarray(raw, dtype=np.int64)
        _first_bad("lengths", lengths < 1, lengths, ">= 1")
        if int(lengths.sum()) != n:
            raise ParameterError(f"OPEData.lengths sum to {int(lengths.sum())}, but there are {n} rows")
        return lengths

    def _checked_model(
        self, n: int, target: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """target_probs, q_hat and actions, checked against each other and against target_taken."""
        if self.q_hat is not None and self.target_probs is None:
            raise ParameterError(
                "OPEData.q_hat needs OPEData.target_probs (pi(a|s) of every action, for sum_a pi(a|s) q_hat(s, a))"
            )
        if self.target_probs is not None and self.actions is None:
            raise ParameterError("OPEData.target_probs needs OPEData.actions (the logged action's index per row)")
        probs = None if self.target_probs is None else _probabilities(self.target_probs, n)
        count = None if probs is None else probs.shape[1]
        q_hat = None if self.q_hat is None else _matrix("q_hat", self.q_hat, n, count)
        actions = None if self.actions is None else _action_indices(self.actions, n, count)
        if probs is not None and actions is not None:
            taken = probs[np.arange(n), actions]
            gap = np.abs(taken - target) > _TAKEN_TOLERANCE
            if gap.any():
                row = int(np.argmax(gap))
                raise ParameterError(
                    f"OPEData.target_taken must be target_probs at the logged action; found {float(target[row])!r} "
                    f"against target_probs[{row}, {actions[row]}] = {float(taken[row])!r} at row {row}"
                )
        return probs, q_hat, actions

    @classmethod
    def binary(
        cls,
        rewards: np.ndarray,
        actions: np.ndarray,
        p_target: np.ndarray,
        p_behavior: np.ndarray,
        lengths: np.ndarray,
        *,
        events: np.ndarray | None = None,
        q_hat: np.ndarray | None = None,
    ) -> OPEData:
        """Rows of a laugh-or-not action set from the laugh probabilities.

        ``actions`` (N,) are 0 (no laugh) or 1 (laugh); ``p_target`` (N,) is pi(laugh | s_t), in
        [0, 1]; ``p_behavior`` (N,) is pi_b(laugh | s_t), strictly inside (0, 1); ``q_hat`` (N, 2)
        as in :class:`OPEData`. The target's probabilities of both actions are kept, so the doubly
        robust estimators can use ``q_hat``.
        """
        owner = "OPEData.binary"
        n = _vector("rewards", rewards, None, np.float64, owner).shape[0]
        raw_actions = _vector("actions", actions, n, np.float64, owner)
        _first_bad("actions", (raw_actions != 0) & (raw_actions != 1), raw_actions, "0 or 1", owner)
        target = _vector("p_target", p_target, n, np.float64, owner)
        _first_bad("p_target", ~((target >= 0) & (target <= 1)), target, "in [0, 1]", owner)
        behavior = _vector("p_behavior", p_behavior, n, np.float64, owner)
        _first_bad(
            "p_behavior",
            ~((behavior > 0) & (behavior < 1)),
            behavior,
            "strictly inside (0, 1) (the importance ratios divide by pi_b of either action)",
            owner,
        )
        laugh = raw_actions == 1
        return cls(
            rewards,
            np.where(laugh, target, 1.0 - target),
            np.where(laugh, behavior, 1.0 - behavior),
            lengths,
            actions=raw_actions.astype(np.int64),
            events=events,
            target_probs=np.stack([1.0 - target, target], axis=1),
            q_hat=q_hat,
        )

    def with_target(self, target_probs: np.ndarray, q_hat: np.ndarray | None = None) -> OPEData:
        """These rows with another target policy, pi(a | s_t) of every action (N, A), and its q_hat (N, A)."""
        if self.actions is None:
            raise ParameterError("OPEData.with_target needs OPEData.actions (the logged action's index per row)")
        probs = _probabilities(target_probs, self.n_steps)
        _action_indices(self.actions, self.n_steps, probs.shape[1])
        taken = probs[np.arange(self.n_steps), self.actions]
        return dataclasses.replace(self, target_taken=taken, target_probs=probs, q_hat=q_hat)

    @property
    def n_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def n_trajectories(self) -> int:
        return int(self.lengths.shape[0])

    @cached_property
    def offsets(self) -> np.ndarray:
        """First row of each trajectory, (n_trajectories,) int64."""
        return np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)

    @cached_property
    def log_ratios(self) -> np.ndarray:
        """log pi(a_t|s_t) - log pi_b(a_t|s_t), (N,); -inf where the target policy cannot take a_t."""
        with np.errstate(divide="ignore"):
            ratios: np.ndarray = np.log(self.target_taken) - np.log(self.behavior_taken)
        return ratios

    def _require_events(self, estimator: str) -> np.ndarray:
        if self.events is None:
            raise ParameterError(f"{estimator} needs OPEData.events (connection events per step); it is None")
        return self.events

    def _control_variate(self, estimator: str) -> tuple[np.ndarray, np.ndarray]:
        """The doubly robust model's q_hat(s_t, a_t) and v_hat(s_t) = sum_a pi(a|s_t) q_hat(s_t, a), each (N,)."""
        if self.q_hat is None:
            raise ParameterError(f"{estimator} needs OPEData.q_hat (Q^pi(s, a) of a fitted-Q evaluation); it is None")
        assert self.target_probs is not None and self.actions is not None  # checked on construction
        taken = self.q_hat[np.arange(self.n_steps), self.actions]
        return taken, (self.target_probs * self.q_hat).sum(axis=1)


@dataclass(frozen=True)
class OPEResult:
    """One estimate with its bootstrap interval and effective sample size.

    ``ess_last`` and ``ess_min`` are Kish's effective sample size (sum w)^2 / sum w^2 of the
    estimator's importance weights over the windows alive at a step t: at the last step
    (t = H - 1, where the weights are most uneven) and the smallest over t. With pi = pi_b both
    equal the number of windows. A value far below ``n_windows`` says a few windows carry the
    estimate. The trajectory-wise estimator's weights are the windows' last-step rho at every t.
    """

    estimator: str
    """which estimator (a key of ESTIMATORS)"""
    value: float
    """the estimated value of the target policy over H steps (discounted sum of rewards)"""
    ci_low: float
    """lower end of the percentile bootstrap interval (nan when n_bootstrap = 0)"""
    ci_high: float
    """upper end of the percentile bootstrap interval (nan when n_bootstrap = 0)"""
    confidence: float
    """the interval's nominal coverage"""
    n_bootstrap: int
    """resamples of trajectories behind the interval"""
    ess_last: float
    """Kish effective sample size of the weights at the window's last step"""
    ess_min: float
    """the smallest Kish effective sample size over the steps of a window"""
    n_windows: int
    """windows that entered the estimate"""
    n_trajectories: int
    """trajectories with at least one window"""
    horizon: int
    """H, steps per window"""
    gamma: float
    """discount per step"""
    partial_windows: str
    """how windows at a trajectory's end were treated (OPEConfig.partial_windows)"""
    max_log_weight: float = math.nan
    """the largest log whole-window weight log rho_{H-1} less the log of the mean weight (0 = uniform)"""
    top10_share: float = math.nan
    """the share of all whole-window weight that the ten largest windows carry"""
    supported: bool = True
    """False when ess_last < OPEConfig.min_ess (or < min_ess_share of the windows) or top10_share >
    OPEConfig.max_top10_share: flag, do not rank"""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values; a nan (no interval) becomes None."""
        out = dataclasses.asdict(self)
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}


class OPEEstimator(Protocol):
    """What every estimator of this module is: evaluation rows and a config in, one result out."""

    def __call__(self, data: OPEData, config: OPEConfig | None = None) -> OPEResult: ...


def _stats(data: OPEData, config: OPEConfig, kind: int, values: np.ndarray, log_ratio: np.ndarray) -> Sums:
    j, h = data.n_trajectories, config.horizon
    out = Sums(
        top=np.full((j, h), -np.inf),
        total=np.zeros((j, h)),
        square=np.zeros((j, h)),
        sums=np.zeros((j, values.shape[0], h)),
        alive=np.zeros((j, h), np.int64),
    )
    window_sums(
        log_ratio,
        np.ascontiguousarray(values),
        data.offsets,
        data.lengths,
        h,
        config.partial_windows == "truncate",
        kind,
        out.top,
        out.total,
        out.square,
        out.sums,
        out.alive,
    )
    return out


@dataclass(frozen=True)
class _Plan:
    """An estimator as sum_terms sum_t d_t mean_t(term): each term a log-weight kind, its values and
    its per-step coefficients d (None: gamma^t)."""

    name: str
    terms: tuple[tuple[int, np.ndarray], ...]
    weighted: bool
    log_ratio: np.ndarray
    discounts: tuple[np.ndarray | None, ...] | None = None


def _values(combined: list[Combined], plan: _Plan, gamma: float, horizon: int) -> np.ndarray:
    mean = weighted_mean if plan.weighted else plain_mean
    plain = gamma ** np.arange(horizon)
    discounts = plan.discounts or (None,) * len(combined)
    with np.errstate(invalid="ignore", over="ignore"):
        return np.asarray(
            sum(mean(c, 0) @ (plain if d is None else d) for c, d in zip(combined, discounts, strict=True))
        )


def _window_weight_diagnostics(data: OPEData, config: OPEConfig, log_ratio: np.ndarray) -> tuple[float, float]:
    """(largest log whole-window weight less the log mean weight, share of the ten largest) over all windows."""
    h = config.horizon
    logs = []
    for offset, length in zip(data.offsets, data.lengths, strict=True):
        if length < h:
            continue
        cum = np.concatenate([[0.0], np.cumsum(log_ratio[offset : offset + length])])
        with np.errstate(invalid="ignore"):
            logs.append(cum[h:] - cum[:-h])
    if not logs:
        return math.nan, math.nan
    lw = np.concatenate(logs)
    lw = np.where(np.isnan(lw), -np.inf, lw)
    top = float(lw.max())
    if not np.isfinite(top):
        return math.nan, math.nan
    w = np.exp(lw - top)
    total = float(w.sum())
    top10 = float(np.sort(w)[-10:].sum())
    return float(top - (np.log(total) - np.log(len(w)))), top10 / total


def _run(
    data: OPEData,
    config: OPEConfig | None,
    plan: _Plan,
    stats: list[Sums] | None = None,
    diagnostics: tuple[float, float] | None = None,
) -> OPEResult:
    config = config or OPEConfig()
    if stats is None:
        stats = [_stats(data, config, kind, values[None], plan.log_ratio) for kind, values in plan.terms]
    n_windows = int(stats[0].alive[:, 0].sum())
    if n_windows == 0:
        longest = int(data.lengths.max())
        raise ParameterError(
            f"no full window of horizon={config.horizon}: the longest trajectory has {longest} steps "
            "(use a shorter horizon or partial_windows='truncate')"
        )
    everything = np.ones((1, data.n_trajectories))
    full = [combine(s, everything) for s in stats]
    value = float(_values(full, plan, config.gamma, config.horizon)[0])
    with np.errstate(invalid="ignore", divide="ignore"):
        ess = np.where(full[0].square[0] > 0, full[0].total[0] ** 2 / full[0].square[0], 0.0)
    ess = np.where(full[0].alive[0] > 0, ess, np.nan)

    bearing = np.flatnonzero(stats[0].alive[:, 0] > 0)  # trajectories with at least one window
    low = high = math.nan
    if config.n_bootstrap > 0:
        rng = np.random.default_rng(config.seed)
        draws = rng.multinomial(bearing.size, np.full(bearing.size, 1.0 / bearing.size), size=config.n_bootstrap)
        counts = np.zeros((config.n_bootstrap, data.n_trajectories))
        counts[:, bearing] = draws
        boot = np.concatenate(
            [
                _values(
                    [combine(s, counts[i : i + _BOOTSTRAP_CHUNK]) for s in stats], plan, config.gamma, config.horizon
                )
                for i in range(0, config.n_bootstrap, _BOOTSTRAP_CHUNK)
            ]
        )
        alpha = 1.0 - config.confidence
        low, high = (float(x) for x in np.quantile(boot, [alpha / 2, 1 - alpha / 2]))
    largest, share = diagnostics or _window_weight_diagnostics(data, config, plan.log_ratio)
    ess_last = float(ess[~np.isnan(ess)][-1])
    enough = ess_last >= max(config.min_ess, config.min_ess_share * n_windows)
    supported = bool(enough and not share > config.max_top10_share)
    return OPEResult(
        estimator=plan.name,
        value=value,
        ci_low=low,
        ci_high=high,
        confidence=config.confidence,
        n_bootstrap=config.n_bootstrap,
        ess_last=ess_last,
        ess_min=float(np.nanmin(ess)),
        n_windows=n_windows,
        n_trajectories=int(bearing.size),
        horizon=config.horizon,
        gamma=float(config.gamma),
        partial_windows=config.partial_windows,
        max_log_weight=largest,
        top10_share=share,
        supported=supported,
    )


def _estimate(name: str, data: OPEData, config: OPEConfig | None) -> OPEResult:
    c = config or OPEConfig()
    return _run(data, c, _plan(name, data, c))


def step_wis(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r"""Step-wise weighted importance sampling, paper eq. 6, over windows of H steps.

    .. math:: \hat V = \sum_i \sum_{t=0}^{H-1} \gamma^t \frac{\rho_t^{(i)}}{\sum_j \rho_t^{(j)}} r_t^{(i)}

    with i over the windows (one per start step; see the module docstring for windows at a
    trajectory's end) and the weights in log space.

    The interval is a percentile bootstrap that resamples *trajectories* with replacement and
    recomputes the estimator, normalisation included, inside each resample. Windows are not
    resampled: neighbouring windows share H - 1 of their H steps, so treating them as independent
    would understate the variance by about a factor of H.

    Parameters
    ----------
    data : OPEData
        The evaluation rows with pi(a_t|s_t) and pi_b(a_t|s_t).
    config : OPEConfig or None
        Horizon, discount, partial windows, bootstrap; None for the defaults.

    Returns
    -------
    OPEResult
        ``value`` is the estimate; ``ess_*`` are of the weights rho_t.

    Raises
    ------
    ParameterError
        When no trajectory has a window (all shorter than H with partial_windows='drop').

    Examples
    --------
    Three steps, H = 2 (windows at steps 0 and 1), ratios 1.5, 0.5, 1.5: at t = 0 the weights are
    1.5 and 0.5 on rewards 1 and 2, at t = 1 they are 0.75 and 0.75 on rewards 2 and 3.

    >>> import numpy as np
    >>> data = OPEData(rewards=np.array([1.0, 2.0, 3.0]), target_taken=np.array([0.75, 0.25, 0.75]),
    ...                behavior_taken=np.full(3, 0.5), lengths=np.array([3]))
    >>> step_wis(data, OPEConfig(horizon=2, gamma=0.5, n_bootstrap=0)).value  # 1.25 + 0.5 * 2.5
    2.5
    """
    return _estimate("step_wis", data, config)


def trajectory_wis(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r"""Trajectory-wise weighted importance sampling: each window weighted by its whole-window ratio.

    .. math:: \hat V = \sum_i \frac{\rho_{H-1}^{(i)}}{\sum_j \rho_{H-1}^{(j)}} \sum_{t=0}^{H-1} \gamma^t r_t^{(i)}

    With ``partial_windows='truncate'`` a cut window's weight is its rho at its own last step,
    normalised at each t over the windows alive at t. Interval as in :func:`step_wis`.
    """
    return _estimate("trajectory_wis", data, config)


def per_decision_is(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r"""Per-decision importance sampling (unweighted), unbiased with the true pi_b.

    .. math:: \hat V = \frac1n \sum_i \sum_{t=0}^{H-1} \gamma^t \rho_t^{(i)} r_t^{(i)}

    (1/n_t over the windows alive at t with ``partial_windows='truncate'``). Its variance grows
    with the spread of rho_t, which at 40 Hz is huge: prefer the weighted estimators. ``inf``
    when the estimate is beyond float64. Interval as in :func:`step_wis`.
    """
    return _estimate("per_decision_is", data, config)


def weighted_dr(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r"""Weighted doubly robust (Thomas & Brunskill 2016) with a fitted-Q model of the target policy.

    .. math::

        \hat V = \sum_{t=0}^{H-1} \gamma^t \sum_i \Big( w_t^{(i)} \big(r_t^{(i)} - \hat q(s_t^{(i)}, a_t^{(i)})\big)
            + w_{t-1}^{(i)} \hat v(s_t^{(i)}) \Big)

    with :math:`w_t = \rho_t / \sum_j \rho_t^{(j)}`, :math:`w_{-1} = 1/n` and
    :math:`\hat v(s) = \sum_a \pi(a|s) \hat q(s, a)`; ``data.q_hat`` must be set. A good
    :math:`\hat q` removes most of the weights' variance; a bad one costs little (consistent
    like step-WIS). Interval as in :func:`step_wis`.
    """
    return _estimate("weighted_dr", data, config)


def per_decision_dr(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r"""Per-decision doubly robust (Jiang & Li 2016): :func:`weighted_dr` with :math:`w_t = \rho_t / n`.

    Exactly unbiased for the H-step value from the windows' start-state distribution when pi_b is
    the true behaviour policy, whatever ``data.q_hat``; with the true Q its variance is that of the
    transitions alone. Interval as in :func:`step_wis`.
    """
    return _estimate("per_decision_dr", data, config)


def behavior_value(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r"""The behaviour data's own value: step-WIS with pi = pi_b, the mean discounted window return.

    .. math:: \hat V = \frac1n \sum_i \sum_{t=0}^{H-1} \gamma^t r_t^{(i)}

    (paper: "the batch data consists of an average value of 21.47"). ``data.target_taken`` is not
    used. Interval as in :func:`step_wis`; the ESS is the number of windows.
    """
    return _estimate("behavior_value", data, config)


def _causal_terms(
    data: OPEData, config: OPEConfig, estimator: str
) -> tuple[list[tuple[int, np.ndarray]], list[np.ndarray]]:
    r"""The causal decomposition of a window's return into its events (``backchannel.reward``).

    Term 1: the events at window steps t < H - 1, each weighted by :math:`c_t / T` and by
    :math:`\rho_{0:t}`; term 2: at t = H - 1, :math:`X_u / T` with :math:`X_u = \sum_{j<W} c_{H-1+j} n_{u+j}`,
    the events from the window's last step to the end of its reward's look-ahead (all weighted by
    the whole window's :math:`\rho_{0:H-1}`: after the window the behaviour acts again).
    """
    from backchannel.reward import event_kernel

    events = data._require_events(estimator)
    h, w = config.horizon, config.window
    c = event_kernel(h, w, config.gamma)
    tail_kernel = c[h - 1 :]
    tail = np.empty_like(events)
    for offset, length in zip(data.offsets, data.lengths, strict=True):
        seg = events[offset : offset + length]
        full = np.convolve(seg, tail_kernel[::-1], mode="full")  # X_u = sum_j k_j n_{u+j}, cut at the end
        tail[offset : offset + length] = full[len(tail_kernel) - 1 : len(tail_kernel) - 1 + length]
    inside = np.where(np.arange(h) < h - 1, c[:h], 0.0) / config.window_s
    last = np.where(np.arange(h) == h - 1, 1.0 / config.window_s, 0.0)
    return [(STEP, events), (STEP, tail)], [inside, last]


def causal_wis(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r"""Causal per-event weighted importance sampling: each connection event weighted by the actions before it.

    A future-aligned pace makes :math:`r_t` depend on the actions of the next W steps, so paper
    eq. 6's :math:`\rho_{0:t} r_t` estimates "pi until t, the behaviour after" rather than the
    window's value. Written over events (``backchannel.reward``), the window's return is
    :math:`\frac1T \sum_k c_k n_{s+k}`; an event k steps in depends on the actions up to
    :math:`\min(k, H - 1)` of the window (after it, the behaviour acts, as in the truth), so

    .. math:: \hat V = \frac1T \sum_{k=0}^{H+W-2} c_k \sum_i w^{(i)}_{\min(k, H-1)} n^{(i)}_{s+k},

    with :math:`w_t` normalised over the windows at t. ``data.events`` must be set. Consistent for
    the value that the simulator's window truth measures; interval as in :func:`step_wis`.
    """
    return _estimate("causal_wis", data, config)


def causal_wdr(data: OPEData, config: OPEConfig | None = None) -> OPEResult:
    r""":func:`causal_wis` with the doubly robust control variate of :func:`weighted_dr`.

    .. math:: \hat V = \hat V_{\text{causal-WIS}} + \sum_t \gamma^t \sum_i \big(w_{t-1}^{(i)} \hat v(s_t^{(i)})
        - w_t^{(i)} \hat q(s_t^{(i)}, a_t^{(i)})\big)

    Each added term has mean zero under the behaviour whatever :math:`\hat q` (a fitted-Q
    evaluation of the target), so the estimator stays consistent; a good :math:`\hat q` lowers the
    variance. ``data.events`` and ``data.q_hat`` must be set.
    """
    return _estimate("causal_wdr", data, config)


ESTIMATORS: dict[str, OPEEstimator] = {
    "causal_wis": causal_wis,
    "causal_wdr": causal_wdr,
    "step_wis": step_wis,
    "trajectory_wis": trajectory_wis,
    "per_decision_is": per_decision_is,
    "weighted_dr": weighted_dr,
    "per_decision_dr": per_decision_dr,
    "behavior_value": behavior_value,
}
"""The estimators by name (the name each puts in OPEResult.estimator)."""

DOUBLY_ROBUST = ("causal_wdr", "weighted_dr", "per_decision_dr")
"""The estimators that need OPEData.q_hat (and target_probs)."""


def _plan(name: str, data: OPEData, config: OPEConfig) -> _Plan:
    """Estimator ``name`` as its terms: which log-weight kind weighs which values (and with which discounts)."""
    if name in ("causal_wis", "causal_wdr"):
        terms, discounts = _causal_terms(data, config, name)
        if name == "causal_wdr":
            taken, v_hat = data._control_variate(name)
            terms += [(STEP, -taken), (PREVIOUS, v_hat)]
            discounts += [None, None]  # type: ignore[list-item]
        return _Plan(name, tuple(terms), True, data.log_ratios, tuple(discounts))
    if name in ("weighted_dr", "per_decision_dr"):
        taken, v_hat = data._control_variate(name)
        return _Plan(name, ((STEP, data.rewards - taken), (PREVIOUS, v_hat)), name == "weighted_dr", data.log_ratios)
    if name == "behavior_value":
        return _Plan(name, ((STEP, data.rewards),), True, np.zeros(data.n_steps))
    kind = FINAL if name == "trajectory_wis" else STEP
    return _Plan(name, ((kind, data.rewards),), name != "per_decision_is", data.log_ratios)


def estimate_many(data: OPEData, config: OPEConfig | None, names: Sequence[str]) -> dict[str, OPEResult]:
    """Several estimators of one ``data`` at once: each result equals ``ESTIMATORS[name](data, config)``.

    Most of an estimate's cost is the windows' weights: one exponential per window and step, for
    every term of every estimator. Here the terms that share a log-weight kind and the same ratios
    are summed in one pass over the weights (their values stacked), and the weight diagnostics are
    computed once per set of ratios: for the seven estimators ``evaluate`` runs, 4 passes instead of 13.
    """
    c = config or OPEConfig()
    unknown = [name for name in names if name not in ESTIMATORS]
    if unknown:
        raise ParameterError(f"unknown estimator(s) {', '.join(unknown)}; choose among {', '.join(ESTIMATORS)}")
    plans = {name: _plan(name, data, c) for name in names}
    ratios: dict[int, np.ndarray] = {}
    groups: dict[tuple[int, int], list[np.ndarray]] = {}
    for plan in plans.values():
        ratios[id(plan.log_ratio)] = plan.log_ratio
        for kind, values in plan.terms:
            groups.setdefault((kind, id(plan.log_ratio)), []).append(values)
    stacked = {key: _stats(data, c, key[0], np.stack(values), ratios[key[1]]) for key, values in groups.items()}
    diagnostics = {key: _window_weight_diagnostics(data, c, log_ratio) for key, log_ratio in ratios.items()}
    used = dict.fromkeys(groups, 0)
    results = {}
    for name, plan in plans.items():
        stats = []
        for kind, _ in plan.terms:
            key = (kind, id(plan.log_ratio))
            whole, i = stacked[key], used[key]
            used[key] += 1
            stats.append(dataclasses.replace(whole, sums=whole.sums[:, i : i + 1]))
        results[name] = _run(data, c, plan, stats, diagnostics[id(plan.log_ratio)])
    return results
