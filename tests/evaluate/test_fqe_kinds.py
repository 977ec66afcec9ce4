"""Fitted-Q evaluation over K + 1 actions against the closed-form Q^pi of a small chain."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from backchannel.errors import ParameterError
from backchannel.evaluate import FQEConfig, fit_fqe_many

P = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.3, 0.0, 0.7]])  # actions do not move the chain
R = np.array([[0.1, 0.0, 0.3, -0.2], [0.2, 1.0, 0.0, 0.5], [0.0, -0.5, 0.4, 0.1]])  # r(s, a), 4 actions


def four_action_rows(rng: np.random.Generator, trajectories: int, length: int) -> tuple[Any, list[Any]]:
    """What FQE reads of a dataset (states, actions, rewards by row) and its trajectories, for K = 3."""
    states, actions, rewards, spans = [], [], [], []
    for j in range(trajectories):
        s = np.zeros(length, np.int64)
        for t in range(1, length):
            s[t] = rng.choice(3, p=P[s[t - 1]])
        a = rng.integers(0, 4, length)
        states.append(np.eye(3, dtype=np.float32)[s] + rng.normal(0, 0.01, (length, 3)).astype(np.float32))
        actions.append(a.astype(np.uint8))
        rewards.append(R[s, a].astype(np.float32))
        spans.append(SimpleNamespace(offset=j * length, length=length))
    columns = {"states": states, "actions": actions, "rewards": rewards}
    data = SimpleNamespace(**{name: np.concatenate(parts) for name, parts in columns.items()})
    return data, spans


def closed_form_q(pi: np.ndarray, gamma: float) -> np.ndarray:
    """Q^pi (3, 4) of a state-dependent policy pi (3, 4): v = (I - gamma P)^-1 sum_a pi R, Q = R + gamma P v."""
    v = np.linalg.solve(np.eye(3) - gamma * P, (pi * R).sum(axis=1))
    return R + gamma * (P @ v)[:, None]


def test_fqe_recovers_the_q_of_a_policy_over_four_actions() -> None:
    data, spans = four_action_rows(np.random.default_rng(0), 3, 6000)
    s = data.states.argmax(axis=1)
    pis = np.array(
        [
            [[0.1, 0.6, 0.2, 0.1], [0.0, 0.1, 0.1, 0.8], [0.25, 0.25, 0.25, 0.25]],
            [[1.0, 0.0, 0.0, 0.0], [0.2, 0.7, 0.1, 0.0], [0.0, 0.0, 0.5, 0.5]],
        ]
    )
    gamma = 0.9
    config = FQEConfig(updates=3000, gamma=gamma, lr=3e-3, target_update=100)
    q = fit_fqe_many(data, spans, pis[:, s], config)
    assert q.shape == (2, len(s), 4)
    for pi, q_fit in zip(pis, q, strict=True):
        q_true = closed_form_q(pi, gamma)
        error = np.abs(q_fit - q_true[s]).max(axis=0)
        assert np.all(error < 0.05 * np.abs(q_true).max()), (error, q_true)
    with pytest.raises(ParameterError, match=r"expected \(policies, \d+, A\)"):
        fit_fqe_many(data, spans, pis[0, s])
    with pytest.raises(ParameterError, match="log action 3; target_probs has 3 actions"):
        fit_fqe_many(data, spans, pis[:1, s, :3])
