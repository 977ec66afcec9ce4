"""OPEData over the logged action's probabilities: one kind gives the laugh estimates, K kinds get the
doubly robust ones, and bad rows are refused with a typed error."""

from __future__ import annotations

import numpy as np
import pytest

from backchannel.errors import BackchannelError, ParameterError
from backchannel.evaluate._ope import (
    OPEConfig,
    OPEData,
    per_decision_dr,
    step_wis,
    trajectory_wis,
    weighted_dr,
)

# A tiny hand-made laugh batch: trajectories of 4 and 3 steps; windows of H = 2 start at 0-2 and 4-5.
LENGTHS = np.array([4, 3])
REWARDS = np.array([0.5, 1.0, -0.25, 2.0, 0.75, 0.0, 1.5])
LAUGHED = np.array([1, 0, 0, 1, 0, 1, 0])
P_TARGET = np.array([0.9, 0.2, 0.0, 0.6, 0.3, 0.95, 0.5])  # pi(laugh | s_t)
P_BEHAVIOR = np.array([0.3, 0.1, 0.4, 0.5, 0.2, 0.6, 0.25])  # pi_b(laugh | s_t)
Q_HAT = np.array([[1.0, 2.0], [0.5, -1.0], [3.0, 0.0], [0.25, 0.75], [-2.0, 1.0], [0.0, 0.5], [1.0, 1.0]])
H, GAMMA = 2, 0.9


def windows(lengths: np.ndarray, horizon: int) -> list[np.ndarray]:
    """The rows of every full window."""
    out, first = [], 0
    for length in lengths:
        out += [np.arange(first + s, first + s + horizon) for s in range(length - horizon + 1)]
        first += length
    return out


def laugh_reference() -> dict[str, float]:
    """Step-WIS, trajectory-WIS and weighted DR of the batch, with the laugh formulas of the binary path."""
    ratio = np.where(LAUGHED == 1, P_TARGET / P_BEHAVIOR, (1 - P_TARGET) / (1 - P_BEHAVIOR))
    q_taken = np.where(LAUGHED == 1, Q_HAT[:, 1], Q_HAT[:, 0])
    v_hat = (1 - P_TARGET) * Q_HAT[:, 0] + P_TARGET * Q_HAT[:, 1]
    rows = np.stack(windows(LENGTHS, H))  # (n, H)
    rho = np.cumprod(ratio[rows], axis=1)
    before = np.hstack([np.ones((len(rows), 1)), rho[:, :-1]])
    discount = GAMMA ** np.arange(H)
    step = (rho * REWARDS[rows]).sum(axis=0) / rho.sum(axis=0)
    final = rho[:, -1:] / rho[:, -1].sum()
    dr = (rho * (REWARDS - q_taken)[rows]).sum(axis=0) / rho.sum(axis=0)
    dr += (before * v_hat[rows]).sum(axis=0) / before.sum(axis=0)
    return {
        "step_wis": float(step @ discount),
        "trajectory_wis": float((final * REWARDS[rows]).sum(axis=0) @ discount),
        "weighted_dr": float(dr @ discount),
    }


def test_one_kind_gives_the_estimates_of_the_laugh_path() -> None:
    config = OPEConfig(horizon=H, gamma=GAMMA, n_bootstrap=0)
    expected = laugh_reference()
    laugh = OPEData.binary(REWARDS, LAUGHED, P_TARGET, P_BEHAVIOR, LENGTHS, q_hat=Q_HAT)
    probs = np.stack([1 - P_TARGET, P_TARGET], axis=1)
    rows = np.arange(len(REWARDS))
    general = OPEData(
        REWARDS,
        probs[rows, LAUGHED],
        np.where(LAUGHED == 1, P_BEHAVIOR, 1 - P_BEHAVIOR),
        LENGTHS,
        actions=LAUGHED,
        target_probs=probs,
        q_hat=Q_HAT,
    )
    estimators = {"step_wis": step_wis, "trajectory_wis": trajectory_wis, "weighted_dr": weighted_dr}
    for data in (laugh, general):
        for name, estimate in estimators.items():
            assert estimate(data, config).value == pytest.approx(expected[name], rel=1e-12, abs=1e-12), name


def test_doubly_robust_for_three_kinds_is_the_direct_sum() -> None:
    """K = 3 (four actions): v_hat(s) = sum_a pi(a|s) q_hat(s, a) and q_hat(s, a_t), written out."""
    lengths = np.array([3, 4])
    rewards = np.array([1.0, 0.0, 2.0, 0.5, -1.0, 0.25, 1.0])
    actions = np.array([0, 3, 1, 2, 0, 0, 3])
    target = np.array(
        [
            [0.7, 0.1, 0.1, 0.1],
            [0.25, 0.25, 0.0, 0.5],
            [0.4, 0.4, 0.2, 0.0],
            [0.1, 0.2, 0.3, 0.4],
            [1.0, 0.0, 0.0, 0.0],
            [0.5, 0.0, 0.5, 0.0],
            [0.6, 0.1, 0.1, 0.2],
        ]
    )
    behavior_taken = np.array([0.9, 0.05, 0.1, 0.02, 0.8, 0.85, 0.04])
    q_hat = np.arange(28, dtype=float).reshape(7, 4) / 10 - 1.0
    data = OPEData(
        rewards,
        target[np.arange(7), actions],
        behavior_taken,
        lengths,
        actions=actions,
        target_probs=target,
        q_hat=q_hat,
    )
    ratio = [target[i, actions[i]] / behavior_taken[i] for i in range(7)]
    v_hat = [sum(target[i, a] * q_hat[i, a] for a in range(4)) for i in range(7)]
    residual = [rewards[i] - q_hat[i, actions[i]] for i in range(7)]
    weighted = plain = 0.0
    starts = windows(lengths, H)
    for t in range(H):
        rho = [float(np.prod([ratio[r] for r in w[: t + 1]])) for w in starts]
        before = [float(np.prod([ratio[r] for r in w[:t]])) for w in starts]
        x = [residual[w[t]] for w in starts]
        v = [v_hat[w[t]] for w in starts]
        weighted += GAMMA**t * (np.dot(rho, x) / sum(rho) + np.dot(before, v) / sum(before))
        plain += GAMMA**t * (np.dot(rho, x) + np.dot(before, v)) / len(starts)
    config = OPEConfig(horizon=H, gamma=GAMMA, n_bootstrap=0)
    assert weighted_dr(data, config).value == pytest.approx(weighted, rel=1e-12)
    assert per_decision_dr(data, config).value == pytest.approx(plain, rel=1e-12)
    swapped = data.with_target(target[:, ::-1].copy(), q_hat)  # another policy over the same rows
    assert np.array_equal(swapped.target_taken, target[np.arange(7), 3 - actions])
    assert weighted_dr(swapped, config).value != pytest.approx(weighted, rel=1e-6)


def good_rows() -> dict[str, object]:
    probs = np.tile([0.5, 0.3, 0.2], (10, 1))
    actions = np.r_[np.zeros(5, np.int64), np.full(5, 2)]
    return {
        "rewards": np.zeros(10),
        "target_taken": probs[np.arange(10), actions],
        "behavior_taken": np.full(10, 0.5),
        "lengths": np.array([4, 6]),
        "actions": actions,
        "target_probs": probs,
        "q_hat": np.zeros((10, 3)),
    }


def test_good_rows_pass() -> None:
    assert OPEData(**good_rows()).target_probs.shape == (10, 3)  # type: ignore[arg-type, union-attr]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"target_taken": np.r_[np.full(9, 0.5), 1.5]}, r"target_taken must be in \[0, 1\]; found 1.5 at row 9"),
        ({"behavior_taken": np.r_[np.full(9, 0.5), 0.0]}, r"behavior_taken must be in \(0, 1\].*found 0.0 at row 9"),
        ({"target_probs": np.full(10, 0.5)}, r"target_probs has shape \(10,\); expected \(N, A\) = \(10, A\)"),
        ({"target_probs": np.tile([0.5, 0.3, 0.1], (10, 1))}, "target_probs rows must sum to 1; row 0 sums to 0.9"),
        ({"target_probs": np.tile([1.5, -0.3, -0.2], (10, 1))}, r"target_probs must be in \[0, 1\]; found \[1.5"),
        ({"target_probs": np.tile([np.nan, 0.5, 0.5], (10, 1))}, "target_probs must be finite; found"),
        ({"actions": np.r_[np.zeros(9), 3]}, "actions must be < A = 3"),
        ({"actions": np.r_[np.zeros(9), 0.5]}, r"actions must be action indices \(whole numbers >= 0\); found 0.5"),
        ({"target_taken": np.full(10, 0.5)}, r"target_taken must be target_probs at the logged action.*at row 5"),
        ({"q_hat": np.zeros((10, 4))}, r"q_hat has shape \(10, 4\); expected \(N, A\) = \(10, 3\)"),
        ({"q_hat": np.r_[np.zeros((9, 3)), [[0.0, np.inf, 0.0]]]}, "q_hat must be finite; found .* at row 9"),
        ({"target_probs": None}, "q_hat needs OPEData.target_probs"),
        ({"actions": None}, "target_probs needs OPEData.actions"),
    ],
)
def test_bad_rows_say_what_they_found(change: dict[str, object], message: str) -> None:
    with pytest.raises(ParameterError, match=message) as caught:
        OPEData(**{**good_rows(), **change})  # type: ignore[arg-type]
    assert isinstance(caught.value, BackchannelError)


def test_another_target_is_checked_as_the_first() -> None:
    data = OPEData(**good_rows())  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match=r"target_probs has shape \(9, 3\); expected \(N, A\) = \(10, A\)"):
        data.with_target(np.tile([0.5, 0.3, 0.2], (9, 1)))
    with pytest.raises(ParameterError, match="actions must be < A = 2"):
        data.with_target(np.tile([0.5, 0.5], (10, 1)))
    with pytest.raises(ParameterError, match="rows must sum to 1"):
        data.with_target(np.tile([0.5, 0.3, 0.3], (10, 1)))
    bare = OPEData(np.zeros(3), np.full(3, 0.5), np.full(3, 0.5), np.array([3]))
    with pytest.raises(ParameterError, match="with_target needs OPEData.actions"):
        bare.with_target(np.full((3, 2), 0.5))


def test_a_probability_outside_the_unit_interval_by_rounding_is_clipped() -> None:
    """1 - (sum of the other actions) can come out at -1e-17: rounding, not a bad policy."""
    rows = good_rows()
    probs = np.array(rows["target_probs"])
    probs[0] = [-1e-17, 0.6, 0.4 + 1e-17]
    given = probs.copy()
    actions = np.array(rows["actions"])
    actions[0] = 1
    taken = probs[np.arange(10), actions]
    data = OPEData(**{**rows, "target_probs": probs, "actions": actions, "target_taken": taken})  # type: ignore[arg-type]
    assert data.target_probs is not None and data.target_probs[0, 0] == 0.0
    assert np.array_equal(probs, given)  # the caller's array is left alone
