"""Export a trained network to ONNX: one graph, state in / state out, normalisation inside, the spec inside.

Recurrent graphs take ``x`` (batch, time, 209) raw states and ``h0``, ``c0`` (1, batch, ...: an LSTM's
(1, batch, hidden), the history network's register (1, batch, depth, 209) and flag (1, batch, 1)) and
give ``q`` (batch, time, A) and ``h1``, ``c1``; feed-forward graphs take ``x`` and give ``q``. A is the
network's actions: 2 (none, laugh) or K + 1 (none and K backchannel kinds). Batch and time are
dynamic, so a server can step every session as one batch of time 1. The metadata entry
``backchannel.agent`` holds the feature config and its hash, the step, the action model and the
action names, the network config, the state names and the source run: the ONNX file is all a
run-time needs.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backchannel._io import atomic_path
from backchannel.agent._model import METADATA_KEY, TorchBackend, load_agent_model
from backchannel.errors import CheckpointError, ParameterError

__all__ = ["export_onnx"]

OPSET = 17


class _Graph(torch.nn.Module):
    def __init__(self, net: torch.nn.Module, recurrent: bool) -> None:
        super().__init__()
        self.net, self.recurrent = net, recurrent

    def forward(self, x: torch.Tensor, h0: torch.Tensor | None = None, c0: torch.Tensor | None = None) -> Any:
        if not self.recurrent:
            q, _ = self.net(x)
            return q
        q, (h1, c1) = self.net(x, (h0, c0))
        return q, h1, c1


def export_onnx(run: str | os.PathLike[str], out: str | os.PathLike[str], *, check_steps: int = 2000) -> dict[str, Any]:
    """Write RUN's network as ONNX at ``out`` and check it against PyTorch over a stream carrying state.

    The check feeds ``check_steps`` random raw states one step at a time to both (ONNX Runtime, when
    installed) and returns the largest absolute difference of Q over every action; over 1e-5 is an
    error, and so is a graph whose ``q`` has not one column per action.
    """
    target = Path(out)
    if target.suffix != ".onnx":
        raise ParameterError(f"{target}: the ONNX file's name must end in .onnx")
    model = load_agent_model(run, backend="torch")
    backend = model.backend
    assert isinstance(backend, TorchBackend)
    net = backend.net
    recurrent = backend.recurrent
    graph = _Graph(net, recurrent).eval()
    x = torch.zeros(1, 2, net.config.inputs)
    if recurrent:
        args: tuple[torch.Tensor, ...] = (x, *backend.zero_state(1))
        names_in, names_out = ["x", "h0", "c0"], ["q", "h1", "c1"]
        axes = {
            "x": {0: "batch", 1: "time"},
            "q": {0: "batch", 1: "time"},
            **{k: {1: "batch"} for k in ("h0", "c0", "h1", "c1")},
        }
    else:
        args, names_in, names_out = (x,), ["x"], ["q"]
        axes = {"x": {0: "batch", 1: "time"}, "q": {0: "batch", 1: "time"}}
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target) as tmp_path:
        tmp = str(tmp_path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and LSTM notices
            torch.onnx.export(
                graph,
                args,
                tmp,
                input_names=names_in,
                output_names=names_out,
                dynamic_axes=axes,
                opset_version=OPSET,
                dynamo=False,
            )
        import onnx

        proto = onnx.load(tmp)
        spec = {k: v for k, v in model.spec.items() if k != "kind_model"}  # an older spec: its one action model
        spec.update({"action_model": model.actions.to_dict(), "actions": list(model.action_names)})
        spec.update({"inputs": names_in, "outputs": names_out, "source": str(run), "opset": OPSET})
        entry = proto.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, json.dumps(spec, sort_keys=True)
        onnx.checker.check_model(proto)
        onnx.save(proto, tmp)
        difference = _check(tmp, net, check_steps)
        if difference > 1e-5:
            raise CheckpointError(f"{target}: the exported graph differs from PyTorch by {difference:.2e} (> 1e-5)")
    return {
        "path": str(target),
        "recurrent": recurrent,
        "actions": list(model.action_names),
        "checked_steps": check_steps,
        "max_abs_difference": difference,
    }


def _check(path: str, net: torch.nn.Module, steps: int) -> float:
    """max |Q_onnx - Q_torch| over ``steps`` random states fed one at a time to two streams, state carried."""
    from backchannel.agent._model import OnnxBackend

    rng = np.random.default_rng(0)
    mean, std = net.mean.numpy(), net.std.numpy()  # type: ignore[operator]
    states = (mean + std * rng.standard_normal((steps, 2, len(mean)))).astype(np.float32)
    torch_side, onnx_side = TorchBackend(net), OnnxBackend(path)  # type: ignore[arg-type]
    torch_side.reset(2)
    onnx_side.reset(2)
    if onnx_side.actions != torch_side.actions:
        raise CheckpointError(f"{path}: q has {onnx_side.actions} columns, the network {torch_side.actions}")
    worst = 0.0
    for t in range(steps):
        a, b = torch_side.step(states[t]), onnx_side.step(states[t])
        if a.shape != b.shape:
            raise CheckpointError(f"{path}: ONNX gives Q of shape {b.shape}, PyTorch {a.shape}")
        worst = max(worst, float(np.abs(a - b).max()))
    return worst
