"""The networks and the learners' losses: closed-form Q*, overestimation, conservatism, checkpoints."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from backchannel.learn import LearnerConfig, NetworkConfig, QNetwork, load_network, make_network, q_loss, save_network

# A 3-state, 2-action deterministic MDP: next state and reward of (s, a).
NEXT = np.array([[1, 2], [2, 0], [0, 0]])
REWARD = np.array([[0.0, 1.0], [2.0, 0.0], [0.0, -1.0]])
GAMMA = 0.9


def q_star() -> np.ndarray:
    q = np.zeros((3, 2))
    for _ in range(2000):
        q = REWARD + GAMMA * q.max(axis=1)[NEXT]
    return q


def train(
    kind: str,
    data: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    *,
    steps: int = 4000,
    actions: int = 2,
    batch: int | None = None,
    seed: int = 0,
    n_states: int = 3,
    lr: float = 0.1,
    every: int = 50,
    **learner,
) -> QNetwork:
    """Fit a linear Q on one-hot states (a table) with the given learner, the target synced every ``every`` steps."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    s, a, r, s2 = (torch.as_tensor(x) for x in data)
    x, x2 = torch.eye(n_states)[s], torch.eye(n_states)[s2]
    net = QNetwork(NetworkConfig(kind="linear", inputs=n_states, actions=actions))
    bc = QNetwork(NetworkConfig(kind="linear", inputs=n_states, actions=actions))
    target = copy.deepcopy(net)
    cfg = LearnerConfig(kind=kind, gamma=GAMMA, td_loss="mse", **learner)  # type: ignore[arg-type]
    opt = torch.optim.Adam(list(net.parameters()) + list(bc.parameters()), lr=lr)
    for step in range(steps):
        idx = torch.as_tensor(rng.integers(len(s), size=batch)) if batch else slice(None)
        q, _ = net(x[idx])
        with torch.no_grad():
            qn, _ = net(x2[idx])
            qt, _ = target(x2[idx])
            bn, _ = bc(x2[idx])
        b, _ = bc(x[idx])
        loss, _ = q_loss(
            cfg, q, a[idx], r[idx].float(), qn, qt, torch.ones(len(q), dtype=torch.bool), bc_logits=b, bc_logits_next=bn
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % every == 0:
            target.load_state_dict(net.state_dict())
    return net


def full_data(repeat: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    s, a = np.meshgrid(np.arange(3), np.arange(2), indexing="ij")
    s, a = np.tile(s.ravel(), repeat), np.tile(a.ravel(), repeat)
    return s, a, REWARD[s, a].astype(np.float32), NEXT[s, a]


def table(net: QNetwork, n: int = 3) -> np.ndarray:
    with torch.no_grad():
        return net(torch.eye(n))[0].numpy()


@pytest.mark.parametrize("kind", ["dqn", "double-dqn", "bcq"])
def test_learners_reach_the_closed_form_q_star(kind: str) -> None:
    q = table(train(kind, full_data()))
    np.testing.assert_allclose(q, q_star(), atol=0.02 * np.abs(q_star()).max())


def test_cql_is_within_its_bias_and_keeps_the_optimal_policy() -> None:
    q = table(train("cql", full_data(), cql_alpha=0.5))
    star = q_star()
    assert (q.argmax(axis=1) == star.argmax(axis=1)).all()
    assert np.all(q <= star + 0.05)  # conservative: never above Q* (up to fitting error)
    assert np.abs(q - star).max() <= 0.25 * np.abs(star).max()


def test_cql_lowers_the_actions_the_data_never_takes() -> None:
    s, a, r, s2 = full_data()
    keep = ~((s == 0) & (a == 1))  # in state 0 the data only ever takes action 0
    data = (s[keep], a[keep], r[keep], s2[keep])
    plain = table(train("double-dqn", data))
    cautious = table(train("cql", data, cql_alpha=1.0))
    assert cautious[0, 1] < plain[0, 1] - 0.5


def test_double_dqn_overestimates_less_than_dqn() -> None:
    """One state, ten actions of reward N(0, 1) each, self-loop: Q* = 0 everywhere."""
    rng = np.random.default_rng(4)
    n = 200
    s = np.zeros(n, np.int64)
    a = rng.integers(10, size=n)
    r = rng.standard_normal(n).astype(np.float32)
    data = (s, a, r, s)
    dqn = [table(train("dqn", data, actions=10, batch=16, steps=1500, seed=k, n_states=1), 1).max() for k in range(3)]
    ddqn = [
        table(train("double-dqn", data, actions=10, batch=16, steps=1500, seed=k, n_states=1), 1).max()
        for k in range(3)
    ]
    assert np.mean(dqn) > 0.5 and np.mean(ddqn) < np.mean(dqn) - 0.3


@pytest.mark.parametrize("kind", ["linear", "mlp", "fc-lstm", "lstm2"])
def test_networks_shapes_normalisation_and_checkpoints(kind: str, tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = make_network(kind)
    mean, std = torch.randn(209), torch.rand(209) + 0.5
    net.set_normalization(mean, std)
    x = torch.randn(3, 12, 209) * 5
    q, state = net(x)
    assert q.shape == (3, 12, 2)
    if net.recurrent:
        first, st = net(x[:, :5])
        second, _ = net(x[:, 5:], st)
        torch.testing.assert_close(torch.cat([first, second], dim=1), q)  # stateful over a dialog = whole
    save_network(net, tmp_path / "m", extra={"fold": 2})
    again = load_network(tmp_path / "m")
    torch.testing.assert_close(again(x)[0], q)
    torch.testing.assert_close(again.mean, mean)
    assert (tmp_path / "m" / "model.safetensors").read_bytes()[:8] != b"\x80\x04\x95"  # not a pickle
