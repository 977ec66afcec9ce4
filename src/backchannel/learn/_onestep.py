r"""The one-step learner (``--model history|leaky --learner onestep``): the behaviour improved where it has support.

Fitted in closed form on one fold's training split, reward only (no hidden label is read), as
``docs/learning.md`` ("Learning to beat the recorded behaviour") measured it:

- **rows**: the *ready* rows of the bout gate over the logged actions (no bout under way, some kind's
  gap passed) that have a full look-ahead: every logged onset and every ``stride``-th other one;
- **inputs** :math:`h`, normalised by the fold's statistics: for the history network the states
  :data:`~backchannel.learn._networks.HISTORY_LAGS` steps back (one step and 1-4 s before it); for the
  leaky network the state one step back and its leaky integrators one step back
  (:data:`~backchannel.learn._networks.LEAKY_TIMES_S`), a recurrent memory over the whole dialog;
- **outcome**: the user's connection events in the ``lookahead_s`` from the row (``events.npy``);
- **behaviour** :math:`\hat\pi_b`: L2 logistic regression of the kind started (none the reference class;
  for laughs alone scikit-learn's binary objective, :math:`\tfrac12\lVert w\rVert^2 + C \sum
  \text{logloss}`, intercepts free);
- **advantage** :math:`\hat A_k`: per kind, ridge of outcome - V(h) on its onsets, V a ridge on the rows
  without one, the penalty by 5-fold cross-validation over whole trajectories (a kind with fewer than
  10 onsets is never chosen);
- **score** :math:`\log\hat\pi_b(k)/\hat\pi_b(\text{none}) + \hat A_k(h) / (\beta\,\operatorname{sd}\hat A_k)`:
  the advantage-weighted behaviour policy :math:`\pi \propto \pi_b e^{A/\beta}` (Brandfonbrener et al. 2021).

Every part is linear in :math:`h`, so the fit is one history (or leaky) network whose Q is (0, score_1 - offset,
…): the advantage Q(k) - Q(none) is kind k's score, and the offset (the ``share`` quantile of the best
allowed score over the training ready rows) makes the greedy choice the top ``share`` of them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from backchannel.actions import ActionModel, gate_trace
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError
from backchannel.learn._networks import HISTORY_LAGS, NetworkConfig, QNetwork, integrate, leaky_decays

__all__ = [
    "OnestepConfig",
    "OnestepFit",
    "Rows",
    "auc",
    "decision_inputs",
    "fit_onestep",
    "grouped_lambda",
    "logistic",
    "ready_rows",
    "ridge",
]


@dataclass(frozen=True)
class OnestepConfig:
    """The fit's settings (the research's; only ``share`` was chosen by deployment)."""

    c: float = 0.05
    """inverse L2 penalty of the behaviour's logistic regression"""
    baseline_lambda: float = 1e3
    """ridge penalty of the baseline V"""
    lambdas: tuple[float, ...] = (1e2, 1e3, 1e4, 1e5)
    """candidate penalties of the advantage's ridge (grouped cross-validation picks one)"""
    beta: float = 1.0
    """temperature, in sd of the advantage over the ready rows"""
    share: float = 0.02
    """the share of the training ready rows where the greedy choice acts"""
    stride: int = 16
    """every stride-th ready row without an onset enters the fit"""
    lookahead_s: float = 30.0
    refractory_s: float = 4.0
    """no laugh starts within this long after the policy's own last one ended: the run's minimum gap (its
    action model's ``min_gap_s``, where longer than the data's), through which evaluation, the simulator and
    the agent act alike"""

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


@dataclass(frozen=True)
class Rows:
    """Ready rows of a split: the network's inputs, the code started there (0: none), outcome, trajectory, step."""

    z: np.ndarray  # (N, lags * 209) float32
    code: np.ndarray  # (N,) int: the kind whose bout the behaviour started there, 0 none
    allowed: np.ndarray  # (N, K) bool: the kinds the gate allowed there
    outcome: np.ndarray  # (N,) float64
    group: np.ndarray  # (N,) int: the trajectory's index in the split
    step: np.ndarray  # (N,) int: the row's step in its trajectory

    @property
    def onset(self) -> np.ndarray:
        return np.asarray(self.code > 0)


def ready_rows(
    ds: Dataset,
    trajectories: Sequence[Trajectory],
    model: ActionModel,
    mean: np.ndarray,
    std: np.ndarray,
    config: OnestepConfig,
    rng: np.random.Generator,
    network: str = "history",
) -> Rows:
    """The rows of ``trajectories`` that enter the fit (see the module docstring)."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("z", "code", "allowed", "outcome", "group", "step")}
    for k, t in enumerate(trajectories):
        horizon = int(round(config.lookahead_s / t.step_s))
        a = np.asarray(ds.actions[t.rows], np.int64)
        current, _, silent = gate_trace(a, np.array([t.length]))
        allowed = model.ready(current, silent, ds.agent_speaking(t.rows) if model.k > 1 else None)
        ready = allowed.any(axis=1)
        code = np.where(ready & (a > 0) & allowed[np.arange(t.length), np.maximum(a - 1, 0)], a, 0)
        events = np.concatenate([[0.0], np.cumsum(ds.connection_events(np.arange(t.offset, t.offset + t.length)))])
        i = np.arange(t.length)
        usable = ready & (i >= 1) & (i + horizon <= t.length) & ((a == 0) | (code > 0))
        idx = np.flatnonzero(usable & ((code > 0) | ((i + rng.integers(config.stride)) % config.stride == 0)))
        z = (np.asarray(ds.states[t.rows], np.float32) - mean) / std
        parts["z"].append(decision_inputs(z, idx, network, t.step_s))
        parts["code"].append(code[idx])
        parts["allowed"].append(allowed[idx])
        parts["outcome"].append(events[idx + horizon] - events[idx])
        parts["group"].append(np.full(len(idx), k))
        parts["step"].append(idx)
    return Rows(**{k: np.concatenate(v) for k, v in parts.items()})


def decision_inputs(z: np.ndarray, idx: np.ndarray, network: str, step_s: float) -> np.ndarray:
    """What the ``network``'s read-out sees at rows ``idx`` (each >= 1) of one trajectory's normalised
    states ``z`` (L, D), as the network computes it when run over the trajectory: (len(idx), width) float32."""
    if network == "history":
        return np.concatenate([z[np.maximum(idx - lag, 0)] for lag in HISTORY_LAGS], axis=1)
    x = torch.from_numpy(np.ascontiguousarray(z, np.float32))[None]
    decay = leaky_decays(step_s)
    with torch.no_grad():  # the network's own integrators, from m_(-1) = z_0 as a stream starts
        means = integrate(x, x[:, :1].expand(1, len(decay), x.shape[2]), decay)[0].numpy()
    return np.concatenate([z[idx - 1], means[idx - 1].reshape(len(idx), -1)], axis=1)


def _with_one(z: np.ndarray) -> np.ndarray:
    return np.concatenate([z, np.ones((len(z), 1), z.dtype)], axis=1)


def ridge(z: np.ndarray, y: np.ndarray, lam: float, chunk: int = 20_000) -> np.ndarray:
    """Ridge coefficients (weights, then the intercept, which is not penalised) of y on z, in float64."""
    gram = np.zeros((z.shape[1] + 1, z.shape[1] + 1))
    moment = np.zeros(z.shape[1] + 1)
    for a in range(0, len(z), chunk):
        b = _with_one(z[a : a + chunk].astype(np.float64))
        gram += b.T @ b
        moment += b.T @ y[a : a + chunk]
    penalty = np.full(len(gram), lam)
    penalty[-1] = 0.0
    return np.asarray(np.linalg.solve(gram + np.diag(penalty), moment))


def _linear(coef: np.ndarray, z: np.ndarray) -> np.ndarray:
    """z @ w + b in float64, the product in the precision of ``z`` (float32 rows, however many, not copied)."""
    return np.asarray(z @ coef[:-1].astype(z.dtype) + coef[-1], np.float64)


def grouped_lambda(z: np.ndarray, y: np.ndarray, group: np.ndarray, lams: Sequence[float]) -> float:
    """The ridge penalty of least held-out squared error over 5 folds of whole trajectories."""
    fold_of = np.random.default_rng(0).permutation(int(group.max()) + 1)[group] % 5
    errors = []
    for lam in lams:
        err = 0.0
        for k in range(5):
            fit, held = fold_of != k, fold_of == k
            if fit.any() and held.any():
                err += float(((_linear(ridge(z[fit], y[fit], lam), z[held]) - y[held]) ** 2).sum())
        errors.append(err)
    return float(lams[int(np.argmin(errors))])


def logistic(
    z: np.ndarray, y: np.ndarray, c: float, *, tol: float = 1e-6, max_iter: int = 500, ftol: float | None = None
) -> np.ndarray:
    """L2 logistic regression of the codes ``y`` (0: none, the reference; 1..K; bool: K = 1) on ``z``:
    min 1/2 |W|^2 + c * sum log-loss (intercepts free) by L-BFGS (``tol``: its gtol, ``ftol`` its ftol),
    the products in the precision of ``z``. (K, D + 1): each kind's weights, then its intercept, its logit
    against none; with one kind the binary regression (the ceilings' classifier too)."""
    from scipy.optimize import minimize

    codes = np.asarray(y, np.int64)
    k, d = max(1, int(codes.max(initial=0))), z.shape[1]
    onehot = (codes[:, None] == np.arange(1, k + 1)[None, :]).astype(np.float64)

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w = theta.reshape(k, d + 1)
        s = np.stack([_linear(row, z) for row in w], axis=1)  # (N, K) logits against none
        lse = np.logaddexp(0.0, s[:, 0]) if k == 1 else np.logaddexp(0.0, _logsumexp(s))
        residual = (np.exp(s - lse[:, None]) - onehot).astype(z.dtype)
        grad = np.concatenate([np.asarray(residual.T @ z, np.float64), residual.sum(0, dtype=np.float64)[:, None]], 1)
        grad = grad * c
        grad[:, :-1] += w[:, :-1]
        value = c * float((lse - (onehot * s).sum(axis=1)).sum()) + 0.5 * float((w[:, :-1] ** 2).sum())
        return value, grad.ravel()

    start = np.zeros((k, d + 1))
    none = max(float(np.mean(codes == 0)), 1e-6)
    start[:, -1] = np.log(np.clip(onehot.mean(axis=0), 1e-6, 1.0) / none)
    options = {"maxiter": max_iter, "gtol": tol} | ({} if ftol is None else {"ftol": ftol})
    result = minimize(loss, start.ravel(), jac=True, method="L-BFGS-B", options=options)
    return np.asarray(result.x).reshape(k, d + 1)


def _logsumexp(s: np.ndarray) -> np.ndarray:
    top = s.max(axis=1)
    return np.asarray(top + np.log(np.exp(s - top[:, None]).sum(axis=1)))


def auc(positive: np.ndarray, score: np.ndarray) -> float:
    """ROC AUC by the rank-sum identity, ties counted half (nan without both classes)."""
    from scipy.stats import rankdata

    n_pos = int(positive.sum())
    if n_pos == 0 or n_pos == len(positive):
        return float("nan")
    ranks = rankdata(score)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * (len(positive) - n_pos)))


@dataclass(frozen=True)
class OnestepFit:
    """The fitted history network, what the fit measured (``RUN/fit.json``) and its settings."""

    net: QNetwork
    measured: dict[str, Any]
    config: OnestepConfig


def fit_onestep(
    ds: Dataset,
    train_split: Sequence[Trajectory],
    test_split: Sequence[Trajectory],
    fold: int,
    *,
    seed: int = 0,
    config: OnestepConfig | None = None,
    network: str = "history",
) -> OnestepFit:
    """Fit the one-step learner's ``network`` (history or leaky) on ``train_split``; measure its behaviour
    model on ``test_split``."""
    c = config or OnestepConfig()
    rows = ds.rows(train_split)
    lengths = np.array([t.length for t in train_split])
    model = ActionModel.fit(
        np.asarray(ds.actions[rows]), lengths, ds.agent_speaking(rows), config=ds.kinds, step_s=train_split[0].step_s
    )
    mean, std = ds.normalization(fold)
    mean, std = np.asarray(mean, np.float32), np.maximum(np.asarray(std, np.float32), 1e-6)
    train = ready_rows(ds, train_split, model, mean, std, c, np.random.default_rng(seed), network)
    counts = np.bincount(train.code, minlength=model.k + 1)
    if counts[1:].sum() < 10 or counts[0] < 10:
        raise ParameterError(
            f"{ds.path}: fold {fold}: the onestep learner needs at least 10 logged onsets and 10 other ready "
            f"rows with a full {c.lookahead_s:g} s look-ahead, found {int(counts[1:].sum())} and {int(counts[0])}"
        )
    score, fitted = _scores(train, c)
    offset = float(np.quantile(_best(score, train)[~train.onset], 1 - c.share))
    net = _network(network, score, offset, mean, std, train_split[0].step_s)
    test = ready_rows(ds, test_split, model, mean, std, c, np.random.default_rng(seed + 1), network)
    behaviour = fitted.pop("behaviour")
    measured = {
        "rows": int(len(train.code)),
        "onsets": int(train.onset.sum()),
        **fitted,
        "offset": offset,
        "behaviour_auc_train": auc(train.onset, -_none_logit(behaviour, train.z)),
        "behaviour_auc_test": auc(test.onset, -_none_logit(behaviour, test.z)),
        "chosen_share_test": float(np.mean(_best(score, test)[~test.onset] >= offset)),
        "config": c.to_dict(),
    }
    if model.k > 1:
        measured["onsets_per_kind"] = {name: int(n) for name, n in zip(model.names[1:], counts[1:], strict=True)}
    return OnestepFit(net.eval(), measured, c)


_MIN_ONSETS = 10
"""a kind with fewer logged onsets in the fit is never chosen"""
_NEVER_CHOSEN = -1e4


def _scores(train: Rows, c: OnestepConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """(K, D + 1) each kind's score, logit pi_b(k) / pi_b(none) + A_k / (beta sd A_k), and what the fit chose."""
    behaviour = logistic(train.z, train.code, c.c)
    off = ~train.onset
    baseline = ridge(train.z[off], train.outcome[off], c.baseline_lambda)
    advantage = train.outcome - _linear(baseline, train.z)
    per_kind: dict[str, list[float]] = {k: [] for k in ("lambda", "spread", "mean", "sd")}
    uplifts = np.zeros_like(behaviour)
    for k in range(len(behaviour)):
        on = train.code == k + 1
        if on.sum() < _MIN_ONSETS:  # too few to learn from: never chosen
            for key in per_kind:
                per_kind[key].append(math.nan)
            continue
        lam = grouped_lambda(train.z[on], advantage[on], train.group[on], c.lambdas)
        uplifts[k] = ridge(train.z[on], advantage[on], lam)
        spread = float(np.std(_linear(uplifts[k], train.z[off])))
        for key, value in zip(per_kind, (lam, spread, advantage[on].mean(), advantage[on].std()), strict=True):
            per_kind[key].append(float(value))
    # one temperature for every kind, in the advantage's units (events): the largest kind's sd of its uplift
    # over the ready rows; so a kind whose advantage the ridge shrank to nothing keeps its behaviour's logit
    spread = max((x for x in per_kind["spread"] if not math.isnan(x)), default=0.0)
    score = behaviour + uplifts / (c.beta * max(spread, 1e-12))
    for k, lam in enumerate(per_kind["lambda"]):
        if math.isnan(lam):
            score[k] = 0.0
            score[k, -1] = _NEVER_CHOSEN

    def one(values: list[float]) -> float | list[float]:
        return values[0] if len(values) == 1 else values

    fitted = {
        "behaviour": behaviour,
        "advantage_lambda": one(per_kind["lambda"]),
        "advantage_mean_onsets": one(per_kind["mean"]),
        "advantage_sd_onsets": one(per_kind["sd"]),
        "uplift_sd_ready": one(per_kind["spread"]),
    }
    return score, fitted


def _none_logit(behaviour: np.ndarray, z: np.ndarray) -> np.ndarray:
    """log pi_b(none) - log of the rest: low where the behaviour starts some bout."""
    s = np.stack([_linear(w, z) for w in behaviour], axis=1)
    return np.asarray(-_logsumexp(s))


def _best(score: np.ndarray, rows: Rows) -> np.ndarray:
    return np.asarray(np.where(rows.allowed, np.stack([_linear(w, rows.z) for w in score], 1), -np.inf).max(1))


def _network(
    network: str, score: np.ndarray, offset: float, mean: np.ndarray, std: np.ndarray, step_s: float
) -> QNetwork:
    """The history or leaky network whose Q is (0, score_1 - offset, ..., score_K - offset)."""
    net = QNetwork(NetworkConfig(kind=network, inputs=len(mean), actions=len(score) + 1))  # type: ignore[arg-type]
    net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    if network == "leaky":
        net.decay.copy_(leaky_decays(step_s))
    body = net.body
    assert isinstance(body, torch.nn.Linear)
    with torch.no_grad():
        body.weight.zero_()
        body.bias.zero_()
        body.weight[1:] = torch.from_numpy(score[:, :-1].astype(np.float32))
        body.bias[1:] = torch.from_numpy((score[:, -1] - offset).astype(np.float32))
    return net
