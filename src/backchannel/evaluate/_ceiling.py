"""The ceiling of what the state allows: privileged classifiers of the user's open opportunities.

A *ceiling* is an L2 logistic regression of the hidden label "the user's opportunity is open at this
step" (:func:`backchannel.evaluate._truth.opportunity_open`, read from the simulated corpus's hidden
truth), fitted on a fold's training dialogs, turned into a bout policy: at a ready step it starts a
laugh where P > ``probability`` (0.5, the research's rule in ``docs/learning.md``), not within
``refractory_s`` of the agent's last onset, through the same gate and exploration mixture as the
other references. ``ceiling-now`` sees the state alone; ``ceiling-memory`` also the states 1, 2, 3
and 4 s before it. Privileged (no learner can read the labels), they say how far a learner could
get from what the state holds.

A decision at row i sees the state of row i - 1, which is what the streaming extractor gives a
deployed policy at that step; :meth:`Ceiling.choice_at` (the logged rows) and
:meth:`Ceiling.sim_policy` (the simulator) make the same decision from the same history.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from backchannel.actions import ActionModel, gate_trace
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError
from backchannel.evaluate._truth import SimulatedOrigin, opportunity_open
from backchannel.learn import auc as roc_auc
from backchannel.learn import logistic
from backchannel.sim import BoutPolicy, PolicyView, SimPolicy

__all__ = ["Ceiling", "CeilingPolicy", "CeilingReference", "ceiling_references", "fit_ceilings"]

_NO_STATE = -np.inf  # the logit of a row that has heard no state yet


@dataclass(frozen=True, eq=False)
class Ceiling:
    """A fitted ceiling: logit = sum over lags of weights[l] . state(i - 1 - lags[l]) + bias."""

    name: str
    weights: np.ndarray
    """(L, D) on the raw states (the standardisation folded in), one row per lag"""
    bias: float
    lags: tuple[int, ...]
    """steps back from the state before the decision (0: that state itself)"""
    logit_threshold: float
    refractory: int
    """steps after the agent's last onset in which it starts none"""
    auc: float
    """held-out AUC of its logit against the hidden labels on the fold's test rows"""
    model: ActionModel

    @property
    def code(self) -> int:
        """The laugh's code in the action model (the one kind a ceiling starts)."""
        return _laugh_code(self.model)

    def logits(self, states: np.ndarray) -> np.ndarray:
        """(T,) the logit at each row of one trajectory's states (T, D); row 0 has heard none."""
        projected = np.asarray(states, np.float64) @ self.weights.T  # (T, L)
        t = len(projected)
        seen = np.maximum(np.arange(t)[:, None] - 1 - np.asarray(self.lags)[None, :], 0)
        out = projected[seen, np.arange(len(self.lags))[None, :]].sum(axis=1) + self.bias
        out[:1] = _NO_STATE
        return np.asarray(out)

    def choices(self, states: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """(T,) int: its choice (0 none, else the laugh's code) at each row of one trajectory, from its
        states (T, D) and the agent's action codes (T,)."""
        _, elapsed, _ = gate_trace(np.asarray(codes, np.int64), np.array([len(codes)]))
        go = (self.logits(states) > self.logit_threshold) & (_since_onset(elapsed) >= self.refractory)
        return np.where(go, self.code, 0)

    def choice_at(self, ds: Dataset, trajectories: Sequence[Trajectory]) -> np.ndarray:
        """(rows,) :meth:`choices` at every row of ``trajectories`` (concatenated in order), from the
        logged states and actions."""
        out = [self.choices(np.asarray(ds.states[t.rows]), np.asarray(ds.actions[t.rows])) for t in trajectories]
        return np.concatenate(out) if out else np.zeros(0, np.int64)

    def sim_policy(self) -> CeilingPolicy:
        """A fresh simulator policy making this ceiling's decisions."""
        return CeilingPolicy(self)


def _laugh_code(model: ActionModel) -> int:
    if "laugh" not in model.config.actions:
        raise ParameterError(f"a ceiling starts laughs; the action model has only {model.config.actions}")
    return model.config.actions.index("laugh") + 1


def _since_onset(elapsed: np.ndarray) -> np.ndarray:
    """(T,) steps since the last bout began (the gate's elapsed is 1 one step after an onset); large before any."""
    i = np.arange(len(elapsed))
    began = np.maximum.accumulate(np.where(elapsed == 1, i, -(1 << 40)))
    return np.asarray(i - began)


class CeilingPolicy(BoutPolicy):
    """A :class:`Ceiling` acting in the simulator through its action model's gate.

    Each row keeps a ring buffer of its last states' projections onto the ceiling's weights (as deep
    as the deepest lag) and the steps since the agent's last onset.
    """

    needs_observation = True

    def __init__(self, ceiling: Ceiling) -> None:
        super().__init__(model=ceiling.model)
        self.ceiling = ceiling
        self.depth = max(ceiling.lags) + 1

    def reset(self, n: int) -> None:
        super().reset(n)
        self.ring = np.zeros((n, self.depth, len(self.ceiling.lags)))
        self.heard = np.zeros(n, np.int64)  # states heard so far
        self.since = np.full(n, 1 << 40, np.int64)
        self.at = 0

    def onset(self, view: PolicyView) -> np.ndarray:
        assert view.observation is not None
        c = self.ceiling
        obs = np.asarray(view.observation)
        heard = obs.any(axis=1)  # the extractor gives zeros until its first full window
        self.at = (self.at + 1) % self.depth
        self.ring[:, self.at] = np.asarray(obs, np.float64) @ c.weights.T
        self.heard = np.where(heard, self.heard + 1, 0)
        self.since = np.where(self.gate.elapsed == 1, 0, self.since + 1)
        rows = np.arange(len(obs))
        logit = np.full(len(obs), c.bias)
        for k, lag in enumerate(c.lags):
            back = np.minimum(lag, np.maximum(self.heard - 1, 0))
            logit = logit + self.ring[rows, (self.at - back) % self.depth, k]
        go = (self.heard > 0) & (logit > c.logit_threshold) & (self.since >= c.refractory)
        return self.model.target_onset(np.where(go, c.code, 0))


def _decision_rows(
    ds: Dataset,
    trajectories: Sequence[Trajectory],
    origin: SimulatedOrigin,
    model: ActionModel,
    lags: np.ndarray,
    stride: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(x (R, L * D) float32, label (R,)): the states a decision sees (lag by lag) and the hidden label at
    the ready rows of ``trajectories`` where a decision is made: every logged onset, every ``stride``-th other."""
    xs, ys = [], []
    laugh = _laugh_code(model) - 1
    for t in trajectories:
        codes = np.asarray(ds.actions[t.rows], np.int64)
        current, _, silent = gate_trace(codes, np.array([t.length]))
        ready = model.ready(current, silent)[:, laugh]
        i = np.arange(t.length)
        idx = np.flatnonzero(ready & (i >= 1) & ((codes == laugh + 1) | (i % stride == 0)))
        states = np.asarray(ds.states[t.rows], np.float32)
        xs.append(np.concatenate([states[np.maximum(idx - 1 - lag, 0)] for lag in lags], axis=1))
        ys.append(opportunity_open([t], origin)[idx])
    return np.concatenate(xs), np.concatenate(ys)


def fit_ceilings(
    ds: Dataset,
    fold: int,
    origin: SimulatedOrigin,
    model: ActionModel,
    *,
    memory_s: Sequence[float] = (1.0, 2.0, 3.0, 4.0),
    probability: float = 0.5,
    refractory_s: float = 5.0,
    stride: int = 16,
    c: float = 0.05,
) -> tuple[Ceiling, Ceiling]:
    """``ceiling-now`` and ``ceiling-memory`` (the states ``memory_s`` back as well), fitted on ``fold``'s
    training dialogs (ready rows: every logged onset and every ``stride``-th other), standardised by
    those rows, penalty ``c`` as scikit-learn's C; each scored by its held-out AUC on the test split."""
    if not 0 < probability < 1:
        raise ParameterError(f"ceiling probability {probability}: expected a value in (0, 1)")
    step_s = model.step_s
    lags = np.array([0, *(int(round(s / step_s)) for s in memory_s)], np.int64)
    x, y = _decision_rows(ds, ds.split(fold, "train"), origin, model, lags, stride)
    if y.all() or not y.any():
        raise ParameterError(f"fold {fold}: a ceiling needs training rows both in and out of an opportunity")
    test_x, test_y = _decision_rows(ds, ds.split(fold, "test"), origin, model, lags, stride)
    mean = x.mean(axis=0, dtype=np.float64)
    std = np.maximum(x.std(axis=0, dtype=np.float64), 1e-6)
    x -= mean.astype(np.float32)
    x /= std.astype(np.float32)
    d = ds.states.shape[1]
    out = []
    for name, width in (("ceiling-now", 1), ("ceiling-memory", len(lags))):
        theta = logistic(x[:, : width * d], y, c, tol=1e-10, ftol=1e-12, max_iter=1000)[0]
        w = theta[:-1] / std[: width * d]
        bias = float(theta[-1] - w @ mean[: width * d])
        auc = roc_auc(test_y, test_x[:, : width * d].astype(np.float64) @ w + bias) if len(test_y) else float("nan")
        out.append(
            Ceiling(
                name,
                w.reshape(width, d),
                bias,
                tuple(int(v) for v in lags[:width]),
                float(np.log(probability / (1 - probability))),
                int(round(refractory_s / step_s)),
                auc,
                model,
            )
        )
    return out[0], out[1]


@dataclass(frozen=True, eq=False)
class CeilingReference:
    """A ceiling as a reference policy of an evaluation: its choice at the test rows and its simulator policy."""

    name: str
    choice: np.ndarray
    """(rows,) int: the choice (0 none, else the laugh's code) at every test row, concatenated in order"""
    sim_policy: Callable[[], SimPolicy]
    """makes a fresh simulator policy of it"""
    auc: float
    digest: str
    """what its decisions depend on (its weights, lags, threshold and refractory period): a truth cache's key"""


def ceiling_references(
    ds: Dataset, fold: int, origin: SimulatedOrigin, model: ActionModel, test: Sequence[Trajectory]
) -> list[CeilingReference]:
    """``ceiling-now`` and ``ceiling-memory`` of ``fold`` as references beside never, random bouts and the
    oracle: each one's choice at every row of ``test`` and a maker of its simulator policy."""
    import hashlib

    out = []
    for ce in fit_ceilings(ds, fold, origin, model):
        key = hashlib.sha256(ce.weights.tobytes())
        key.update(repr((ce.bias, ce.lags, ce.logit_threshold, ce.refractory)).encode())
        out.append(CeilingReference(ce.name, ce.choice_at(ds, test), ce.sim_policy, ce.auc, key.hexdigest()[:16]))
    return out
