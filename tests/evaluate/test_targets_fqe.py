"""Fitted-Q evaluation against a closed-form Q^pi (the target policies: tests/learn/test_policy.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from backchannel import ParameterError
from backchannel.dataset import ArrayTrajectory, Dataset, dataset_from_arrays
from backchannel.evaluate._fqe import FQEConfig, fit_fqe_many
from backchannel.learn import NetworkConfig, QNetwork, q_values


def chain(rng: np.random.Generator, n: int, p_laugh: float) -> ArrayTrajectory:
    """A 3-state Markov chain that actions do not move; r(s, a) = R[s, a]."""
    P = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.3, 0.0, 0.7]])
    R = np.array([[0.1, 0.0], [0.2, 1.0], [0.0, -0.5]])
    s = np.zeros(n, np.int64)
    for t in range(1, n):
        s[t] = rng.choice(3, p=P[s[t - 1]])
    a = (rng.random(n) < p_laugh).astype(np.uint8)
    states = np.eye(3, dtype=np.float32)[s] + rng.normal(0, 0.01, (n, 3)).astype(np.float32)
    return ArrayTrajectory(states, a, R[s, a].astype(np.float32), session="A")


def test_fqe_recovers_the_closed_form_q_of_the_target_policy(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    root = dataset_from_arrays(tmp_path / "ds", [chain(rng, 6000, 0.5) for _ in range(3)])
    ds = Dataset(root)
    P = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.3, 0.0, 0.7]])
    R = np.array([[0.1, 0.0], [0.2, 1.0], [0.0, -0.5]])
    pi = np.array([0.2, 0.9, 0.1])  # pi(laugh | s) of the target policy
    gamma = 0.9
    v = np.linalg.solve(np.eye(3) - gamma * P, (1 - pi) * R[:, 0] + pi * R[:, 1])
    q_true = R + gamma * (P @ v)[:, None]
    s = ds.states[:].argmax(axis=1)
    probs = np.stack([1 - pi[s], pi[s]], axis=1)
    config = FQEConfig(updates=3000, gamma=gamma, lr=3e-3, target_update=100)
    (q,) = fit_fqe_many(ds, ds.trajectories, probs[None], config)
    error = np.abs(q - q_true[s]).max(axis=0)
    assert np.all(error < 0.05 * np.abs(q_true).max()), (error, q_true)
    with pytest.raises(ParameterError, match="expected"):
        fit_fqe_many(ds, ds.trajectories, probs[None, :-1])


def test_stacked_fqe_is_each_policys_fqe_alone(tmp_path: Path) -> None:
    """fit_fqe_many's fits equal the fit of each policy alone in turn (over target syncs), and do not mix.

    Longer fits drift apart by rounding (training amplifies it), so the comparison is over 30 updates.
    """
    rng = np.random.default_rng(3)
    ds = Dataset(dataset_from_arrays(tmp_path / "ds", [chain(rng, 700, 0.5) for _ in range(3)]))
    n = len(ds.states)
    laughs = np.stack([np.full(n, 0.1), rng.random(n), np.full(n, 0.9)])
    pis = np.stack([1 - laughs, laughs], axis=2)
    config = FQEConfig(updates=30, target_update=10, batch=64, gamma=0.9)
    many = fit_fqe_many(ds, ds.trajectories, pis, config)
    assert many.shape == (3, n, 2)
    for p in range(3):
        (alone,) = fit_fqe_many(ds, ds.trajectories, pis[p : p + 1], config)
        assert np.allclose(many[p], alone, rtol=1e-5, atol=1e-5), np.abs(many[p] - alone).max()
    assert np.abs(many[0] - many[2]).max() > 1e-3  # the fits' targets really differ
    with pytest.raises(ParameterError, match="expected \\(policies"):
        fit_fqe_many(ds, ds.trajectories, pis[:, :-1], config)
    with pytest.raises(ParameterError, match="log action 1; target_probs has 1 actions"):
        fit_fqe_many(ds, ds.trajectories, pis[:, :, :1], config)


def test_stacked_fqe_recovers_each_closed_form_q(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    ds = Dataset(dataset_from_arrays(tmp_path / "ds", [chain(rng, 6000, 0.5) for _ in range(3)]))
    P = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.2], [0.3, 0.0, 0.7]])
    R = np.array([[0.1, 0.0], [0.2, 1.0], [0.0, -0.5]])
    pis = np.array([[0.2, 0.9, 0.1], [0.0, 0.7, 0.3]])
    gamma = 0.9
    s = ds.states[:].argmax(axis=1)
    probs = np.stack([1 - pis[:, s], pis[:, s]], axis=2)
    q = fit_fqe_many(ds, ds.trajectories, probs, FQEConfig(updates=3000, gamma=gamma, lr=3e-3, target_update=100))
    for pi, q_fit in zip(pis, q, strict=True):
        v = np.linalg.solve(np.eye(3) - gamma * P, (1 - pi) * R[:, 0] + pi * R[:, 1])
        q_true = R + gamma * (P @ v)[:, None]
        error = np.abs(q_fit - q_true[s]).max(axis=0)
        assert np.all(error < 0.05 * np.abs(q_true).max()), (error, q_true)


def test_q_values_follow_the_split_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    root = dataset_from_arrays(tmp_path / "ds", [chain(rng, 100 + 10 * i, 0.5) for i in range(3)])
    ds = Dataset(root)
    net = QNetwork(NetworkConfig(kind="mlp", inputs=3)).eval()
    q = q_values(net, ds, ds.trajectories[::-1])
    with torch.no_grad():
        direct = net(torch.from_numpy(np.array(ds.states[ds.trajectories[-1].rows])))[0].numpy()
    assert q.shape == (len(ds), 2) and np.allclose(q[: len(direct)], direct, atol=1e-6)
