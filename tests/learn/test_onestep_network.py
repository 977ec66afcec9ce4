"""The history and leaky networks stream as they run in batch, and the onestep fit's regressions equal plain
references."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from backchannel.learn import NetworkConfig, QNetwork
from backchannel.learn._networks import HISTORY_LAGS, LEAKY_TIMES_S
from backchannel.learn._onestep import auc, logistic, ridge
from backchannel.learn._step import NetworkStep

INPUTS = 7  # few inputs keep the register small; the lags are the real ones


@pytest.fixture(scope="module", params=["history", "leaky"])
def net(request: pytest.FixtureRequest) -> QNetwork:
    torch.manual_seed(0)
    net = QNetwork(NetworkConfig(kind=request.param, inputs=INPUTS)).eval()
    rng = np.random.default_rng(1)
    net.set_normalization(torch.from_numpy(rng.normal(size=INPUTS)), torch.from_numpy(rng.uniform(0.5, 2, INPUTS)))
    return net


def sequences(n: int, length: int, seed: int = 2) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, length, INPUTS)).astype(np.float32)


def reference(net: QNetwork, x: np.ndarray) -> np.ndarray:
    """Q by the definition, through the linear layer: for the history network the normalised inputs
    max(p - lag, 0) back at step p; for the leaky one the input a step back and, a step back, each
    integrator m_p = a m_(p-1) + (1 - a) z_p from m_(-1) = z_0 (a = exp(-25 ms / tau)), by a loop in float64."""
    z = ((x - net.mean.numpy()) / net.std.numpy()).astype(np.float64)
    w, b = net.body.weight.detach().numpy().astype(np.float64), net.body.bias.detach().numpy()
    p = np.arange(x.shape[1])
    if net.config.kind == "history":
        lagged = np.concatenate([z[:, np.maximum(p - lag, 0)] for lag in HISTORY_LAGS], axis=2)
        return np.asarray(lagged @ w.T + b)
    blocks = [z[:, np.maximum(p - 1, 0)]]
    for tau in LEAKY_TIMES_S:
        a, m, means = np.exp(-0.025 / tau), z[:, 0].copy(), np.zeros_like(z)
        for step in range(z.shape[1]):
            means[:, step] = m  # through the step before (the first step: z_0)
            m = a * m + (1 - a) * z[:, step]
        blocks.append(means)
    return np.asarray(np.concatenate(blocks, axis=2) @ w.T + b)


def forward(net: QNetwork, x: np.ndarray, state: object = None) -> tuple[np.ndarray, object]:
    with torch.no_grad():
        q, new = net(torch.from_numpy(x), state)  # type: ignore[arg-type]
    return q.numpy(), new


def test_the_forward_is_the_lagged_linear_map_and_never_hears_the_current_step(net: QNetwork) -> None:
    x = sequences(3, 450)
    q, _ = forward(net, x)
    assert q.shape == (3, 450, 2)
    assert np.abs(q - reference(net, x)).max() < 1e-4
    changed = x.copy()
    changed[:, 250] += 5.0  # only steps 251, 291, ... may move
    moved = np.abs(forward(net, changed)[0] - q).max(axis=(0, 2)) > 1e-6
    if net.config.kind == "history":
        assert set(np.flatnonzero(moved)) == {250 + lag for lag in HISTORY_LAGS}
    else:  # every later step, through the integrators' memory
        assert set(np.flatnonzero(moved)) == set(range(251, 450))


def test_chunks_with_the_state_carried_equal_the_whole_sequence(net: QNetwork) -> None:
    x = sequences(2, 500)
    whole, _ = forward(net, x)
    parts, state = [], None
    for a, b in ((0, 1), (1, 37), (37, 38), (38, 300), (300, 500)):
        q, state = forward(net, x[:, a:b], state)
        parts.append(q)
    assert np.abs(np.concatenate(parts, axis=1) - whole).max() < 1e-5


def test_networkstep_one_step_at_a_time_equals_the_forward(net: QNetwork) -> None:
    x = sequences(4, 450)
    whole, _ = forward(net, x)
    stepper = NetworkStep(net)
    stepper.reset(4)
    stepped = np.stack([stepper.step(x[:, t]) for t in range(450)], axis=1)
    assert np.abs(stepped - whole).max() < 1e-5
    stepper.reset(4)  # a reset starts the streams afresh
    assert np.abs(stepper.step(x[:, 0]) - whole[:, 0]).max() < 1e-5


def test_agent_backends_carry_each_streams_register(net: QNetwork, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The agent's PyTorch backend and the exported graph in ONNX Runtime, streams stepped out of turn."""
    from backchannel.agent._export import _Graph
    from backchannel.agent._model import OnnxBackend, TorchBackend

    x = sequences(3, 200)
    whole, _ = forward(net, x)
    torch_side = TorchBackend(net)
    path = tmp_path / f"{net.config.kind}.onnx"
    args = (torch.zeros(1, 2, INPUTS), *torch_side.zero_state(1))
    axes = {"x": {0: "batch", 1: "time"}, "q": {0: "batch", 1: "time"}}
    axes |= {k: {1: "batch"} for k in ("h0", "c0", "h1", "c1")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice, as export_onnx does
        torch.onnx.export(
            _Graph(net, True), args, str(path), input_names=["x", "h0", "c0"], output_names=["q", "h1", "c1"],
            dynamic_axes=axes, opset_version=17, dynamo=False,
        )  # fmt: skip
    for backend in (torch_side, OnnxBackend(path)):
        backend.reset(3)
        got = np.zeros_like(whole)
        done = np.zeros(3, int)
        rng = np.random.default_rng(3)
        while done.min() < 200:  # a random subset of the unfinished streams at each call
            rows = np.flatnonzero((rng.random(3) < 0.6) & (done < 200))
            if len(rows):
                got[rows, done[rows]] = backend.step(x[rows, done[rows]], rows)
                done[rows] += 1
        assert np.abs(got - whole).max() < 1e-5, type(backend).__name__


def newton_logistic(z: np.ndarray, y: np.ndarray, c: float) -> np.ndarray:
    """Plain Newton's method on 1/2 |w|^2 + c * sum logloss (intercept unpenalised), float64."""
    x = np.concatenate([z, np.ones((len(z), 1))], axis=1).astype(np.float64)
    theta = np.zeros(x.shape[1])
    penalty = np.eye(x.shape[1])
    penalty[-1, -1] = 0.0
    for _ in range(50):
        p = 1 / (1 + np.exp(-(x @ theta)))
        grad = c * x.T @ (p - y) + penalty @ theta
        hess = c * (x * (p * (1 - p))[:, None]).T @ x + penalty
        theta -= np.linalg.solve(hess, grad)
    return theta


def rare_onsets(seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(3000, 12)).astype(np.float32)
    y = rng.random(3000) < 1 / (1 + np.exp(-(z[:, 0] * 1.5 - z[:, 3] - 3.5)))
    return z, y


def test_the_logistic_fit_equals_newtons_method() -> None:
    z, y = rare_onsets()
    for c in (0.05, 1.0):
        assert np.abs(logistic(z, y, c)[0] - newton_logistic(z, y.astype(float), c)).max() < 1e-3


def test_the_logistic_fit_equals_scikit_learn() -> None:
    linear_model = pytest.importorskip("sklearn.linear_model")
    z, y = rare_onsets(5)
    fit = linear_model.LogisticRegression(C=0.05, tol=1e-10, max_iter=10_000).fit(z, y)
    assert np.abs(logistic(z, y, 0.05)[0] - np.r_[fit.coef_[0], fit.intercept_[0]]).max() < 1e-3


def newton_multinomial(z: np.ndarray, codes: np.ndarray, c: float, k: int) -> np.ndarray:
    """min 1/2 |W|^2 + c * sum log-loss of softmax over (0, z W_1 + b_1, ..., z W_k + b_k), by Newton's method."""
    x = np.c_[z.astype(np.float64), np.ones(len(z))]
    d = x.shape[1]
    onehot = (codes[:, None] == np.arange(1, k + 1)[None, :]).astype(float)
    theta = np.zeros(k * d)
    penal = np.tile(np.r_[np.ones(d - 1), 0.0], k)
    for _ in range(50):
        s = x @ theta.reshape(k, d).T
        e = np.exp(s - s.max(1, keepdims=True))
        p = e / (np.exp(-s.max(1, keepdims=True)) + e.sum(1, keepdims=True))
        grad = c * ((p - onehot).T @ x).ravel() + penal * theta
        hess = np.diag(penal)
        for j in range(k):
            for m in range(k):
                w = p[:, j] * ((j == m) - p[:, m])
                hess[j * d : (j + 1) * d, m * d : (m + 1) * d] += c * (x * w[:, None]).T @ x
        theta -= np.linalg.solve(hess, grad)
    return theta.reshape(k, d)


def test_with_several_kinds_the_logistic_fit_equals_newtons_method_and_one_kind_is_the_binary_fit() -> None:
    rng = np.random.default_rng(7)
    z = rng.normal(size=(4000, 10)).astype(np.float32)
    logits = np.c_[np.zeros(4000), 1.2 * z[:, 0] - 3.0, -z[:, 2] + 0.8 * z[:, 4] - 3.5]
    u = rng.random((4000, 1))
    codes = (u > np.cumsum(np.exp(logits) / np.exp(logits).sum(1, keepdims=True), axis=1)).sum(1)
    assert set(codes) == {0, 1, 2}
    assert np.abs(logistic(z, codes, 0.05) - newton_multinomial(z, codes, 0.05, 2)).max() < 1e-3
    binary = codes == 1
    assert np.abs(logistic(z, binary, 0.05) - logistic(z, binary.astype(np.int64), 0.05)).max() == 0


def test_ridge_equals_the_normal_equations_and_leaves_the_intercept_free() -> None:
    rng = np.random.default_rng(6)
    z = rng.normal(size=(500, 9)).astype(np.float32)
    y = z @ rng.normal(size=9) + 3.0 + rng.normal(size=500)
    x = np.concatenate([z, np.ones((500, 1))], axis=1).astype(np.float64)
    penalty = 40.0 * np.eye(10)
    penalty[-1, -1] = 0.0
    expected = np.linalg.solve(x.T @ x + penalty, x.T @ y)
    assert np.allclose(ridge(z, y, 40.0, chunk=64), expected, atol=1e-8)


def test_auc_is_the_share_of_ordered_pairs() -> None:
    rng = np.random.default_rng(7)
    score, positive = rng.normal(size=200).round(1), rng.random(200) < 0.3
    pairs = (score[positive][:, None] > score[~positive][None, :]) + 0.5 * (
        score[positive][:, None] == score[~positive][None, :]
    )
    assert auc(positive, score) == pytest.approx(pairs.mean())
