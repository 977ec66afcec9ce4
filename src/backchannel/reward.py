r"""The engagement reward: which connection events count, and the pace maths (pure numpy, low in the order).

Connection events (CEs) are points in time: mutual facial gaze onsets, adjacency pairs (a turn that
starts within ``adjacency_gap_s`` of the partner's turn end), and backchannel onsets (laugh, smile,
nod, head shake). The reward at every step is the *pace*, the CEs in a window of ``window_s``
divided by ``window_s`` (1 / MTBCE). By default only the **user's** backchannels count, beside the
mutual events: the paper's reward "comes from the engagement measures of the user", and counting
the agent's own laughs would let a policy buy reward by laughing often (docs/design.md).

One definition serves the dataset (recorded dialogs), the simulator's ground truth and its
environment, so the three cannot disagree. A future-aligned pace looks ahead, so

.. math::

    \sum_{t=0}^{H-1} \gamma^t r_{s+t} = \frac1T \sum_{k=0}^{H+W-2} c_k\, n_{s+k}, \qquad
    c_k = \sum_{t=\max(0, k-W+1)}^{\min(H-1, k)} \gamma^t,

with :math:`n_u` the CEs at step u and W the window in steps: :func:`event_kernel` gives
:math:`c`, the weight of a CE k steps into a window. Estimators that weight each CE by the actions
before it need exactly this decomposition (``evaluate``'s causal estimators).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from backchannel.config import config_from_dict, config_to_dict
from backchannel.errors import ParameterError, field_error_if

__all__ = [
    "BACKCHANNEL_KINDS",
    "CE_KINDS",
    "MUTUAL_KINDS",
    "RewardConfig",
    "counted_events",
    "event_kernel",
    "pace",
    "window_returns",
]

CE_KINDS = ("mutual_gaze", "adjacency_pair", "laugh", "smile", "nod", "head_shake")
"""every connection-event kind, in the order of the per-kind arrays (dataset ``events.npy``, sim ``StepOut.events``)"""
MUTUAL_KINDS = ("mutual_gaze", "adjacency_pair")
"""kinds that belong to both persons at once"""
BACKCHANNEL_KINDS = ("laugh", "smile", "nod", "head_shake")
"""kinds that one person does"""


@dataclass(frozen=True)
class RewardConfig:
    r"""Which connection events count and how they become the reward.

    .. math:: r_t = \frac{|\{\text{CE} \in [t, t + T)\}|}{T} \quad (\text{pace} = 1 / \text{MTBCE})

    References:
        C. Rich et al., "Recognizing engagement in human-robot interaction", HRI 2010.
        N. Hussain et al., ACII 2019 (T = 15 s; the engagement measures of the user).
    """

    kinds: tuple[str, ...] = CE_KINDS
    """connection-event kinds that count (any of mutual_gaze, adjacency_pair, laugh, smile, nod, head_shake)"""
    whose: Literal["environment", "both", "agent"] = "environment"
    """whose backchannels count: the user's (environment, the default), both persons', or the agent's
    (mutual gaze and adjacency pairs belong to both and always count when their kind is chosen)"""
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
            raise ParameterError(f"RewardConfig.whose={self.whose!r} must be environment|both|agent")
        if self.alignment not in ("future", "past", "centered"):
            raise ParameterError(f"RewardConfig.alignment={self.alignment!r} must be future|past|centered")
        field_error_if(not self.window_s > 0, self, "window_s", "must be > 0")
        if self.adjacency_gap_s < 0 or self.laugh_merge_s < 0:
            raise ParameterError("RewardConfig.adjacency_gap_s and laugh_merge_s must be >= 0")

    def window_steps(self, step_s: float) -> int:
        """W, the pace window in steps (at least 1)."""
        return max(1, int(round(self.window_s / step_s)))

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


def counted_events(events: np.ndarray, config: RewardConfig) -> np.ndarray:
    """CEs that count under ``config`` from per-kind, per-person counts.

    ``events`` is (..., len(CE_KINDS), 2): counts of each kind (CE_KINDS order) of the user (column 0)
    and the agent (column 1); a mutual kind's count stands in both columns. Returns (...,) int64.
    """
    e = np.asarray(events)
    if e.shape[-2:] != (len(CE_KINDS), 2):
        raise ParameterError(f"events have shape {e.shape}; expected (..., {len(CE_KINDS)}, 2)")
    total = np.zeros(e.shape[:-2], np.int64)
    for k, kind in enumerate(CE_KINDS):
        if kind not in config.kinds:
            continue
        if kind in MUTUAL_KINDS or config.whose == "environment":
            total += e[..., k, 0]
        elif config.whose == "agent":
            total += e[..., k, 1]
        else:
            total += e[..., k, 0] + e[..., k, 1]
    return total


def pace(ce_per_step: np.ndarray, *, step_s: float, config: RewardConfig | None = None) -> np.ndarray:
    """The reward at every step from CE counts per step: CEs in the window / its length in seconds.

    Windows are truncated at the ends of the dialog (the count is of what exists; the divisor stays T).
    """
    c = config or RewardConfig()
    n = len(ce_per_step)
    w = c.window_steps(step_s)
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


def window_returns(
    ce_per_step: np.ndarray,
    *,
    step_s: float,
    config: RewardConfig | None = None,
    horizon: int = 200,
    gamma: float = 0.99,
) -> np.ndarray:
    """Discounted return over ``horizon`` steps of the pace, from every start of one dialog: (n - H + 1,)."""
    reward = pace(ce_per_step, step_s=step_s, config=config).astype(np.float64)
    kernel = gamma ** np.arange(horizon)
    return np.asarray(np.convolve(reward, kernel[::-1], mode="valid"), dtype=np.float64)


def event_kernel(horizon: int, window: int, gamma: float) -> np.ndarray:
    r"""(H + W - 1,) :math:`c_k`: how much a CE k steps into a window adds to its discounted return, times T.

    A future-aligned pace over W steps counts a CE at offset k in the rewards of steps
    :math:`\max(0, k - W + 1) .. \min(H - 1, k)` (see the module docstring).
    """
    if horizon < 1 or window < 1:
        raise ParameterError(f"event_kernel needs horizon >= 1 and window >= 1, found {horizon}, {window}")
    discount = np.concatenate([[0.0], np.cumsum(gamma ** np.arange(horizon))])  # prefix sums
    k = np.arange(horizon + window - 1)
    lo = np.maximum(0, k - window + 1)
    hi = np.minimum(horizon - 1, k)
    return np.asarray(discount[hi + 1] - discount[lo], np.float64)
