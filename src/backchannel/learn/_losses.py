r"""The batch learners' losses: DQN, Double DQN, discrete CQL and discrete BCQ, and the supervised baseline.

All take Q-values already computed (so feed-forward and recurrent networks share them): ``q``
(B, A) of the online net at s, ``q_next_online`` and ``q_next_target`` (B, A) at s', the actions,
rewards and a mask of rows whose s' exists (the last row of a dialog is a truncation: it has no
next state and is left out).

.. math::

    y_{\text{DQN}} = r + \gamma \max_{a'} Q_{\bar\theta}(s', a') \qquad
    y_{\text{DDQN}} = r + \gamma\, Q_{\bar\theta}(s', \arg\max_{a'} Q_\theta(s', a'))

    L_{\text{CQL}} = L_{\text{TD}}(y_{\text{DDQN}})
        + \alpha\, \mathbb{E}\big[\log \textstyle\sum_a e^{Q_\theta(s, a)} - Q_\theta(s, a)\big]

    y_{\text{BCQ}} = r + \gamma\, Q_{\bar\theta}\big(s', \arg\max_{a':\, G(a'|s') / \max_b G(b|s') \ge \tau}
        Q_\theta(s', a')\big)

References:
    V. Mnih et al., "Human-level control through deep reinforcement learning", Nature 2015.
    H. van Hasselt et al., "Deep reinforcement learning with double Q-learning", AAAI 2016.
    A. Kumar et al., "Conservative Q-learning for offline reinforcement learning", NeurIPS 2020.
    S. Fujimoto et al., "Benchmarking batch deep reinforcement learning algorithms", 2019 (discrete BCQ).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from backchannel.errors import ParameterError, field_error_if

__all__ = ["LEARNERS", "LearnerConfig", "Losses", "StackedLosses", "q_loss", "supervised_loss", "td_target"]

LEARNERS = ("dqn", "double-dqn", "cql", "bcq", "onestep")


@dataclass(frozen=True)
class LearnerConfig:
    """The learner: which target, which TD loss, and the conservative learners' weights."""

    kind: Literal["dqn", "double-dqn", "cql", "bcq", "onestep"] = "double-dqn"
    """dqn, double-dqn, cql (discrete, on the double-DQN target), bcq (discrete), or onestep (the history
    model's closed-form fit, ``learn/_onestep.py``)"""
    gamma: float = 0.99
    """discount"""
    td_loss: Literal["mse", "huber"] = "huber"
    """squared or Huber (smooth L1) TD error"""
    cql_alpha: float = 1.0
    """weight of CQL's conservative term"""
    bcq_threshold: float = 0.3
    """BCQ keeps actions whose imitation probability is at least this fraction of the most likely's"""

    def __post_init__(self) -> None:
        field_error_if(self.kind not in LEARNERS, self, "kind", f"must be one of {', '.join(LEARNERS)}")
        field_error_if(not 0 <= self.gamma < 1, self, "gamma", "must be in [0, 1)")
        field_error_if(self.td_loss not in ("mse", "huber"), self, "td_loss", "must be mse|huber")
        field_error_if(not self.cql_alpha >= 0, self, "cql_alpha", "must be >= 0")
        field_error_if(not 0 <= self.bcq_threshold <= 1, self, "bcq_threshold", "must be in [0, 1]")


@dataclass(frozen=True)
class Losses:
    """One update's losses (floats, for logging)."""

    total: float
    td: float
    conservative: float = 0.0
    imitation: float = 0.0
    mean_q: float = 0.0


def td_target(
    config: LearnerConfig,
    rewards: torch.Tensor,
    q_next_online: torch.Tensor,
    q_next_target: torch.Tensor,
    *,
    bc_logits_next: torch.Tensor | None = None,
    discount: torch.Tensor | None = None,
) -> torch.Tensor:
    """The bootstrapped target y (B,) of the configured learner (no gradient flows through it).

    ``discount`` (B,) replaces gamma per tuple (decision transitions: gamma to the power of the steps to
    the next decision)."""
    with torch.no_grad():
        if config.kind == "dqn":
            nxt = q_next_target.max(dim=-1).values
        else:
            scores = q_next_online
            if config.kind == "bcq":
                if bc_logits_next is None:
                    raise ParameterError("BCQ needs the imitation network's logits at s'")
                probs = F.softmax(bc_logits_next, dim=-1)
                allowed = probs / probs.max(dim=-1, keepdim=True).values >= config.bcq_threshold
                scores = torch.where(allowed, q_next_online, torch.full_like(q_next_online, -torch.inf))
            best = scores.argmax(dim=-1, keepdim=True)
            nxt = q_next_target.gather(-1, best).squeeze(-1)
        return rewards + (config.gamma if discount is None else discount) * nxt


def q_loss(
    config: LearnerConfig,
    q: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    q_next_online: torch.Tensor,
    q_next_target: torch.Tensor,
    mask: torch.Tensor,
    *,
    bc_logits: torch.Tensor | None = None,
    bc_logits_next: torch.Tensor | None = None,
    discount: torch.Tensor | None = None,
) -> tuple[torch.Tensor, Losses]:
    """The loss to minimise for one batch of (possibly sequence) rows; ``mask`` selects valid rows."""
    y = td_target(config, rewards, q_next_online, q_next_target, bc_logits_next=bc_logits_next, discount=discount)
    q_taken = q.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    m = mask.float()
    count = m.sum().clamp(min=1.0)
    if config.td_loss == "mse":
        err = (q_taken - y) ** 2
    else:
        err = F.smooth_l1_loss(q_taken, y, reduction="none")
    td = (err * m).sum() / count
    total = td
    conservative = torch.zeros(())
    imitation = torch.zeros(())
    if config.kind == "cql":
        conservative = ((torch.logsumexp(q, dim=-1) - q_taken) * m).sum() / count
        total = total + config.cql_alpha * conservative
    if config.kind == "bcq":
        if bc_logits is None:
            raise ParameterError("BCQ needs the imitation network's logits at s")
        ce = F.cross_entropy(bc_logits.reshape(-1, bc_logits.shape[-1]), actions.long().reshape(-1), reduction="none")
        imitation = (ce * m.reshape(-1)).sum() / count
        total = total + imitation
    mean_q = float((q_taken.detach() * m).sum() / count)
    losses = Losses(
        float(total.detach()), float(td.detach()), float(conservative.detach()), float(imitation.detach()), mean_q
    )
    return total, losses


def supervised_loss(logits: torch.Tensor, actions: torch.Tensor, *, laugh_weight: float = 1.0) -> torch.Tensor:
    """The supervised baseline: cross-entropy on the action labels, every backchannel kind weighted by
    ``laugh_weight`` (laughs are about 1.5 % of steps; ``laugh_weight = 1 / 0.015`` balances the classes)."""
    weight = torch.full((logits.shape[-1],), laugh_weight, dtype=logits.dtype, device=logits.device)
    weight[0] = 1.0  # every backchannel kind weighted alike against none
    return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.long().reshape(-1), weight=weight)


class StackedLosses:
    """Each of R runs' loss (R,) on their stacked Q-values, as :func:`q_loss` (DQN, Double DQN, CQL) or
    :func:`supervised_loss` gives it for that run alone; the runs' settings become per-run constants once.

    A separate, vectorised form rather than :func:`q_loss` called per run: a stack exists to replace
    the R runs' few dozen small tensor operations each by one set (calling :func:`q_loss` R times would
    bring the per-run dispatch back), and its runs may mix learners, TD losses and discounts, chosen
    per run by ``torch.where``. It covers only what stacks take (no BCQ, no decision transitions), and
    ``tests/learn/test_stacked.py`` holds it equal to :func:`q_loss` run by run.
    """

    def __init__(
        self,
        family: Literal["q", "supervised"],
        learners: Sequence[LearnerConfig],
        laugh_weights: Sequence[float],
        dims: int,
        device: torch.device,
    ) -> None:
        shape = (-1,) + (1,) * dims

        def per_run(values: Sequence[float | bool], dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.tensor(values, dtype=dtype, device=device).view(shape)

        self.family, self.dims = family, tuple(range(1, dims + 1))
        self.laugh_weight = per_run(laugh_weights)
        self.kinds = {lc.kind for lc in learners}
        self.is_dqn = per_run([lc.kind == "dqn" for lc in learners], torch.bool)
        gammas = {lc.gamma for lc in learners}
        self.gamma: float | torch.Tensor = (
            next(iter(gammas)) if len(gammas) == 1 else per_run([lc.gamma for lc in learners])
        )
        self.td_kinds = {lc.td_loss for lc in learners}
        self.is_huber = per_run([lc.td_loss == "huber" for lc in learners], torch.bool)
        self.alpha = per_run([lc.cql_alpha if lc.kind == "cql" else 0.0 for lc in learners]).view(-1)
        self.one = torch.ones((), device=device)

    def __call__(
        self,
        q: torch.Tensor,
        q_next_online: torch.Tensor,
        q_next_target: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        mask: torch.Tensor,
    ) -> torch.Tensor:
        dims = self.dims
        if self.family == "supervised":
            w = torch.where(actions > 0, self.laugh_weight, self.one)  # every kind alike against none
            nll = -F.log_softmax(q, dim=-1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
            return (w * nll).sum(dims) / w.sum(dims)
        with torch.no_grad():
            nxt_max = q_next_target.max(dim=-1).values if "dqn" in self.kinds else None
            nxt_double = None
            if self.kinds - {"dqn"}:
                nxt_double = q_next_target.gather(-1, q_next_online.argmax(dim=-1, keepdim=True)).squeeze(-1)
            if nxt_max is None or nxt_double is None:
                nxt = nxt_max if nxt_double is None else nxt_double
            else:
                nxt = torch.where(self.is_dqn, nxt_max, nxt_double)
            assert nxt is not None
            y = rewards + self.gamma * nxt
        q_taken = q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        m = mask.float()
        count = m.sum(dims).clamp(min=1.0)
        huber = F.smooth_l1_loss(q_taken, y, reduction="none") if "huber" in self.td_kinds else None
        mse = (q_taken - y) ** 2 if "mse" in self.td_kinds else None
        if huber is None or mse is None:
            err = huber if mse is None else mse
        else:
            err = torch.where(self.is_huber, huber, mse)
        assert err is not None
        total = (err * m).sum(dims) / count
        if "cql" in self.kinds:
            conservative = ((torch.logsumexp(q, dim=-1) - q_taken) * m).sum(dims) / count
            total = total + self.alpha * conservative
        return total
