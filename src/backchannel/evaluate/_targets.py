"""Target policies from a trained network: greedy, and laugh-rate policies that laugh a chosen fraction of steps.

The importance weights of off-policy evaluation need probabilities, so, as in the paper, every
deterministic choice gets probability 0.95 and the other action 0.05. A network's *laugh score* is
softmax(Q)[laugh] = sigmoid(Q(s, laugh) - Q(s, silent)) (for the supervised baseline the same formula
gives its predicted probability). The greedy policy laughs where the score exceeds 0.5; a rate
policy laughs where the score reaches the quantile that makes ``fraction`` of the evaluation steps
laugh (the paper's Q-learners laugh far more often than the 1.5 % of the data, which is why the
rate is controlled).

Recurrent networks run **statefully over each whole dialog** from a zero state, one step at a time
in effect: the way the real-time agent runs them (``docs/learning.md`` gives the experiment that
chose this over windows of L).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError
from backchannel.learn import QNetwork

__all__ = [
    "DEFAULT_FRACTIONS",
    "NetworkPolicy",
    "TargetPolicy",
    "laugh_scores",
    "q_values",
    "target_policies",
]

DEFAULT_FRACTIONS = (0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.2, 0.3, 0.5)
"""the laugh-rate sweep: from a third of the data's rate to half of all steps"""


@torch.no_grad()
def q_values(net: QNetwork, dataset: Dataset, trajectories: Sequence[Trajectory]) -> np.ndarray:
    """Q (N, 2) at every row of ``trajectories`` (concatenated in order); recurrent nets statefully per dialog."""
    device = net.mean.device
    out = []
    for t in trajectories:
        x = torch.from_numpy(np.array(dataset.states[t.rows], np.float32)).to(device)
        q = net(x[None])[0][0] if net.recurrent else net(x)[0]
        out.append(q.cpu().numpy().astype(np.float64))
    return np.concatenate(out) if out else np.zeros((0, 2))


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


def target_policies(
    scores: np.ndarray, *, fractions: Sequence[float] = DEFAULT_FRACTIONS, confidence: float = 0.95
) -> list[TargetPolicy]:
    """The greedy policy and one rate policy per fraction, thresholds set on these evaluation ``scores``."""
    if len(scores) == 0:
        raise ParameterError("no evaluation steps to set the laugh-rate thresholds on")
    for f in fractions:
        if not 0 < f < 1:
            raise ParameterError(f"laugh fraction {f!r} must be in (0, 1)")
    policies = [TargetPolicy("greedy", "greedy", 0.5, float(np.mean(scores > 0.5)), confidence)]
    ordered = np.sort(scores)[::-1]
    for f in fractions:
        k = max(1, int(round(f * len(scores))))
        threshold = float(ordered[k - 1])
        policies.append(TargetPolicy(f"rate-{f:g}", "rate", threshold, float(f), confidence))
    return policies


class NetworkPolicy:
    """A target policy as the simulator runs it: the network hears each row's states step by step.

    A :class:`backchannel.sim.SimPolicy`: ``reset(n)`` gives every row a zero recurrent state, each
    call advances them one step and returns pi(laugh | history). ``deterministic`` returns the
    choice itself (1 or 0), as a deployed agent acts, instead of the evaluated 0.95 / 0.05 policy.
    """

    needs_observation = True

    def __init__(self, net: QNetwork, policy: TargetPolicy, *, deterministic: bool = False) -> None:
        self.net, self.policy, self.deterministic = net, policy, deterministic
        self.state: tuple[torch.Tensor, torch.Tensor] | None = None

    def reset(self, n: int) -> None:
        self.state = None

    @torch.no_grad()
    def __call__(self, view: object) -> np.ndarray:
        obs = torch.from_numpy(np.asarray(view.observation, np.float32)).to(self.net.mean.device)  # type: ignore[attr-defined]
        if self.net.recurrent:
            q, self.state = self.net(obs[:, None], self.state)
            q = q[:, 0]
        else:
            q = self.net(obs)[0]
        scores = laugh_scores(q.cpu().numpy().astype(np.float64))
        if self.deterministic:
            return np.asarray(self.policy.chooses_laugh(scores), np.float64)
        return np.asarray(self.policy.laugh_probability(scores))
