"""The compiled weight kernels of :mod:`backchannel.evaluate._ope`: per trajectory and window step, the
log-space sums of the windows' importance weights, and their combination over a multiset of trajectories.

See the estimators' module for what the sums are for (its "Log space" and "Per-trajectory statistics").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

__all__ = [
    "FINAL",
    "PREVIOUS",
    "STEP",
    "Combined",
    "Sums",
    "combine",
    "exp_shifted",
    "plain_mean",
    "weighted_mean",
    "window_sums",
]

# Which log-weight a sum at step t uses: rho_t, rho_{t-1} (rho_{-1} = 1) or the window's last rho.
STEP, PREVIOUS, FINAL = 0, 1, 2


# exp(y) for y <= 0 as a loop LLVM can vectorise (no libm call): y = k ln 2 + r, |r| <= ln 2 / 2, a
# degree-13 Taylor polynomial for e^r (error < 1e-17) and 2^k from its exponent bits. Within 2.3e-16
# of math.exp on [-708, 0]; below -708 (e^y < 3e-308, nothing next to the max's e^0 = 1) it is 0.
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_TAYLOR = tuple(1.0 / math.factorial(i) for i in range(14))
_FAST = {"reassoc", "contract"}


@numba.njit(cache=True, nogil=True, fastmath={"contract"})  # no reassociation: it would undo the r split
def exp_shifted(log_weight: np.ndarray, shift: float, n: int, out: np.ndarray, bits: np.ndarray) -> None:
    """out[:n] = exp(log_weight[:n] - shift), for arguments <= 0 (-inf gives 0)."""  # pragma: no cover - compiled
    c = _TAYLOR
    for s in range(n):
        y = log_weight[s] - shift
        tiny = y < -708.0
        y = max(y, -708.0)
        k = np.floor(y * _LOG2E + 0.5)
        r = y - k * _LN2_HI - k * _LN2_LO
        p = c[13]
        p = p * r + c[12]
        p = p * r + c[11]
        p = p * r + c[10]
        p = p * r + c[9]
        p = p * r + c[8]
        p = p * r + c[7]
        p = p * r + c[6]
        p = p * r + c[5]
        p = p * r + c[4]
        p = p * r + c[3]
        p = p * r + c[2]
        p = p * r + c[1]
        p = p * r + c[0]
        bits[s] = (np.int64(k) + 1023) << 52
        out[s] = 0.0 if tiny else p
    scale = bits.view(np.float64)
    for s in range(n):
        out[s] *= scale[s]


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def window_sums(
    log_ratio: np.ndarray,
    values: np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
    horizon: int,
    truncate: bool,
    kind: int,
    top: np.ndarray,
    total: np.ndarray,
    square: np.ndarray,
    sums: np.ndarray,
    alive: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per trajectory j and window step t, over the windows of j alive at t (a prefix of the starts):
    ``top[j, t]`` the largest log-weight m, ``total`` = sum e^(lw - m), ``square`` = sum e^(2 (lw - m)),
    ``sums[j, c, t]`` = sum e^(lw - m) values[c, start + t], ``alive`` their number. The log-weight lw
    is log rho_t (kind 0), log rho_{t-1} (1; 0 at t = 0) or the window's last log rho (2).

    The loop runs over t outside and window starts inside, so log rho_t of every window is one add
    to its log rho_{t-1}, and each inner loop is a pass over a contiguous vector.
    """
    n_values = values.shape[0]
    for j in range(lengths.shape[0]):
        first = offsets[j]
        length = lengths[j]
        starts = length if truncate else length - horizon + 1
        if starts <= 0:
            continue
        log_rho = np.zeros(starts)
        if kind == 2:
            for t in range(horizon):
                for s in range(min(starts, length - t)):
                    log_rho[s] += log_ratio[first + s + t]
        weight = np.empty(starts)
        bits = np.empty(starts, np.int64)
        for t in range(horizon):
            n_alive = min(starts, length - t)
            if n_alive <= 0:
                break
            lw = log_rho
            if kind == 0:
                for s in range(n_alive):
                    log_rho[s] += log_ratio[first + s + t]
            m = -np.inf
            for s in range(n_alive):
                m = max(m, lw[s])
            top[j, t] = m
            alive[j, t] = n_alive
            if m > -np.inf:
                exp_shifted(lw, m, n_alive, weight, bits)
                acc = 0.0
                acc2 = 0.0
                for s in range(n_alive):
                    acc += weight[s]
                    acc2 += weight[s] * weight[s]
                total[j, t] = acc
                square[j, t] = acc2
                for c in range(n_values):
                    row = values[c, first + t : first + t + n_alive]
                    acc = 0.0
                    for s in range(n_alive):
                        acc += weight[s] * row[s]
                    sums[j, c, t] = acc
            if kind == 1:
                for s in range(n_alive):
                    log_rho[s] += log_ratio[first + s + t]


@dataclass(frozen=True)
class Sums:
    """Per-trajectory sums of one log-weight kind (see window_sums); all (J, H) or (J, C, H)."""

    top: np.ndarray
    total: np.ndarray
    square: np.ndarray
    sums: np.ndarray
    alive: np.ndarray


@dataclass(frozen=True)
class Combined:
    """Sums over the windows of a multiset of trajectories, per resample b: (B, H) or (B, C, H)."""

    top: np.ndarray
    total: np.ndarray
    square: np.ndarray
    sums: np.ndarray
    alive: np.ndarray


def combine(stats: Sums, counts: np.ndarray) -> Combined:
    """Add the trajectories' sums with multiplicities ``counts`` (B, J), rescaled to a common max per t."""
    used = (counts[:, :, None] > 0) & (stats.top[None] > -np.inf)  # (B, J, H)
    top = np.where(used, stats.top[None], -np.inf).max(axis=1)  # (B, H)
    shift = np.where(np.isfinite(top), top, 0.0)
    scale = np.exp(np.where(used, stats.top[None] - shift[:, None, :], -np.inf))  # (B, J, H), <= 1
    weight = counts[:, :, None] * scale
    return Combined(
        top=top,
        total=np.einsum("bjh,jh->bh", weight, stats.total),
        square=np.einsum("bjh,jh->bh", counts[:, :, None] * scale * scale, stats.square),
        sums=np.einsum("bjh,jch->bch", weight, stats.sums),
        alive=np.einsum("bj,jh->bh", counts.astype(np.float64), stats.alive.astype(np.float64)),
    )


def weighted_mean(c: Combined, index: int) -> np.ndarray:
    """sum_i w_t^(i) x_t^(i) with w normalised over the windows alive at t; 0 where every weight is 0."""
    positive = c.total > 0
    return np.where(positive, c.sums[:, index] / np.where(positive, c.total, 1.0), 0.0)


def plain_mean(c: Combined, index: int) -> np.ndarray:
    """(1 / n_t) sum_i rho_t^(i) x_t^(i), put together in log space; inf where it leaves float64."""
    x = c.sums[:, index]
    keep = (x != 0) & (c.alive > 0) & np.isfinite(c.top)
    with np.errstate(divide="ignore", over="ignore"):
        log_size = np.where(keep, np.log(np.abs(np.where(keep, x, 1.0))), 0.0)
        log_size += np.where(keep, c.top - np.log(np.where(keep, c.alive, 1.0)), 0.0)
        return np.where(keep, np.sign(x) * np.exp(log_size), 0.0)
