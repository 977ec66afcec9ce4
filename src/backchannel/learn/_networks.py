"""The Q-networks of docs/design.md: Linear, MLP 209-100-25-2, FC-LSTM and LSTM-2.

Every network normalises its raw input with the fold's training-split statistics, held as buffers,
so a saved model takes raw states. Feed-forward networks map (..., 209) to (..., 2); recurrent ones
map (B, L, 209) and an optional state to (B, L, 2) and the new state (zero state when none).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from backchannel.errors import ParameterError

__all__ = ["NETWORKS", "NetworkConfig", "QNetwork", "make_network"]

NETWORKS = ("linear", "mlp", "fc-lstm", "lstm2")
State = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class NetworkConfig:
    """Which network, and its sizes (the paper's by default)."""

    kind: Literal["linear", "mlp", "fc-lstm", "lstm2"] = "mlp"
    """linear (209-2), mlp (209-100-25-2, ReLU), fc-lstm (LSTM 100 in place of the first FC layer),
    lstm2 (LSTM 25 in place of the second)"""
    inputs: int = 209
    hidden1: int = 100
    hidden2: int = 25
    actions: int = 2

    def __post_init__(self) -> None:
        if self.kind not in NETWORKS:
            raise ParameterError(f"NetworkConfig.kind={self.kind!r} must be one of {', '.join(NETWORKS)}")
        if min(self.inputs, self.hidden1, self.hidden2, self.actions) < 1:
            raise ParameterError("NetworkConfig sizes must be >= 1")

    @property
    def recurrent(self) -> bool:
        return self.kind in ("fc-lstm", "lstm2")


class QNetwork(nn.Module):
    """A Q-network with its input normalisation inside."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        self.config = config
        self.mean: torch.Tensor
        self.std: torch.Tensor
        self.register_buffer("mean", torch.zeros(config.inputs))
        self.register_buffer("std", torch.ones(config.inputs))
        self.body: nn.Module
        self.head: nn.Module
        self.pre: nn.Module
        c = config
        if c.kind == "linear":
            self.body = nn.Linear(c.inputs, c.actions)
        elif c.kind == "mlp":
            self.body = nn.Sequential(
                nn.Linear(c.inputs, c.hidden1),
                nn.ReLU(),
                nn.Linear(c.hidden1, c.hidden2),
                nn.ReLU(),
                nn.Linear(c.hidden2, c.actions),
            )
        elif c.kind == "fc-lstm":
            self.lstm = nn.LSTM(c.inputs, c.hidden1, batch_first=True)
            self.head = nn.Sequential(nn.Linear(c.hidden1, c.hidden2), nn.ReLU(), nn.Linear(c.hidden2, c.actions))
        else:  # lstm2
            self.pre = nn.Sequential(nn.Linear(c.inputs, c.hidden1), nn.ReLU())
            self.lstm = nn.LSTM(c.hidden1, c.hidden2, batch_first=True)
            self.head = nn.Linear(c.hidden2, c.actions)

    @property
    def recurrent(self) -> bool:
        return self.config.recurrent

    def set_normalization(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Use these training-split statistics (raw states in, normalised inside)."""
        with torch.no_grad():
            self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
            self.std.copy_(torch.clamp(torch.as_tensor(std, dtype=torch.float32), min=1e-6))

    def forward(self, x: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State | None]:
        """Q-values (..., actions) of raw states x; recurrent nets take (B, L, inputs) and a state."""
        z = (x - self.mean) / self.std
        if not self.recurrent:
            q: torch.Tensor = self.body(z)
            return q, None
        if z.dim() != 3:
            raise ParameterError(
                f"a recurrent network takes (batch, length, {self.config.inputs}), found {tuple(x.shape)}"
            )
        h, new = self.lstm(z if self.config.kind == "fc-lstm" else self.pre(z), state)
        out: torch.Tensor = self.head(h)
        return out, new


def make_network(config: NetworkConfig | str) -> QNetwork:
    """A fresh network (``config`` may be just the kind's name)."""
    return QNetwork(NetworkConfig(kind=config) if isinstance(config, str) else config)  # type: ignore[arg-type]
