"""The Q-networks of docs/design.md: Linear, MLP 209-100-25-2, FC-LSTM and LSTM-2, the history and leaky nets.

Every network normalises its raw input with the fold's training-split statistics, held as buffers,
so a saved model takes raw states. Feed-forward networks map (..., 209) to (..., 2); recurrent ones
map (B, L, 209) and an optional state to (B, L, 2) and the new state (zero state when none).

The *history* network (``learn/_onestep.py`` fits it) is linear in the normalised states
:data:`HISTORY_LAGS` steps back: one step and 1, 2, 3, 4 s before, never the current state (a
dataset row's state already hears the step's own action). Its state, batch on axis 1 as an LSTM's,
is a shift register of the last :data:`HISTORY_DEPTH` normalised inputs (1, B, depth, inputs) and a
flag (1, B, 1) that a stream has begun; a stream's first input fills the register, so a lag
further back than the stream reaches reads its first state.

The *leaky* network (also fitted by ``learn/_onestep.py``) is a linear recurrent network: a bank of
leaky integrators, one per time constant of :data:`LEAKY_TIMES_S`, m_t = a m_{t-1} + (1 - a) z_t with
a = exp(-step / tau) (a diagonal linear recurrence, as in state-space and reservoir models), and a
linear read-out of the input one step back and of each integrator one step back. Its memory is its
own state over the whole dialog, not a window. Its state is a register (1, B, 1 + taus, inputs): the
input one step back, then the integrators; and the flag. A stream's first input fills the register.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from backchannel.errors import ParameterError, field_error_if

__all__ = [
    "HISTORY_DEPTH",
    "HISTORY_LAGS",
    "LEAKY_TIMES_S",
    "NETWORKS",
    "NetworkConfig",
    "QNetwork",
    "integrate",
    "leaky_decays",
    "make_network",
]

NETWORKS = ("linear", "mlp", "fc-lstm", "lstm2", "history", "leaky")
HISTORY_LAGS = (1, 41, 81, 121, 161)
"""the history network's inputs, in steps back: the step before and 1, 2, 3, 4 s (40 steps) before it"""
HISTORY_DEPTH = HISTORY_LAGS[-1]
LEAKY_TIMES_S = (0.5, 1.0, 2.0, 4.0)
"""the leaky network's time constants, in seconds"""
_CHUNK = 64
"""steps a leaky network integrates with one matrix product"""
State = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class NetworkConfig:
    """Which network, and its sizes (the paper's by default)."""

    kind: Literal["linear", "mlp", "fc-lstm", "lstm2", "history", "leaky"] = "mlp"
    """linear (209-2), mlp (209-100-25-2, ReLU), fc-lstm (LSTM 100 in place of the first FC layer),
    lstm2 (LSTM 25 in place of the second), history (linear in the states of :data:`HISTORY_LAGS`),
    leaky (linear in leaky integrators of the states, :data:`LEAKY_TIMES_S`)"""
    inputs: int = 209
    hidden1: int = 100
    hidden2: int = 25
    actions: int = 2

    def __post_init__(self) -> None:
        field_error_if(self.kind not in NETWORKS, self, "kind", f"must be one of {', '.join(NETWORKS)}")
        if min(self.inputs, self.hidden1, self.hidden2, self.actions) < 1:
            raise ParameterError("NetworkConfig sizes must be >= 1")

    @property
    def recurrent(self) -> bool:
        return self.kind in ("fc-lstm", "lstm2", "history", "leaky")

    @property
    def width(self) -> int:
        """The inputs of the first layer: for the read-outs of history and leaky, every state they read."""
        if self.kind == "history":
            return self.inputs * len(HISTORY_LAGS)
        if self.kind == "leaky":
            return self.inputs * (1 + len(LEAKY_TIMES_S))
        return self.inputs

    def state_shapes(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The shapes of a recurrent network's two state tensors per stream (the axis of batch left out)."""
        if self.kind == "history":
            return (1, HISTORY_DEPTH, self.inputs), (1, 1)
        if self.kind == "leaky":
            return (1, 1 + len(LEAKY_TIMES_S), self.inputs), (1, 1)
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
        elif c.kind in ("history", "leaky"):
            self.body = nn.Linear(c.width, c.actions)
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
        if c.kind == "leaky":  # a = exp(-step / tau) at 40 Hz; a fit on another step sets its own
            self.decay: torch.Tensor
            self.register_buffer("decay", leaky_decays(0.025))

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
        if self.config.kind == "leaky":
            return self._leaky(z, state)
        h, new = self.lstm(z if self.config.kind == "fc-lstm" else self.pre(z), state)
        out: torch.Tensor = self.head(h)
        return out, new

    def _history(self, z: torch.Tensor, state: State | None) -> tuple[torch.Tensor, State]:
        """The history network over normalised (B, L, inputs): every lag read from the register, then z."""
        register, begun = _register(z, state, HISTORY_DEPTH)
        seq = torch.cat([register, z], dim=1)  # (B, depth + L, inputs): position depth + p is z[:, p]
        lagged = torch.cat([seq[:, HISTORY_DEPTH - lag : -lag] for lag in HISTORY_LAGS], dim=2)
        q: torch.Tensor = self.body(lagged)
        return q, (seq[None, :, -HISTORY_DEPTH:], torch.ones_like(begun[None, :, :, 0]))

    def _leaky(self, z: torch.Tensor, state: State | None) -> tuple[torch.Tensor, State]:
        """The leaky network over normalised (B, L, inputs): the read-out sees the register, then it takes z."""
        register, begun = _register(z, state, 1 + len(LEAKY_TIMES_S))
        means = integrate(z, register[:, 1:], self.decay)  # (B, L, taus, inputs): through each step
        before = torch.cat([register[:, None, 1:], means[:, :-1]], dim=1)  # through the step before
        inputs = torch.cat([torch.cat([register[:, :1], z[:, :-1]], dim=1), before.flatten(2)], dim=2)
        q: torch.Tensor = self.body(inputs)
        new = torch.cat([z[:, -1:], means[:, -1]], dim=1)
        return q, (new[None], torch.ones_like(begun[None, :, :, 0]))


def _register(z: torch.Tensor, state: State | None, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The memory network's register (B, width, inputs) and whether it has begun (B, 1, 1), from ``state``;
    a register not yet begun holds the first input z[:, 0] in every slot."""
    if state is None:
        register, begun = z.new_zeros(z.shape[0], width, z.shape[2]), z.new_zeros(z.shape[0], 1, 1)
    else:
        register, begun = state[0][0], state[1][0][:, :, None]
    return torch.where(begun > 0, register, z[:, :1].expand_as(register)), begun


def leaky_decays(step_s: float) -> torch.Tensor:
    """a = exp(-step / tau) of each of :data:`LEAKY_TIMES_S`."""
    return torch.exp(-step_s / torch.tensor(LEAKY_TIMES_S, dtype=torch.float64)).float()


def integrate(z: torch.Tensor, start: torch.Tensor, decay: torch.Tensor) -> torch.Tensor:
    """(B, L, J, D): m_t = a_j m_{t-1} + (1 - a_j) z_t from m_{-1} = ``start`` (B, J, D), :data:`_CHUNK` steps
    per matrix product (a short sequence in one, so that a graph traced on one takes any length)."""
    if z.shape[1] <= _CHUNK:
        return _integrate_block(z, start, decay)
    out, m = [], start
    for first in range(0, z.shape[1], _CHUNK):
        out.append(_integrate_block(z[:, first : first + _CHUNK], m, decay))
        m = out[-1][:, -1]
    return torch.cat(out, dim=1)


def _integrate_block(x: torch.Tensor, start: torch.Tensor, decay: torch.Tensor) -> torch.Tensor:
    """One block of :func:`integrate`: y_p = sum_q<=p (1 - a) a^(p-q) x_q + a^(p+1) start."""
    i = torch.arange(x.shape[1], device=x.device)
    gap = i[:, None] - i[None, :]
    a = decay[:, None, None]
    weights = (1 - a) * a ** gap.clamp(min=0) * (gap >= 0)  # (J, C, C)
    carry = decay[None, :] ** (i[:, None] + 1)  # (C, J)
    return torch.einsum("jpq,bqd->bpjd", weights, x) + carry[None, :, :, None] * start[:, None]


def make_network(config: NetworkConfig | str) -> QNetwork:
    """A fresh network (``config`` may be just the kind's name)."""
    return QNetwork(NetworkConfig(kind=config) if isinstance(config, str) else config)  # type: ignore[arg-type]
