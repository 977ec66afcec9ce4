"""A trained network as a policy: laugh scores, the greedy or thresholded choice, and acting step by step.

A network's *laugh score* is softmax(Q)[laugh] = sigmoid(Q(s, laugh) - Q(s, silent)) (for the
supervised baseline the same formula gives its predicted probability). A :class:`TargetPolicy`
turns scores into a deterministic choice (greedy: score > 0.5; rate: score >= a threshold) and, for
off-policy evaluation, into probabilities. :class:`NetworkPolicy` runs the network step by step over
N rows (recurrent state carried), through the bout gate of :mod:`backchannel.actions`: the one
policy object that the simulator's truth, the Gymnasium environment and the live agent act with.
These live in ``learn`` (not ``evaluate``) so that the agent can use them without importing
evaluation code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from backchannel.actions import ActionModel, Gate
from backchannel.errors import ParameterError
from backchannel.learn._networks import QNetwork
from backchannel.learn._step import NetworkStep

__all__ = ["KindChoice", "KindNetworkPolicy", "NetworkPolicy", "TargetPolicy", "greedy_kind", "laugh_scores"]


def laugh_scores(q: np.ndarray) -> np.ndarray:
    """softmax(Q)[laugh] of Q (N, 2), computed stably as a sigmoid of the difference."""
    d = np.asarray(q[:, 1] - q[:, 0], np.float64)
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * d)))


@dataclass(frozen=True)
class TargetPolicy:
    """A deterministic choice made stochastic: ``confidence`` on the chosen action.

    ``kind`` is ``greedy`` (laugh where the score exceeds 0.5) or ``rate`` (laugh where the score is
    at least ``threshold``, set so that ``fraction`` of the evaluation steps laugh).
    """

    name: str
    kind: str
    threshold: float
    fraction: float
    """the laugh fraction asked for (rate), or the one the greedy choice gives"""
    confidence: float = 0.95

    def __post_init__(self) -> None:
        if self.kind not in ("greedy", "rate"):
            raise ParameterError(f"TargetPolicy.kind={self.kind!r} must be greedy|rate")
        if not 0.5 <= self.confidence < 1:
            raise ParameterError(f"TargetPolicy.confidence={self.confidence!r} must be in [0.5, 1)")

    def chooses_laugh(self, scores: np.ndarray) -> np.ndarray:
        """The deterministic choice per step."""
        if self.kind == "greedy":
            return np.asarray(scores > self.threshold)
        return np.asarray(scores >= self.threshold)

    def laugh_probability(self, scores: np.ndarray) -> np.ndarray:
        """pi(laugh | s) per step: ``confidence`` where it chooses to laugh, ``1 - confidence`` elsewhere."""
        return np.where(self.chooses_laugh(scores), self.confidence, 1.0 - self.confidence)


class NetworkPolicy:
    """A target policy as the simulator runs it: the network hears each row's states step by step.

    A :class:`backchannel.sim.SimPolicy`: ``reset(n)`` gives every row a zero recurrent state, each
    call advances them one step and returns pi(laugh | history). With a ``bout`` ``model`` the choice
    decides onsets through the gate (mixed with random bouts at the data's rate, as evaluated);
    ``deterministic`` acts on the choice itself, as a deployed agent does, instead of the evaluated
    mixture (or, under the ``step`` model, instead of 0.95 / 0.05 at every step).
    """

    needs_observation = True

    def __init__(
        self, net: QNetwork, policy: TargetPolicy, *, deterministic: bool = False, model: ActionModel | None = None
    ) -> None:
        self.net, self.policy, self.deterministic = net, policy, deterministic
        self.model = model if model is not None and model.config.kind == "bout" else None
        self.gate = Gate(self.model) if self.model is not None else None
        self.network = NetworkStep(net)  # the network's own function, stepped in NumPy (small batches)

    def reset(self, n: int) -> None:
        self.network.reset(n)
        if self.gate is not None:
            self.gate.reset(n)

    def __call__(self, view: object) -> np.ndarray:
        obs = np.asarray(view.observation, np.float32)  # type: ignore[attr-defined]
        if self.network.recurrent and len(self.network.h) == 0:
            self.network.reset(len(obs))
        scores = laugh_scores(self.network.step(obs).astype(np.float64))
        choose = self.policy.chooses_laugh(scores)
        if self.gate is not None and self.model is not None:
            self.gate.observe(view.agent_laughing)  # type: ignore[attr-defined]
            onset = self.model.chosen_onset(choose) if self.deterministic else self.model.target_onset(choose)
            return self.gate.laugh_probability(onset)
        if self.deterministic:
            return np.asarray(choose, np.float64)
        return np.asarray(self.policy.laugh_probability(scores))


def greedy_kind(q: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """(N,) the greedy action code of Q (N, K + 1) among the kinds ``allowed`` (N, K) now (none always is)."""
    return KindChoice("greedy").choice(q, allowed)


@dataclass(frozen=True)
class KindChoice:
    """How a K-kind policy chooses at a step: which kind, and whether to act at all.

    The candidate is the allowed kind of largest advantage A(k) = Q(s, k) - Q(s, none) (``only``: that one
    kind alone). ``greedy`` acts where A > 0; ``rate`` where A >= ``threshold`` (set on evaluation data so
    that a share of the ready steps choose to act, see :func:`backchannel.evaluate.kind_policies`).
    """

    name: str
    kind: str = "greedy"
    threshold: float = 0.0
    only: int = 0
    """0: any kind; k >= 1: only the kind of code k"""

    def __post_init__(self) -> None:
        if self.kind not in ("greedy", "rate"):
            raise ParameterError(f"KindChoice.kind={self.kind!r} must be greedy|rate")

    def advantage(self, q: np.ndarray, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(best code (N,), its advantage (N,), -inf where no kind is allowed)."""
        q = np.asarray(q, np.float64)
        ok = np.asarray(allowed, bool)
        if self.only:
            ok = ok & (np.arange(1, q.shape[1]) == self.only)[None, :]
        adv = np.where(ok, q[:, 1:] - q[:, :1], -np.inf)
        best = adv.argmax(axis=1)
        return best + 1, adv[np.arange(len(q)), best]

    def choice(self, q: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        """(N,) the chosen code per step (0: none)."""
        best, adv = self.advantage(q, allowed)
        act = adv > 0 if self.kind == "greedy" else adv >= self.threshold
        return np.asarray(np.where(act & np.isfinite(adv), best, 0), np.int64)

    def to_dict(self) -> dict[str, object]:
        return {"name": self.name, "kind": self.kind, "threshold": self.threshold, "only": self.only}


class KindNetworkPolicy:
    """A Q-network over none and K backchannel kinds acting through the K-kind gate (a :class:`SimPolicy`).

    At each step the network hears the user's state; among the kinds the gate allows now (ready, and
    listening for those that need it) its :class:`KindChoice` decides the onset: ``lambda`` on the chosen
    kind, mixed with each kind's data rate as evaluated, or the choice alone when ``deterministic``.
    It returns (N, K + 1) probabilities over its codes; ``world_codes`` (its model's) maps them to the
    simulator's.
    """

    needs_observation = True

    def __init__(
        self,
        net: QNetwork,
        model: ActionModel,
        *,
        choice: KindChoice | None = None,
        deterministic: bool = False,
    ) -> None:
        if net.config.actions != model.k + 1:
            raise ParameterError(
                f"KindNetworkPolicy: the network has {net.config.actions} actions, the kinds {model.k} + none"
            )
        self.net, self.model, self.deterministic = net, model, deterministic
        self.choose = choice or KindChoice("greedy")
        self.gate = Gate(model)
        self.network = NetworkStep(net)
        self.world_codes = model.world_codes

    def reset(self, n: int) -> None:
        self.network.reset(n)
        self.gate.reset(n)

    def __call__(self, view: object) -> np.ndarray:
        obs = np.asarray(view.observation, np.float32)  # type: ignore[attr-defined]
        if self.network.recurrent and len(self.network.h) == 0:
            self.network.reset(len(obs))
        q = self.network.step(obs).astype(np.float64)
        self.gate.observe(self.model.own_codes(view.agent_doing))  # type: ignore[attr-defined]
        speaking = np.asarray(view.agent_speaking, np.bool_)  # type: ignore[attr-defined]
        allowed = self.model.ready(self.gate.current, self.gate.silent, speaking)
        choice = self.choose.choice(q, allowed)
        onset = self.model.chosen_onset(choice) if self.deterministic else self.model.target_onset(choice)
        return self.gate.probabilities(onset, speaking)
