r"""The one-step learner (``--model history --learner onestep``): the behaviour improved where it has support.

Fitted in closed form on one fold's training split, reward only (no hidden label is read), as
``docs/learning.md`` ("Learning to beat the recorded behaviour") measured it:

- **rows**: the *ready* rows of the bout gate over the logged laughs (not laughing, the gap passed)
  that have a full look-ahead: every logged onset and every ``stride``-th other one;
- **inputs** :math:`h`: the states :data:`~backchannel.learn._networks.HISTORY_LAGS` steps back
  (one step and 1-4 s before it), normalised by the fold's statistics;
- **outcome**: the user's connection events in the ``lookahead_s`` from the row (``events.npy``);
- **behaviour** :math:`\hat\pi_b`: L2 logistic regression of the onsets (scikit-learn's objective,
  :math:`\tfrac12\lVert w\rVert^2 + C \sum \text{logloss}`, intercept free);
- **advantage** :math:`\hat A`: ridge of outcome - V(h) on the onsets, V a ridge on the other rows,
  the onsets' penalty by 5-fold cross-validation over whole trajectories;
- **score** :math:`\operatorname{logit}\hat\pi_b(h) + \hat A(h) / (\beta\,\operatorname{sd}\hat A)`: the
  advantage-weighted behaviour policy :math:`\pi \propto \pi_b e^{A/\beta}` (Brandfonbrener et al. 2021).

Both parts are linear in :math:`h`, so the fit is one history network whose Q is (0, score - offset):
the advantage Q1 - Q0 is the score, and the offset (the score's ``share`` quantile over the training
ready rows) makes the greedy choice the top ``share`` of them, the research's policy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from backchannel.actions import ActionModel, gate_trace
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError
from backchannel.learn._networks import HISTORY_LAGS, NetworkConfig, QNetwork

__all__ = [
    "OnestepConfig",
    "OnestepFit",
    "Rows",
    "auc",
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
    """Ready rows of a split: normalised history inputs, onset, outcome and trajectory."""

    z: np.ndarray  # (N, lags * 209) float32
    onset: np.ndarray  # (N,) bool
    outcome: np.ndarray  # (N,) float64
    group: np.ndarray  # (N,) int


def ready_rows(
    ds: Dataset,
    trajectories: Sequence[Trajectory],
    model: ActionModel,
    mean: np.ndarray,
    std: np.ndarray,
    config: OnestepConfig,
    rng: np.random.Generator,
) -> Rows:
    """The rows of ``trajectories`` that enter the fit (see the module docstring)."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("z", "onset", "outcome", "group")}
    for k, t in enumerate(trajectories):
        horizon = int(round(config.lookahead_s / t.step_s))
        a = np.asarray(ds.actions[t.rows])
        _, elapsed, silent = gate_trace(a, np.array([t.length]))
        ready = (elapsed == 0) & (silent >= model.gap)
        onset = ready & (a > 0)
        events = np.concatenate([[0.0], np.cumsum(ds.connection_events(np.arange(t.offset, t.offset + t.length)))])
        i = np.arange(t.length)
        usable = ready & (i >= 1) & (i + horizon <= t.length)
        idx = np.flatnonzero(usable & (onset | ((i + rng.integers(config.stride)) % config.stride == 0)))
        z = (np.asarray(ds.states[t.rows], np.float32) - mean) / std
        parts["z"].append(np.concatenate([z[np.maximum(idx - lag, 0)] for lag in HISTORY_LAGS], axis=1))
        parts["onset"].append(onset[idx])
        parts["outcome"].append(events[idx + horizon] - events[idx])
        parts["group"].append(np.full(len(idx), k))
    return Rows(**{k: np.concatenate(v) for k, v in parts.items()})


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
    return np.asarray(z @ coef[:-1].astype(np.float32) + coef[-1], np.float64)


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


def logistic(z: np.ndarray, y: np.ndarray, c: float, *, tol: float = 1e-6, max_iter: int = 500) -> np.ndarray:
    """L2 logistic regression (weights, then the free intercept): min 1/2 |w|^2 + c * sum logloss, by L-BFGS."""
    from scipy.optimize import minimize

    target = np.asarray(y, np.float64)

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        s = _linear(theta, z)
        log_one_plus = np.logaddexp(0.0, s)
        p = np.exp(s - log_one_plus)
        residual = (p - target).astype(np.float32)
        grad = np.append(np.asarray(z.T @ residual, np.float64), residual.sum(dtype=np.float64)) * c
        grad[:-1] += theta[:-1]
        return float(c * (log_one_plus - target * s).sum() + 0.5 * theta[:-1] @ theta[:-1]), grad

    start = np.zeros(z.shape[1] + 1)
    rate = float(np.clip(target.mean(), 1e-6, 1 - 1e-6))
    start[-1] = np.log(rate / (1 - rate))
    result = minimize(loss, start, jac=True, method="L-BFGS-B", options={"maxiter": max_iter, "gtol": tol})
    return np.asarray(result.x)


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
) -> OnestepFit:
    """Fit the one-step learner on ``train_split``; measure its behaviour model on ``test_split``."""
    c = config or OnestepConfig()
    if ds.kinds.multi:
        raise ParameterError(f"{ds.path}: the onestep learner fits laughs alone; this dataset has several kinds")
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train_split])
    model = ActionModel.fit(
        np.asarray(ds.actions[rows]), np.array([t.length for t in train_split]), step_s=train_split[0].step_s
    )
    mean, std = ds.normalization(fold)
    mean, std = np.asarray(mean, np.float32), np.maximum(np.asarray(std, np.float32), 1e-6)
    rng = np.random.default_rng(seed)
    train = ready_rows(ds, train_split, model, mean, std, c, rng)
    if train.onset.sum() < 10 or (~train.onset).sum() < 10:
        raise ParameterError(
            f"{ds.path}: fold {fold}: the onestep learner needs at least 10 logged onsets and 10 other ready "
            f"rows with a full {c.lookahead_s:g} s look-ahead, found {int(train.onset.sum())} and "
            f"{int((~train.onset).sum())}"
        )
    on, off = train.onset, ~train.onset
    behaviour = logistic(train.z, on, c.c)
    baseline = ridge(train.z[off], train.outcome[off], c.baseline_lambda)
    advantage = train.outcome - _linear(baseline, train.z)
    lam = grouped_lambda(train.z[on], advantage[on], train.group[on], c.lambdas)
    uplift = ridge(train.z[on], advantage[on], lam)
    spread = float(np.std(_linear(uplift, train.z[off])))
    score = behaviour + uplift / (c.beta * max(spread, 1e-12))
    offset = float(np.quantile(_linear(score, train.z[off]), 1 - c.share))
    net = QNetwork(NetworkConfig(kind="history", inputs=len(mean), actions=2))
    net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    body = net.body
    assert isinstance(body, torch.nn.Linear)
    with torch.no_grad():  # Q(none) = 0, Q(laugh) = score - offset
        body.weight.zero_()
        body.bias.zero_()
        body.weight[1] = torch.from_numpy(score[:-1].astype(np.float32))
        body.bias[1] = float(score[-1] - offset)
    test = ready_rows(ds, test_split, model, mean, std, c, np.random.default_rng(seed + 1))
    measured = {
        "rows": int(len(train.onset)),
        "onsets": int(on.sum()),
        "advantage_lambda": lam,
        "advantage_mean_onsets": float(advantage[on].mean()),
        "advantage_sd_onsets": float(advantage[on].std()),
        "uplift_sd_ready": spread,
        "offset": offset,
        "behaviour_auc_train": auc(on, _linear(behaviour, train.z)),
        "behaviour_auc_test": auc(test.onset, _linear(behaviour, test.z)),
        "chosen_share_test": float(np.mean(_linear(score, test.z[~test.onset]) >= offset)),
        "config": c.to_dict(),
    }
    return OnestepFit(net.eval(), measured, c)
