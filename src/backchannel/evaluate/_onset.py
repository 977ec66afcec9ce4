r"""The behaviour's onset hazard :math:`\hat\pi_b(\text{onset} \mid s, \text{gap})`, chosen by measurement.

Under the bout action model the importance weights come only from the *ready* steps (not laughing, the
minimum gap passed): inside a laugh target and behaviour share the lengths, so their ratio is exactly 1.
What must be estimated is therefore the probability that the recorded agent *starts* a laugh at a
ready step given the user's state and the agent's own history (how long since its last laugh).

Onsets are rare (the built-in corpus: 874 in 2.5 million ready training steps of fold 0), and the
candidates differ a lot in how well they predict them on held-out data. Measured on the full run's
test splits (``docs/evaluation.md``), nearest neighbours were *worse than a constant* (log-loss 0.00388
vs 0.00316 on fold 0; the oracle 0.00271), while an L2-regularised logistic regression and a one-layer
MLP on the standardised state plus the gap were better than the constant (0.00309). So the default,
``auto``, fits a constant, a logistic regression and an MLP on the first 80 % of the training split's
trajectories, scores each by its log-loss on the other 20 %, and refits the winner on all of them;
every candidate's validation loss is kept in ``results.json`` (``behavior.onset_model``). The constant
stays a candidate so that a classifier that does not beat it on held-out data is never used.

References:
    J. P. Hanna, S. Niekum, P. Stone, "Importance sampling policy evaluation with an estimated behavior
    policy", ICML 2019 (an estimated pi_b can give *lower* error than the true one).
    Raghu et al., "Behaviour policy estimation in off-policy policy evaluation: calibration matters", 2018.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch

from backchannel._standardize import standardize
from backchannel.actions import ActionModel, gate_trace
from backchannel.errors import ParameterError, field_error_if
from backchannel.evaluate._behavior import BehaviorConfig, fit_behavior

if TYPE_CHECKING:
    from backchannel.dataset import Dataset, ShardedRows, Trajectory

__all__ = ["ONSET_MODELS", "OnsetConfig", "OnsetHazard", "fit_onset_hazard", "fit_onset_model", "onset_features"]

ONSET_MODELS = ("auto", "logistic", "mlp", "constant", "knn")
_CANDIDATES = ("constant", "logistic", "mlp")


@dataclass(frozen=True)
class OnsetConfig:
    """Which onset hazard ``evaluate --behavior bout`` uses and how the classifiers are fitted."""

    model: Literal["auto", "logistic", "mlp", "constant", "knn"] = "auto"
    """auto: the lowest held-out log-loss of constant, logistic and mlp; knn: the paper's neighbours"""
    validation_share: float = 0.2
    """share of the training split's trajectories (the last ones) held out to choose the model"""
    logistic_l2: tuple[float, ...] = (1e-4, 1e-3)
    """L2 penalties on the logistic regression's weights (per training state) tried; the held-out best is kept"""
    mlp_hidden: int = 64
    """hidden units of the MLP"""
    mlp_epochs: int = 6
    """passes over the training states; the epoch with the lowest validation loss is kept"""
    mlp_weight_decay: float = 1e-2
    mlp_lr: float = 1e-3
    batch: int = 4096
    seed: int = 0

    def __post_init__(self) -> None:
        field_error_if(self.model not in ONSET_MODELS, self, "model", f"must be one of {'|'.join(ONSET_MODELS)}")
        field_error_if(not 0 < self.validation_share < 1, self, "validation_share", "must be in (0, 1)")
        for name in ("mlp_hidden", "mlp_epochs", "batch"):
            whole = isinstance(getattr(self, name), int) and not isinstance(getattr(self, name), bool)
            field_error_if(not whole or getattr(self, name) < 1, self, name, "must be an integer >= 1")
        penalties = tuple(self.logistic_l2)
        if not penalties or not all(math.isfinite(v) and v >= 0 for v in penalties):
            raise ParameterError(f"OnsetConfig.logistic_l2={self.logistic_l2!r} must be one or more values >= 0")
        object.__setattr__(self, "logistic_l2", tuple(float(v) for v in penalties))
        if not (math.isfinite(self.mlp_weight_decay) and self.mlp_weight_decay >= 0):
            raise ParameterError(f"OnsetConfig.mlp_weight_decay={self.mlp_weight_decay!r} must be >= 0")
        field_error_if(not (math.isfinite(self.mlp_lr) and self.mlp_lr > 0), self, "mlp_lr", "must be > 0")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def onset_features(
    states: np.ndarray | ShardedRows,
    silent: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    *,
    rows: np.ndarray | None = None,
    speaking: np.ndarray | None = None,
) -> np.ndarray:
    """The standardised state and the agent's own history: log(1 + seconds since its last bout), its square
    and (``speaking`` given: some kind may not start while the agent speaks) whether it speaks.

    ``silent`` counts the steps since the agent's last bout (``backchannel.actions.gate_trace``); it is
    capped at 100 s so that the start of a dialog (no bout yet) is not an outlier. ``states`` may be
    a memory map and ``rows`` the rows of it to use (read block by block, never copied whole).
    """
    x = standardize(states, mean, std, rows=rows, columns=2 if speaking is None else 3)
    g = np.log1p(np.minimum(np.asarray(silent, np.float64), 4000) / 40.0).astype(np.float32)
    d = states.shape[1]
    x[:, d] = g
    x[:, d + 1] = g * g
    if speaking is not None:
        x[:, d + 2] = np.asarray(speaking, np.float32)
    return x


def _log_loss(p: np.ndarray, y: np.ndarray) -> float:
    """The mean log-loss of onset probabilities ``p`` (N, K) for the codes ``y`` (0: no onset)."""
    p = np.clip(p, 1e-9, 1 - 1e-9)
    none = np.clip(p.sum(axis=1), 1e-9, 1 - 1e-9)
    y = np.asarray(y, np.int64)
    taken = np.where(y > 0, np.log(p[np.arange(len(y)), np.maximum(y, 1) - 1]), np.log1p(-none))
    return float(-np.mean(taken))


def _onset_probabilities(logits: torch.Tensor) -> np.ndarray:
    """(N, K) P(onset of kind k) of the K logits against none's 0: the sigmoid for one kind (its stable
    form), the softmax over none and the kinds for several."""
    if logits.shape[1] == 1:
        return np.asarray(torch.sigmoid(logits).numpy(), np.float64)
    full = torch.cat([torch.zeros_like(logits[:, :1]), logits], dim=1)
    return np.asarray(torch.softmax(full.double(), dim=1)[:, 1:].numpy())


def _nll(logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The mean negative log-likelihood of codes ``y`` (as :func:`_onset_probabilities`)."""
    if logits.shape[1] == 1:
        return torch.nn.functional.binary_cross_entropy_with_logits(logits[:, 0], (y > 0).float())
    full = torch.cat([torch.zeros_like(logits[:, :1]), logits], dim=1)
    return torch.nn.functional.cross_entropy(full, y)


@dataclass
class OnsetHazard:
    """A fitted onset hazard: ``predict(features)`` in (0, 1), the model chosen and every candidate's loss."""

    kind: str
    predict: Callable[[np.ndarray], np.ndarray]
    validation_log_loss: dict[str, float]
    """each candidate's log-loss on the held-out training trajectories (what ``auto`` chose by)"""
    logistic_l2: float | None = None
    """the logistic regression's L2 penalty that did best on them"""

    def report(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "validation_log_loss": dict(self.validation_log_loss),
            "logistic_l2": self.logistic_l2,
        }


def _fit_torch(
    kind: str,
    x: np.ndarray,
    y: np.ndarray,
    k: int,
    config: OnsetConfig,
    x_val: np.ndarray | None,
    y_val: np.ndarray | None,
    l2: float = 0.0,
) -> Callable[[np.ndarray], np.ndarray]:
    """A logistic regression (L-BFGS) or a one-layer MLP (AdamW, the best held-out epoch) over K logits."""
    torch.manual_seed(config.seed)
    rates = np.clip([np.mean(y == code) for code in range(1, k + 1)], 1e-6, 1 - 1e-6)
    prior = torch.from_numpy(np.log(rates / (1 - rates.sum())).astype(np.float32))
    xt, yt = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(y.astype(np.int64))
    net: torch.nn.Module
    if kind == "logistic":
        linear = net = torch.nn.Linear(x.shape[1], k)
        torch.nn.init.zeros_(linear.weight)
        linear.bias.data[:] = prior
        opt = torch.optim.LBFGS(net.parameters(), lr=1, max_iter=300, history_size=20, line_search_fn="strong_wolfe")

        def closure() -> Any:
            opt.zero_grad()
            loss = _nll(net(xt), yt) + l2 * (linear.weight**2).sum() / 2
            loss.backward()  # type: ignore[no-untyped-call]
            return loss

        opt.step(closure)  # type: ignore[no-untyped-call]
    else:
        out = torch.nn.Linear(config.mlp_hidden, k)
        out.bias.data[:] = prior
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], config.mlp_hidden), torch.nn.ReLU(), out)
        adam = torch.optim.AdamW(net.parameters(), lr=config.mlp_lr, weight_decay=config.mlp_weight_decay)
        g = torch.Generator().manual_seed(config.seed)
        best: tuple[float, dict[str, Any] | None] = (math.inf, None)
        for _ in range(config.mlp_epochs):
            order = torch.randperm(len(xt), generator=g)
            for i in range(0, len(order), config.batch):
                b = order[i : i + config.batch]
                adam.zero_grad()
                loss = _nll(net(xt[b]), yt[b])
                loss.backward()  # type: ignore[no-untyped-call]
                adam.step()
            if x_val is not None and y_val is not None:
                with torch.no_grad():
                    held = _log_loss(_onset_probabilities(net(torch.from_numpy(x_val))), y_val)
                if held < best[0]:
                    best = (held, {name: v.clone() for name, v in net.state_dict().items()})
        if best[1] is not None:
            net.load_state_dict(best[1])

    def predict(features: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = [
                _onset_probabilities(net(torch.from_numpy(np.ascontiguousarray(features[i : i + 262_144]))))
                for i in range(0, len(features), 262_144)
            ]
        return np.concatenate(out) if out else np.zeros((0, k))

    return predict


def _fit(
    kind: str,
    x: np.ndarray,
    y: np.ndarray,
    k: int,
    config: OnsetConfig,
    x_val: np.ndarray | None = None,
    y_val: np.ndarray | None = None,
    l2: float = 0.0,
) -> Callable[[np.ndarray], np.ndarray]:
    if kind == "constant":  # each kind's Laplace-smoothed share of the steps
        rate = (np.bincount(y.astype(np.int64), minlength=k + 1)[1:] + 1) / (len(y) + k + 1)
        return lambda features: np.broadcast_to(rate, (len(features), k)).astype(np.float64)
    return _fit_torch(kind, x, y, k, config, x_val, y_val, l2)


def fit_onset_hazard(
    features: np.ndarray,
    onsets: np.ndarray,
    validation: np.ndarray,
    config: OnsetConfig = OnsetConfig(),
    *,
    kinds: int = 1,
    log: Callable[[str], None] = lambda message: None,
) -> OnsetHazard:
    """Fit the onset propensity on ready training steps (``features``; ``onsets``, the code started, 0 none,
    among ``kinds`` kinds); ``validation``: held out. ``predict`` gives (N, kinds) P(onset of each kind).

    Every candidate (``auto``: constant, logistic, mlp; else the one named) is fitted on the other steps
    and scored on the held-out ones; the winner is refitted on all of them, except the MLP, which keeps
    the epoch that did best on the held-out steps.
    """
    if config.model == "knn":
        raise ParameterError("OnsetConfig.model='knn' is fitted by the nearest-neighbour index, not here")
    y = np.asarray(onsets, np.int64)
    held = np.asarray(validation, bool)
    if len(y) != len(features) or len(held) != len(y):
        raise ParameterError(
            f"onset hazard: {len(features)} feature rows, {len(y)} labels, {len(held)} validation flags"
        )
    if held.all() or not held.any():
        raise ParameterError("onset hazard: the validation share must leave steps on both sides")
    candidates = _CANDIDATES if config.model == "auto" else (config.model,)
    losses: dict[str, float] = {}
    x_fit, y_fit, x_val, y_val = features[~held], y[~held], features[held], y[held]
    fitted: dict[str, Callable[[np.ndarray], np.ndarray]] = {}
    penalty: dict[str, float] = {}
    for kind in candidates:
        for l2 in config.logistic_l2 if kind == "logistic" else (0.0,):
            predict = _fit(kind, x_fit, y_fit, kinds, config, x_val, y_val, l2)
            loss = _log_loss(predict(x_val), y_val)
            label = f"{kind} (l2 {l2:g})" if kind == "logistic" else kind
            log(f"behavior policy: onset hazard {label}: held-out log-loss {loss:.6f}")
            if loss < losses.get(kind, math.inf):
                losses[kind], fitted[kind], penalty[kind] = loss, predict, l2
    chosen = min(losses, key=losses.__getitem__)
    # the MLP keeps the epoch that did best on the held-out steps, so it is not refitted on them
    final = fitted[chosen] if chosen == "mlp" else _fit(chosen, features, y, kinds, config, l2=penalty[chosen])
    return OnsetHazard(chosen, final, losses, penalty.get("logistic"))


@dataclass(frozen=True)
class _Trace:
    """Trajectories' logged rows and the gate's state at each: what the onset propensity is fitted on."""

    rows: np.ndarray
    codes: np.ndarray
    silent: np.ndarray
    speaking: np.ndarray
    ready: np.ndarray
    """(N,) some kind may start here"""
    trajectory: np.ndarray
    """(N,) the trajectory's index among those traced"""


def _trace(ds: Dataset, trajectories: Sequence[Trajectory], model: ActionModel) -> _Trace:
    rows = ds.rows(trajectories)
    codes = np.asarray(ds.actions[rows], np.int64)
    current, _, silent = gate_trace(codes, np.array([t.length for t in trajectories]))
    speaking = ds.agent_speaking(rows)
    ready = np.asarray(model.ready(current, silent, speaking).any(axis=1))
    which = np.repeat(np.arange(len(trajectories)), [t.length for t in trajectories])
    return _Trace(rows, codes, silent, speaking, ready, which)


def fit_onset_model(
    ds: Dataset,
    fold: int,
    model: ActionModel,
    config: OnsetConfig,
    knn: BehaviorConfig,
    *,
    log: Callable[[str], None] = lambda message: None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """The recorded behaviour's onset propensity (N, K) at every test row of fold ``fold``, and its report.

    Fitted on the training split's ready rows (no bout under way, the shortest gap passed, some kind
    allowed), with the code started there as the label: by ``config`` (the classifier of lowest held-out
    log-loss, :func:`fit_onset_hazard`) or, with ``config.model == "knn"``, the neighbours (``knn``).
    """
    train, test = _trace(ds, ds.split(fold, "train"), model), _trace(ds, ds.split(fold, "test"), model)
    mean, std = ds.normalization(fold)
    rows, codes = train.rows[train.ready], train.codes[train.ready]
    if config.model == "knn":
        log(f"behavior policy: {knn.k} nearest neighbours over {len(rows):,} onsets at ready states")
        neighbours = fit_behavior(ds.states, codes, mean=mean, std=std, config=knn, rows=rows)
        return neighbours.action_probabilities(ds.states, rows=test.rows, kinds=model.k), {"kind": "knn"}
    n_train = int(train.trajectory[-1]) + 1
    held = train.trajectory[train.ready] >= n_train - max(1, round(config.validation_share * n_train))
    log(f"behavior policy: onset hazard over {len(rows):,} ready training steps ({int((codes > 0).sum())} onsets)")
    talk = None if model.speaking_allowed.all() else train.speaking[train.ready]
    features = onset_features(ds.states, train.silent[train.ready], mean, std, rows=rows, speaking=talk)
    hazard = fit_onset_hazard(features, codes, held, config, kinds=model.k, log=log)
    del features
    talk = None if model.speaking_allowed.all() else test.speaking
    p = hazard.predict(onset_features(ds.states, test.silent, mean, std, rows=test.rows, speaking=talk))
    log(f"behavior policy: onset hazard {hazard.kind} (lowest held-out log-loss)")
    return np.clip(p, 1e-9, 1 - 1e-9), hazard.report()
