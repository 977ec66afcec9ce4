"""NetworkStep (NumPy, one step at a time) computes what the PyTorch network computes over whole sequences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from backchannel import ParameterError
from backchannel.learn import NetworkConfig, QNetwork
from backchannel.learn._step import NetworkStep


@pytest.mark.parametrize("kind", ["linear", "mlp", "fc-lstm", "lstm2"])
def test_stepping_equals_the_networks_forward_over_the_sequence(kind: str) -> None:
    torch.manual_seed(0)
    net = QNetwork(NetworkConfig(kind=kind)).eval()
    rng = np.random.default_rng(1)
    mean, std = rng.normal(size=209).astype(np.float32), rng.uniform(0.5, 3, 209).astype(np.float32)
    net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    x = (mean + std * rng.normal(size=(5, 400, 209)) * 2).astype(np.float32)  # long enough for the state to matter
    with torch.no_grad():
        if net.recurrent:
            whole = net(torch.from_numpy(x))[0].numpy()
        else:
            whole = net(torch.from_numpy(x.reshape(-1, 209)))[0].numpy().reshape(5, 400, -1)
    stepper = NetworkStep(net)
    stepper.reset(5)
    stepped = np.stack([stepper.step(x[:, t]) for t in range(400)], axis=1)
    assert stepped.dtype == np.float32 and stepped.shape == whole.shape
    scale = np.abs(whole).max()
    assert np.abs(stepped - whole).max() <= 1e-5 * max(1.0, scale), np.abs(stepped - whole).max()
    stepper.reset(5)  # a reset starts the streams afresh
    assert np.allclose(stepper.step(x[:, 0]), whole[:, 0], atol=1e-5 * max(1.0, scale))


def test_a_recurrent_step_with_other_rows_than_its_streams_is_refused() -> None:
    stepper = NetworkStep(QNetwork(NetworkConfig(kind="fc-lstm")))
    stepper.reset(3)
    with pytest.raises(ParameterError, match="holds 3 streams"):
        stepper.step(np.zeros((4, 209), np.float32))
