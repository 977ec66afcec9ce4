"""A Q-network stepped one 25 ms step at a time in NumPy, its recurrent state carried per row.

The simulator's truth steps every evaluated policy's network once per step over a few to a few
hundred rows, for thousands of steps. For inputs that small, a PyTorch module's call costs far more
than its arithmetic (an ``nn.LSTM`` step of 8 rows: about 250 µs, the same step here: about 60 µs),
so :class:`NetworkStep` runs the network's own weights as NumPy float32 matrix products instead. It
computes the function :class:`~backchannel.learn.QNetwork` computes (the normalisation inside, the
layers, PyTorch's LSTM gate order i, f, g, o; the history network's shift register, the leaky
network's integrators), equal to it to float32 rounding (a test steps it against the network's forward
over whole sequences).
"""

from __future__ import annotations

import numpy as np

from backchannel.errors import ParameterError
from backchannel.learn._networks import HISTORY_DEPTH, HISTORY_LAGS, QNetwork

__all__ = ["NetworkStep"]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """The logistic function without overflow (exp(-x) overflows float32 below about -88)."""
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * x)), np.float32)


class NetworkStep:
    """``step(states (N, inputs)) -> Q (N, actions)``, one step of N streams; :meth:`reset` zeroes their memory."""

    def __init__(self, net: QNetwork) -> None:
        weights = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in net.state_dict().items()}
        self.kind = net.config.kind
        self.mean, self.std = weights["mean"], weights["std"]
        self.hidden = net.config.hidden1 if self.kind == "fc-lstm" else net.config.hidden2

        def dense(prefix: str) -> tuple[np.ndarray, np.ndarray]:
            return np.ascontiguousarray(weights[f"{prefix}.weight"].T), weights[f"{prefix}.bias"]

        self.decay = weights.get("decay", np.zeros(0, np.float32))[None, :, None]
        if self.kind in ("linear", "history", "leaky"):
            self.layers = [dense("body")]
        elif self.kind == "mlp":
            self.layers = [dense("body.0"), dense("body.2"), dense("body.4")]
        else:
            self.pre = [dense("pre.0")] if self.kind == "lstm2" else []
            self.w_ih = np.ascontiguousarray(weights["lstm.weight_ih_l0"].T)
            self.w_hh = np.ascontiguousarray(weights["lstm.weight_hh_l0"].T)
            self.b = weights["lstm.bias_ih_l0"] + weights["lstm.bias_hh_l0"]
            self.layers = [dense("head.0"), dense("head.2")] if self.kind == "fc-lstm" else [dense("head")]
        self.width = len(self.mean)
        self.reset(0)

    @property
    def recurrent(self) -> bool:
        return self.kind in ("fc-lstm", "lstm2", "history", "leaky")

    def reset(self, n: int) -> None:
        """N streams from a zero state (the history network: an empty register, a ring of its depth)."""
        if self.kind == "history":
            self.h = np.zeros((n, HISTORY_DEPTH, self.width), np.float32)
            self.at = 0  # the ring's slot of the input one step back
            self.begun = False
            return
        if self.kind == "leaky":
            self.h = np.zeros((n, 1 + self.decay.shape[1], self.width), np.float32)
            self.begun = False
            return
        self.h = np.zeros((n, self.hidden), np.float32)
        self.c = np.zeros((n, self.hidden), np.float32)

    def _history(self, z: np.ndarray) -> np.ndarray:
        """The history network's inputs of this step (N, lags * inputs); the ring then takes ``z``."""
        if not self.begun:
            self.h[:] = z[:, None]
            self.begun = True
        slots = [(self.at - lag + 1) % HISTORY_DEPTH for lag in HISTORY_LAGS]
        lagged = self.h[:, slots].reshape(len(z), -1)
        self.at = (self.at + 1) % HISTORY_DEPTH
        self.h[:, self.at] = z
        return lagged

    def _leaky(self, z: np.ndarray) -> np.ndarray:
        """The leaky network's inputs of this step (N, (1 + taus) * inputs); the register then takes ``z``."""
        if not self.begun:
            self.h[:] = z[:, None]
            self.begun = True
        inputs = self.h.reshape(len(z), -1).copy()
        self.h[:, 0] = z
        self.h[:, 1:] = self.decay * self.h[:, 1:] + (1 - self.decay) * z[:, None]
        return inputs

    def step(self, states: np.ndarray) -> np.ndarray:
        """Q-values (N, actions) of one step's raw states (N, inputs); a recurrent network's memory advances."""
        x = (np.asarray(states, np.float32) - self.mean) / self.std
        if self.recurrent and len(self.h) != len(x):
            raise ParameterError(f"NetworkStep holds {len(self.h)} streams, stepped with {len(x)} rows")
        if self.kind == "history":
            x = self._history(x)
        elif self.kind == "leaky":
            x = self._leaky(x)
        elif self.recurrent:
            for w, b in self.pre:
                x = np.maximum(x @ w + b, 0.0)
            gates = x @ self.w_ih + self.h @ self.w_hh + self.b
            i, f, g, o = np.split(gates, 4, axis=1)
            self.c = _sigmoid(f) * self.c + _sigmoid(i) * np.tanh(g)
            self.h = _sigmoid(o) * np.tanh(self.c)
            x = self.h
        for k, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if k < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        return np.asarray(x, np.float32)
