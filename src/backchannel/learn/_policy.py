"""A trained network as a policy over none and K backchannel kinds: its choice, its target policies, acting.

At a step the candidate is the kind of largest advantage A(k) = Q(s, k) - Q(s, none) among the kinds
allowed now (``only``: one kind alone). Its *score* is sigmoid(A), for one kind softmax(Q)[laugh] (for
the supervised baseline the same formula gives its predicted probability). A :class:`Choice` acts on
the score: ``greedy`` where it exceeds 0.5 (A > 0), ``rate`` where it reaches a threshold set on
evaluation data (:func:`target_policies`). The threshold is a score, the number the live agent applies
(``agent --threshold``), and the comparison is made on scores so that a laugh policy's decisions are
those it has always made; sigmoid saturates in float64 (every A above about 37 scores 1.0), so a rate
threshold of 1.0 chooses every such step, as the agent does.

Recurrent networks run **statefully over each whole dialog** from a zero state (:func:`q_values`),
the way the real-time agent runs them. :class:`NetworkPolicy` runs the network step by step over N
rows through the gate of :mod:`backchannel.actions`: the one policy object that the simulator's truth,
the Gymnasium environment and the live agent act with. These live in ``learn`` (not ``evaluate``) so
that the agent can use them without importing evaluation code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from backchannel.actions import ActionModel, Gate
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError, field_error_if
from backchannel.learn._networks import QNetwork
from backchannel.learn._step import NetworkStep

__all__ = ["DEFAULT_FRACTIONS", "Choice", "NetworkPolicy", "onset_fraction", "q_values", "scores", "target_policies"]

DEFAULT_FRACTIONS = (0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.2, 0.3, 0.5)
"""the rate sweep: the share of the steps in a bout, from a third of the data's laugh rate to half"""


def scores(advantage: np.ndarray) -> np.ndarray:
    """sigmoid(A), computed stably as 0.5 (1 + tanh(A / 2)); 0 where A is -inf (no kind allowed)."""
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * np.asarray(advantage, np.float64))))


@torch.no_grad()
def q_values(net: QNetwork, dataset: Dataset, trajectories: Sequence[Trajectory]) -> np.ndarray:
    """Q (N, K + 1) at every row of ``trajectories`` (concatenated in order); recurrent nets statefully per dialog."""
    device = net.mean.device
    out = []
    for t in trajectories:
        x = torch.from_numpy(np.array(dataset.states[t.rows], np.float32)).to(device)
        q = net(x[None])[0][0] if net.recurrent else net(x)[0]
        out.append(q.cpu().numpy().astype(np.float64))
    return np.concatenate(out) if out else np.zeros((0, net.config.actions))


@dataclass(frozen=True)
class Choice:
    """How a policy chooses at a step: the allowed kind of largest advantage, where its score is high enough.

    ``greedy`` acts where the score exceeds ``threshold`` (0.5: A > 0), ``rate`` where it is at least
    ``threshold`` (set so that a ``fraction`` of the steps would be in a bout, :func:`target_policies`).
    """

    name: str
    kind: Literal["greedy", "rate"] = "greedy"
    threshold: float = 0.5
    """the score sigmoid(A) it acts at (the agent's ``--threshold``)"""
    only: int = 0
    """0: any kind; k >= 1: only the kind of code k"""
    fraction: float = math.nan
    """rate: the share of the steps in a bout asked for"""

    def __post_init__(self) -> None:
        field_error_if(self.kind not in ("greedy", "rate"), self, "kind", "must be greedy|rate")

    def best(self, q: np.ndarray, allowed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(the best allowed code (N,), its advantage (N,), -inf where no kind is allowed)."""
        q = np.asarray(q, np.float64)
        ok = np.ones((len(q), q.shape[1] - 1), bool) if allowed is None else np.asarray(allowed, bool)
        if self.only:
            ok = ok & (np.arange(1, q.shape[1]) == self.only)[None, :]
        adv = np.where(ok, q[:, 1:] - q[:, :1], -np.inf)
        best = adv.argmax(axis=1)
        return best + 1, adv[np.arange(len(q)), best]

    def choose(self, q: np.ndarray, allowed: np.ndarray | None = None) -> np.ndarray:
        """(N,) the chosen code per step (0: none) among the ``allowed`` kinds (N, K; None: all)."""
        best, adv = self.best(q, allowed)
        score = scores(adv)
        act = score > self.threshold if self.kind == "greedy" else score >= self.threshold
        return np.asarray(np.where(act & np.isfinite(adv), best, 0), np.int64)

    def to_dict(self) -> dict[str, object]:
        return {"name": self.name, "kind": self.kind, "threshold": self.threshold, "only": self.only}


def onset_fraction(fraction: float, model: ActionModel) -> float:
    """The share of ready steps that must start a bout for ``fraction`` of all steps to be in one (bout model).

    A cycle is a bout (mean length L), the gap G and a wait of mean 1 / h: f = L / (L + G + 1 / h), L and
    G averaged over the kinds with the data's onset rates as weights.
    """
    w = model.h0 / model.h0.sum()
    mean = float(np.sum(w * np.array([x.mean for x in model.lengths])))
    wait = mean * (1 - fraction) / fraction - float(np.sum(w * model.gaps))
    return float(min(1.0, 1.0 / max(wait, 1.0)))


def target_policies(
    q: np.ndarray,
    allowed: np.ndarray,
    model: ActionModel,
    *,
    fractions: Sequence[float] = DEFAULT_FRACTIONS,
    per_kind: bool = True,
) -> list[Choice]:
    """Greedy, one rate policy per fraction and (``per_kind``, several kinds) each kind alone, on these rows.

    A rate policy's threshold is the score reached by the share of the rows where some kind is
    ``allowed`` (N, K) that, choosing, would keep ``fraction`` of the steps in a bout: under the
    ``bout`` model the :func:`onset_fraction` over the onset rate (chosen rows start with it), under
    ``step`` the fraction itself.
    """
    if len(q) == 0:
        raise ParameterError("no evaluation steps to set the rate thresholds on")
    for f in fractions:
        if not 0 < f < 1:
            raise ParameterError(f"rate fraction {f!r} must be in (0, 1)")
    ready = np.asarray(allowed, bool).any(axis=1)
    bout = model.config.model == "bout" and bool(ready.any())
    _, adv = Choice("any").best(q, allowed if bout else None)
    pool = np.sort(scores(adv[ready] if bout else adv))[::-1]
    policies = [Choice("greedy")]
    for f in fractions:
        share = min(1.0, onset_fraction(f, model) / model.config.onset_rate) if bout else f
        k = max(1, int(round(share * len(pool))))
        policies.append(Choice(f"rate-{f:g}", "rate", float(pool[k - 1]), fraction=float(f)))
    if per_kind and model.k > 1:
        policies += [Choice(f"only-{name}", only=code) for code, name in enumerate(model.names[1:], start=1)]
    return policies


class NetworkPolicy:
    """A Q-network over none and K kinds acting through the gate, step by step (a :class:`SimPolicy`).

    ``reset(n)`` gives every row a zero recurrent state; each call hears the rows' states and returns
    (N, K + 1) probabilities over its codes (``world_codes`` maps them to the simulator's). Under the
    ``bout`` model its :class:`Choice` among the kinds the gate allows now decides the onset: ``lambda``
    on the chosen kind mixed with each kind's data rate, as evaluated, or (``deterministic``) the choice
    alone, as a deployed agent acts. Under ``step`` it puts 1 - eps on its choice at every step (or
    all of it, ``deterministic``).
    """

    needs_observation = True

    def __init__(
        self, net: QNetwork, model: ActionModel, *, choice: Choice | None = None, deterministic: bool = False
    ) -> None:
        if net.config.actions != model.k + 1:
            raise ParameterError(
                f"NetworkPolicy: the network has {net.config.actions} actions, the action model {model.k} kinds + none"
            )
        self.net, self.model, self.deterministic = net, model, deterministic
        self.choice = choice or Choice("greedy")
        self.bout = model.config.model == "bout"
        self.gate = Gate(model)
        self.network = NetworkStep(net)  # the network's own function, stepped in NumPy (small batches)
        self.world_codes = model.world_codes

    def reset(self, n: int) -> None:
        self.network.reset(n)
        self.gate.reset(n)

    def __call__(self, view: object) -> np.ndarray:
        obs = np.asarray(view.observation, np.float32)  # type: ignore[attr-defined]
        if self.network.recurrent and len(self.network.h) == 0:
            self.network.reset(len(obs))
        q = self.network.step(obs).astype(np.float64)
        if not self.bout:
            one = self.choice.choose(q)[:, None] == np.arange(self.model.k + 1)[None, :]
            eps = 0.0 if self.deterministic else self.model.config.explore
            return np.where(one, 1.0 - eps, eps / self.model.k)
        self.gate.observe(self.model.own_codes(view.agent_doing))  # type: ignore[attr-defined]
        speaking = np.asarray(view.agent_speaking, np.bool_)  # type: ignore[attr-defined]
        chosen = self.choice.choose(q, self.model.ready(self.gate.current, self.gate.silent, speaking))
        onset = self.model.chosen_onset(chosen) if self.deterministic else self.model.target_onset(chosen)
        return self.gate.probabilities(onset, speaking)
