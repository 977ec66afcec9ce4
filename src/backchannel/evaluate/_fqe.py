r"""Fitted-Q evaluation (FQE): the Q-function of a fixed target policy, learned from the batch.

.. math::

    Q_{k+1} \leftarrow \arg\min_Q \; \mathbb{E}_{(s,a,r,s')}\Big[\big(Q(s, a) - r
        - \gamma \textstyle\sum_{a'} \pi(a' | s')\, \bar Q_k(s', a')\big)^2\Big]

with the MLP of the paper, shuffled tuples, Adam and a target network synced every
``target_update`` updates (Le, Voloshin and Yue, "Batch policy learning under constraints", ICML
2019). The doubly robust estimators use it as their model q̂(s, a); their unbiasedness does not
depend on it, only their variance, so FQE here is a variance-reduction device, trained on the
evaluation trajectories themselves (the tuples the estimate is about), with π(a | s') of every action
given per row (recurrent target policies included: their probabilities are computed beforehand), for
any action set: a laugh or not, or K kinds of backchannel.

The output bias starts at mean(r) / (1 - γ), the value of a constant reward, so the
bootstrap does not have to climb from 0 over hundreds of target syncs.

:func:`fit_fqe_many` fits the Q-functions of several target policies on the same trajectories as
one stacked model (:class:`~backchannel.learn.StackedQNetwork`): every fit starts from the same
seed, so they share the initial weights and the sampled rows, and only their targets differ (one
evaluation scores every run's greedy policy; issue 15). One policy is a stack of one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError
from backchannel.learn import NetworkConfig, QNetwork, StackedQNetwork

__all__ = ["FQEConfig", "fit_fqe_many"]


@dataclass(frozen=True)
class FQEConfig:
    """How long and how FQE learns."""

    updates: int = 3000
    """gradient updates (``evaluate --fqe-updates 0``: no FQE, and no doubly robust estimator)"""
    batch: int = 512
    lr: float = 1e-3
    target_update: int = 200
    """updates between target syncs"""
    gamma: float = 0.99
    seed: int = 0

    def __post_init__(self) -> None:
        if min(self.updates, self.batch, self.target_update) < 1:
            raise ParameterError("FQEConfig.updates, batch and target_update must be >= 1")
        if not 0 <= self.gamma < 1 or self.lr <= 0:
            raise ParameterError("FQEConfig.gamma must be in [0, 1) and lr > 0")


def _rows(
    dataset: Dataset, trajectories: Sequence[Trajectory]
) -> tuple[np.ndarray, np.ndarray, torch.Tensor, torch.Tensor]:
    """The rows a fit draws from (every row but a trajectory's last, local indices), and the
    trajectories' states, actions and rewards, concatenated in order."""
    lengths = np.array([t.length for t in trajectories])
    local_offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    starts = np.concatenate([np.arange(o, o + ln - 1) for o, ln in zip(local_offsets, lengths, strict=True)])
    global_of = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in trajectories])
    states = np.asarray(dataset.states[global_of], np.float32)
    actions = torch.from_numpy(np.asarray(dataset.actions[global_of], np.int64))
    rewards = torch.from_numpy(np.asarray(dataset.rewards[global_of], np.float32))
    return starts, states, actions, rewards


def _start(states: np.ndarray, rewards: torch.Tensor, gamma: float, actions: int) -> QNetwork:
    """The fit's first network (torch's seed set before): the MLP, normalised by these states, its
    output bias at the value of a constant reward."""
    net = QNetwork(NetworkConfig(kind="mlp", inputs=states.shape[1], actions=actions))
    net.set_normalization(torch.from_numpy(states.mean(axis=0)), torch.from_numpy(states.std(axis=0)))
    last = net.body[-1] if isinstance(net.body, torch.nn.Sequential) else None
    if isinstance(last, torch.nn.Linear):
        with torch.no_grad():
            last.bias.fill_(float(rewards.mean()) / (1 - gamma))
    return net


def fit_fqe_many(
    dataset: Dataset,
    trajectories: Sequence[Trajectory],
    target_probs: np.ndarray,
    config: FQEConfig | None = None,
    *,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """q̂(s, a) (P, N, A) of P target policies, ``target_probs`` (P, N, A) = π_p(a | s), fitted together.

    Each fit is that of its policy alone (same seed, rows and initial weights), stacked: one batched
    update for all P per step; for one laugh policy ``target_probs`` is ``np.stack([1 - p, p], axis=1)[None]``.
    A trajectory's last row is a truncation: it never starts a tuple. The probabilities are used in float32.
    """
    c = config or FQEConfig()
    n = sum(t.length for t in trajectories)
    target_probs = np.asarray(target_probs)
    if target_probs.ndim != 3 or target_probs.shape[1] != n or target_probs.shape[2] < 1:
        raise ParameterError(
            f"target_probs has shape {target_probs.shape}, expected (policies, {n}, A) for these trajectories"
        )
    p, a = len(target_probs), target_probs.shape[2]
    if not np.all((target_probs >= 0) & (target_probs <= 1)):
        raise ParameterError("target_probs must be probabilities in [0, 1]")
    starts, states, actions, rewards = _rows(dataset, trajectories)
    if len(actions) and int(actions.max()) >= a:
        raise ParameterError(f"the trajectories log action {int(actions.max())}; target_probs has {a} actions")
    if p == 0:
        return np.zeros((0, n, a))
    torch.manual_seed(c.seed)
    rng = np.random.default_rng(c.seed)
    pi = torch.from_numpy(np.asarray(target_probs, np.float32))  # (P, N, A)

    net = _start(states, rewards, c.gamma, a)  # every fit's initial weights: the seed's
    # every row normalised once, as each QNetwork would normalise it (the fits share the statistics)
    z_all = (torch.from_numpy(states) - net.mean) / net.std
    online = StackedQNetwork([net] * p, requires_grad=True)
    target = StackedQNetwork([net] * p, requires_grad=False)
    opt = torch.optim.Adam(online.flats, lr=c.lr)
    for update in range(c.updates):
        rows = torch.from_numpy(starts[rng.integers(len(starts), size=c.batch)])
        with torch.no_grad():
            nxt = (_shared_forward(target, z_all[rows + 1]) * pi[:, rows + 1]).sum(dim=2)
            y = rewards[rows] + c.gamma * nxt  # (P, B)
        q = _shared_forward(online, z_all[rows])
        q = q.gather(2, actions[rows].view(1, -1, 1).expand(p, -1, 1))[..., 0]
        # the sum of the fits' own mean squared errors: each fit's gradient is its own loss's
        loss = F.mse_loss(q, y, reduction="none").mean(dim=1).sum()
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        if (update + 1) % c.target_update == 0:
            target.copy_from(online, range(p))
        if progress is not None:
            progress(1)
    with torch.no_grad():
        weights = online.weights()
        out = [_shared_forward(online, z_all[i : i + 65536], weights) for i in range(0, n, 65536)]
        return torch.cat(out, dim=1).numpy().astype(np.float64)


def _shared_forward(
    stack: StackedQNetwork, z: torch.Tensor, weights: dict[str, torch.Tensor] | None = None
) -> torch.Tensor:
    """The stacked MLP's Q-values (P, B, A) of states z (B, inputs) that every fit shares: the first
    layer is one matrix product for all P (wider and faster than P small ones)."""
    w = stack.weights() if weights is None else weights
    p, hidden, inputs = w["body.0.weight"].shape
    h = F.linear(z, w["body.0.weight"].reshape(p * hidden, inputs), w["body.0.bias"].reshape(-1))
    h = h.relu_().view(len(z), p, hidden).transpose(0, 1)
    h = torch.baddbmm(w["body.2.bias"].unsqueeze(1), h, w["body.2.weight"].transpose(1, 2)).relu_()
    return torch.baddbmm(w["body.4.bias"].unsqueeze(1), h, w["body.4.weight"].transpose(1, 2))
