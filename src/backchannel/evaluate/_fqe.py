r"""Fitted-Q evaluation (FQE): the Q-function of a fixed target policy, learned from the batch.

.. math::

    Q_{k+1} \leftarrow \arg\min_Q \; \mathbb{E}_{(s,a,r,s')}\Big[\big(Q(s, a) - r
        - \gamma \textstyle\sum_{a'} \pi(a' | s')\, \bar Q_k(s', a')\big)^2\Big]

with the MLP of the paper, shuffled tuples, Adam and a target network synced every
``target_update`` updates (Le, Voloshin and Yue, "Batch policy learning under constraints", ICML
2019). The doubly robust estimators use it as their model q̂(s, a); their unbiasedness does not
depend on it, only their variance, so FQE here is a variance-reduction device, trained on the
evaluation trajectories themselves (the tuples the estimate is about), with π(laugh | s') given per
row (recurrent target policies included: their probabilities are computed beforehand).

The output bias starts at mean(r) / (1 - γ), the value of a constant reward, so the
bootstrap does not have to climb from 0 over hundreds of target syncs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError
from backchannel.learn import NetworkConfig, QNetwork

__all__ = ["FQEConfig", "fit_fqe"]


@dataclass(frozen=True)
class FQEConfig:
    """How long and how FQE learns."""

    updates: int = 3000
    """gradient updates"""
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


def fit_fqe(
    dataset: Dataset,
    trajectories: Sequence[Trajectory],
    target_laugh: np.ndarray,
    config: FQEConfig | None = None,
    *,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """q̂(s, a) (N, 2) of the target policy at every row of ``trajectories`` (concatenated in order).

    ``target_laugh`` (N,) is π(laugh | s) at those rows. A trajectory's last row is a truncation: it
    never starts a tuple.
    """
    c = config or FQEConfig()
    lengths = np.array([t.length for t in trajectories])
    n = int(lengths.sum())
    if target_laugh.shape != (n,):
        raise ParameterError(f"target_laugh has shape {target_laugh.shape}, expected ({n},) for these trajectories")
    torch.manual_seed(c.seed)
    rng = np.random.default_rng(c.seed)
    local_offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    starts = np.concatenate([np.arange(o, o + ln - 1) for o, ln in zip(local_offsets, lengths, strict=True)])
    global_of = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in trajectories])
    states = np.asarray(dataset.states[global_of], np.float32)
    x = torch.from_numpy(states)
    actions = torch.from_numpy(np.asarray(dataset.actions[global_of], np.int64))
    rewards = torch.from_numpy(np.asarray(dataset.rewards[global_of], np.float32))
    pi = torch.from_numpy(np.stack([1 - target_laugh, target_laugh], axis=1).astype(np.float32))

    net = QNetwork(NetworkConfig(kind="mlp", inputs=states.shape[1]))
    mean = states.mean(axis=0)
    std = states.std(axis=0)
    net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    last = net.body[-1] if isinstance(net.body, torch.nn.Sequential) else None
    if isinstance(last, torch.nn.Linear):
        with torch.no_grad():
            last.bias.fill_(float(rewards.mean()) / (1 - c.gamma))
    target = QNetwork(net.config)
    target.load_state_dict(net.state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=c.lr)
    for update in range(c.updates):
        rows = torch.from_numpy(starts[rng.integers(len(starts), size=c.batch)])
        with torch.no_grad():
            nxt = (target(x[rows + 1])[0] * pi[rows + 1]).sum(dim=1)
            y = rewards[rows] + c.gamma * nxt
        q = net(x[rows])[0].gather(1, actions[rows, None])[:, 0]
        loss = F.mse_loss(q, y)
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        if (update + 1) % c.target_update == 0:
            target.load_state_dict(net.state_dict())
        if progress is not None:
            progress(1)
    with torch.no_grad():
        return np.concatenate([net(x[i : i + 65536])[0].numpy() for i in range(0, n, 65536)]).astype(np.float64)
