"""The Q-networks of docs/design.md: Linear, MLP 209-100-25-2, FC-LSTM and LSTM-2, and the history net.

Every network normalises its raw input with the fold's training-split statistics, held as buffers,
so a saved model takes raw states. Feed-forward networks map (..., 209) to (..., 2); recurrent ones
map (B, L, 209) and an optional state to (B, L, 2) and the new state (zero state when none).

The *history* network (``learn/_onestep.py`` fits it) is linear in the normalised states
:data:`HISTORY_LAGS` steps back: one step and 1, 2, 3, 4 s before, never the current state (a
dataset row's state already hears the step's own action). Its state, batch on axis 1 as an LSTM's,
is a shift register of the last :data:`HISTORY_DEPTH` normalised inputs (1, B, depth, inputs) and a
flag (1, B, 1) that a stream has begun; a stream's first input fills the register, so a lag
further back than the stream reaches reads its first state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from backchannel.errors import ParameterError

__all__ = ["HISTORY_DEPTH", "HISTORY_LAGS", "NETWORKS", "NetworkConfig", "QNetwork", "make_network"]

NETWORKS = ("linear", "mlp", "fc-lstm", "lstm2", "history")
HISTORY_LAGS = (1, 41, 81, 121, 161)
"""the history network's inputs, in steps back: the step before and 1, 2, 3, 4 s (40 steps) before it"""
HISTORY_DEPTH = HISTORY_LAGS[-1]
State = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class NetworkConfig:
    """Which network, and its sizes (the paper's by default)."""

    kind: Literal["linear", "mlp", "fc-lstm", "lstm2", "history"] = "mlp"
    """linear (209-2), mlp (209-100-25-2, ReLU), fc-lstm (LSTM 100 in place of the first FC layer),
    lstm2 (LSTM 25 in place of the second), history (linear in the states of :data:`HISTORY_LAGS`)"""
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
        return self.kind in ("fc-lstm", "lstm2", "history")

    def state_shapes(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The shapes of a recurrent network's two state tensors per stream (the axis of batch left out)."""
        if self.kind == "history":
            return (1, HISTORY_DEPTH, self.inputs), (1, 1)
        hidden = self.hidden1 if self.kind == "fc-lstm" else self.hidden2
        return (1, hidden), (1, hidden)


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
        elif c.kind == "history":
            self.body = nn.Linear(len(HISTORY_LAGS) * c.inputs, c.actions)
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
        if self.config.kind == "history":
            return self._history(z, state)
        h, new = self.lstm(z if self.config.kind == "fc-lstm" else self.pre(z), state)
        out: torch.Tensor = self.head(h)
        return out, new

    def _history(self, z: torch.Tensor, state: State | None) -> tuple[torch.Tensor, State]:
        """The history network over normalised (B, L, inputs): every lag read from the register, then z."""
        if state is None:
            register = z.new_zeros(z.shape[0], HISTORY_DEPTH, z.shape[2])
            begun = z.new_zeros(z.shape[0], 1, 1)
        else:
            register, begun = state[0][0], state[1][0][:, :, None]
        register = torch.where(begun > 0, register, z[:, :1].expand_as(register))
        seq = torch.cat([register, z], dim=1)  # (B, depth + L, inputs): position depth + p is z[:, p]
        lagged = torch.cat([seq[:, HISTORY_DEPTH - lag : -lag] for lag in HISTORY_LAGS], dim=2)
        q: torch.Tensor = self.body(lagged)
        return q, (seq[None, :, -HISTORY_DEPTH:], torch.ones_like(begun[None, :, :, 0]))


def make_network(config: NetworkConfig | str) -> QNetwork:
    """A fresh network (``config`` may be just the kind's name)."""
    return QNetwork(NetworkConfig(kind=config) if isinstance(config, str) else config)  # type: ignore[arg-type]
