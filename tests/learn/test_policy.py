"""The one choice and the one network policy: laughs as the one-kind case, stepped as evaluated offline."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backchannel import ParameterError
from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig, gate_trace
from backchannel.learn import Choice, NetworkConfig, NetworkPolicy, QNetwork, scores, target_policies


def test_laugh_score_is_the_softmax_of_q() -> None:
    q = np.array([[0.0, 0.0], [1.0, 3.0], [800.0, -800.0]])
    expected = np.exp(q[:, 1] - q.max(1)) / np.exp(q - q.max(1, keepdims=True)).sum(1)
    assert np.allclose(scores(q[:, 1] - q[:, 0]), expected)


@pytest.mark.parametrize("k", [1, 5])
def test_step_rate_policies_act_at_the_fraction_asked_for(k: int) -> None:
    q = np.random.default_rng(k).normal(size=(20000, k + 1))
    model = ActionModel(ActionsConfig(actions=ACTION_KINDS[:k], model="step"))
    policies = target_policies(q, np.ones((len(q), k), bool), model, fractions=(0.005, 0.05, 0.5))
    assert [p.name for p in policies][:4] == ["greedy", "rate-0.005", "rate-0.05", "rate-0.5"]
    assert len(policies) == 4 + (k if k > 1 else 0)  # each kind alone, where there are several
    advantage = (q[:, 1:] - q[:, :1]).max(axis=1)
    assert np.array_equal(policies[0].choose(q) > 0, advantage > 0)
    for p, f in zip(policies[1:4], (0.005, 0.05, 0.5), strict=True):
        assert (p.choose(q) > 0).sum() == round(f * len(q))
    if k > 1:
        only = policies[-1].choose(q)
        assert set(np.unique(only).tolist()) <= {0, k}
    with pytest.raises(ParameterError, match="must be in \\(0, 1\\)"):
        target_policies(q, np.ones((len(q), k), bool), model, fractions=(1.5,))


def _laugh_reference(q: np.ndarray, ready: np.ndarray, model: ActionModel, fraction: float) -> np.ndarray:
    """The laugh rule as it always was, in plain NumPy: a rate policy laughs where softmax(Q)[laugh] reaches
    the score of the k-th most laugh-minded ready row, k the share of ready rows that keeps ``fraction``
    of the steps laughing (one laugh of mean length L, the gap G and a wait 1 / h: f = L / (L + G + 1 / h))."""
    score = 0.5 * (1 + np.tanh(0.5 * (q[:, 1] - q[:, 0])))
    wait = model.lengths[0].mean * (1 - fraction) / fraction - model.gaps[0]
    share = min(1.0, 1.0 / max(wait, 1.0) / model.config.onset_rate)
    pool = np.sort(score[ready])[::-1]
    return score >= pool[max(1, round(share * len(pool))) - 1]


@pytest.mark.parametrize("scale", [1.0, 60.0])
def test_one_kind_rate_policies_decide_as_the_laugh_rule(scale: float) -> None:
    """The K = 1 choice and pi equal the laugh reference, also where sigmoid saturates (scale 60: many scores
    are 1.0 in float64, and the rate threshold 1.0 chooses every one of them, as the laugh rule did)."""
    rng = np.random.default_rng(0)
    n = 30000
    q = rng.normal(size=(n, 2)) * scale
    codes = (rng.random(n) < 0.01).astype(np.int64)
    lengths = np.array([10000, 20000])
    model = ActionModel.fit(codes, lengths)
    current, _, silent = gate_trace(codes, lengths)
    allowed = model.ready(current, silent)
    for f, policy in zip((0.01, 0.2), target_policies(q, allowed, model, fractions=(0.01, 0.2))[1:], strict=True):
        expected = _laugh_reference(q, allowed[:, 0], model, f)
        assert np.array_equal(policy.choose(q) > 0, expected)
        pi = model.target_probabilities(policy.choose(q, allowed), codes, lengths)
        assert np.array_equal(pi[:, 1], model.target_probabilities(expected.astype(np.int64), codes, lengths)[:, 1])
    if scale > 1:
        assert (scores(q[:, 1] - q[:, 0]) == 1.0).sum() > 0.05 * n


class _View:
    observation: np.ndarray
    agent_doing: np.ndarray
    agent_speaking: np.ndarray


@pytest.mark.parametrize("k", [1, 5])
@pytest.mark.parametrize("recurrent", [False, True])
def test_the_policy_stepped_in_the_simulator_is_the_policy_evaluated_offline(k: int, recurrent: bool) -> None:
    """NetworkPolicy over logged rows (the view's last action the logged one) gives pi(a | h_t) of the offline
    target: Q of the whole sequence, the choice among the ready kinds, the gate over the logged codes.

    The policy steps the network in NumPy (equal to PyTorch's forward to float32 rounding), so only a
    row whose advantage is within rounding of the threshold may be decided otherwise.
    """
    torch.manual_seed(k)
    net = QNetwork(NetworkConfig(kind="fc-lstm" if recurrent else "mlp", inputs=6, actions=k + 1)).eval()
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 400, 6)).astype(np.float32)
    codes = np.where(rng.random((3, 400)) < 0.03, rng.integers(1, k + 1, (3, 400)), 0)
    speaking = rng.random((3, 400)) < 0.3
    model = ActionModel(ActionsConfig(actions=ACTION_KINDS[:k]))
    with torch.no_grad():
        whole = net(torch.from_numpy(x))[0] if recurrent else net(torch.from_numpy(x.reshape(-1, 6)))[0]
    q = whole.reshape(-1, k + 1).numpy().astype(np.float64)
    flat, lengths, talk = codes.ravel(), np.full(3, 400), speaking.ravel()
    current, _, silent = gate_trace(flat, lengths)
    allowed = model.ready(current, silent, talk)
    choice = target_policies(q, allowed, model, fractions=(0.2,))[1]
    offline = model.target_probabilities(choice.choose(q, allowed), flat, lengths, talk).reshape(3, 400, k + 1)
    policy = NetworkPolicy(net, model, choice=choice)
    policy.reset(3)
    view = _View()
    for t in range(400):
        view.observation = x[:, t]
        view.agent_doing = model.world_codes[codes[:, t - 1]] if t else np.zeros(3, np.int64)
        view.agent_speaking = speaking[:, t]
        stepped = policy(view)
        _, adv = choice.best(q.reshape(3, 400, k + 1)[:, t], allowed.reshape(3, 400, k)[:, t])
        sure = np.abs(1 / (1 + np.exp(-adv)) - choice.threshold) > 1e-5
        assert np.allclose(stepped[sure], offline[sure, t], atol=1e-12)


def test_a_choice_refuses_an_unknown_kind_and_a_network_of_other_actions() -> None:
    with pytest.raises(ParameterError, match="greedy\\|rate"):
        Choice("x", "sometimes")  # type: ignore[arg-type]
    net = QNetwork(NetworkConfig(kind="mlp", inputs=6, actions=3))
    with pytest.raises(ParameterError, match="the network has 3 actions"):
        NetworkPolicy(net, ActionModel())
