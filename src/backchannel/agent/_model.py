"""The policy a live agent runs: a network stepping statefully over N streams, from a model folder or ONNX.

A model folder written by ``train`` carries what the agent needs besides the weights in its
``model.json`` (``agent``: the feature config and its hash, the step, the action model fitted on the
training split and the action names; ``learn._train.agent_spec``), so the agent never needs the
dataset on disk. Models trained before that section existed fall back to the dataset named in
``model.json``, with a clear error when it is gone; older specs (a laugh-only action model, or a
``kind_model`` beside a laugh placeholder) read as the one action model. An ONNX file written by
``backchannel export`` carries the same in its metadata (``backchannel.agent``).

Two backends step N rows at once, keeping each row's recurrent state: :class:`TorchBackend` and
:class:`OnnxBackend` (ONNX Runtime, the run-time default where installed). A network has one output
per action: none and each of the K kinds of its action model (K + 1; laughs alone: 2).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from backchannel.actions import ActionModel
from backchannel.config import FeatureConfig, config_from_dict, config_hash
from backchannel.errors import CheckpointError, ParameterError
from backchannel.learn import QNetwork, load_network

__all__ = ["METADATA_KEY", "AgentModel", "Backend", "OnnxBackend", "TorchBackend", "load_agent_model"]

METADATA_KEY = "backchannel.agent"
"""the ONNX metadata entry holding the agent spec (JSON)"""


class Backend(Protocol):
    """Q-values of N rows, one step at a time, each row's recurrent state carried."""

    recurrent: bool
    actions: int
    """the network's outputs: 2 (none, laugh) or K + 1 (none and K kinds)"""

    def reset(self, n: int) -> None:
        """N rows, each from a zero state."""

    def step(self, states: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Q (k, actions) of raw states (k, 209) for ``rows`` (default: all N); advances their state."""

    def ensure(self, n: int) -> None:
        """At least N rows, the existing rows' states kept (new rows from a zero state)."""

    def clear(self, row: int) -> None:
        """Row ``row`` starts again from a zero state (a new stream in it)."""


class TorchBackend:
    """The PyTorch network stepping N rows; rows not stepped keep their state."""

    def __init__(self, net: QNetwork) -> None:
        self.net = net.eval()
        self.recurrent = net.recurrent
        self.actions = net.config.actions
        self.shapes = net.config.state_shapes()  # per stream; the streams on axis 1
        self.reset(1)

    def zero_state(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The zero state of n streams."""
        (h, *hs), (c, *cs) = self.shapes
        return torch.zeros(h, n, *hs), torch.zeros(c, n, *cs)

    def reset(self, n: int) -> None:
        self.h, self.c = self.zero_state(n)

    def ensure(self, n: int) -> None:
        if n > self.h.shape[1]:
            h, c = self.zero_state(n - self.h.shape[1])
            self.h, self.c = torch.cat([self.h, h], 1), torch.cat([self.c, c], 1)

    def clear(self, row: int) -> None:
        self.h[:, row] = 0
        self.c[:, row] = 0

    @torch.no_grad()
    def step(self, states: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(states, np.float32))
        if not self.recurrent:
            q, _ = self.net(x)
            return np.asarray(q.numpy(), np.float64)
        if rows is None:  # every row, in order (one agent): the state goes in and comes back whole
            q, state = self.net(x[:, None], (self.h, self.c))
            assert state is not None
            self.h, self.c = state
            return np.asarray(q[:, 0].numpy(), np.float64)
        index = torch.from_numpy(np.asarray(rows, np.int64))
        q, state = self.net(x[:, None], (self.h[:, index], self.c[:, index]))
        assert state is not None
        self.h[:, index], self.c[:, index] = state
        return np.asarray(q[:, 0].numpy(), np.float64)


class OnnxBackend:
    """An exported graph (state in, state out) run by ONNX Runtime, N rows at a time."""

    def __init__(self, path: str | os.PathLike[str], session: Any | None = None) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self.session = session or onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        names = [i.name for i in self.session.get_inputs()]
        self.recurrent = "h0" in names
        outputs = {o.name: o.shape for o in self.session.get_outputs()}
        width = outputs.get("q", [None])[-1]
        self.actions = int(width) if isinstance(width, int) else 2  # a static last axis in every exported graph
        if self.recurrent:  # per stream (the streams on axis 1): h0's and c0's static axes
            inputs = self.session.get_inputs()
            self.shapes = [[int(d) for d in inputs[names.index(k)].shape[2:]] for k in ("h0", "c0")]
        self.reset(1)

    def zero_state(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((1, n, *self.shapes[0]), np.float32), np.zeros((1, n, *self.shapes[1]), np.float32)

    def reset(self, n: int) -> None:
        self.rows = n
        if self.recurrent:
            self.h, self.c = self.zero_state(n)

    def ensure(self, n: int) -> None:
        if n > self.rows:
            if self.recurrent:
                h, c = self.zero_state(n - self.rows)
                self.h, self.c = np.concatenate([self.h, h], 1), np.concatenate([self.c, c], 1)
            self.rows = n

    def clear(self, row: int) -> None:
        if self.recurrent:
            self.h[:, row] = 0
            self.c[:, row] = 0

    def step(self, states: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        x = np.ascontiguousarray(states, np.float32)[:, None]
        if not self.recurrent:
            (q,) = self.session.run(["q"], {"x": x})
            return np.asarray(q[:, 0], np.float64)
        if rows is None:  # every row, in order (one agent): the state goes in and comes back whole
            q, self.h, self.c = self.session.run(["q", "h1", "c1"], {"x": x, "h0": self.h, "c0": self.c})
            return np.asarray(q[:, 0], np.float64)
        index = np.asarray(rows, np.int64)
        q, h, c = self.session.run(["q", "h1", "c1"], {"x": x, "h0": self.h[:, index], "c0": self.c[:, index]})
        self.h[:, index], self.c[:, index] = h, c
        return np.asarray(q[:, 0], np.float64)


@dataclass
class AgentModel:
    """Everything the agent runs: the backend, the features it hears with, the action model it acts by."""

    backend: Backend
    features: FeatureConfig
    actions: ActionModel
    """the action model: each kind's lengths, gap, speaking rule (laughs alone: one kind)"""
    source: str
    """the RUN folder or ONNX file it came from"""
    spec: dict[str, Any]
    """the agent spec as stored (features, feature_config_hash, step_s, action_model, actions, network)"""

    @property
    def action_names(self) -> tuple[str, ...]:
        """The action of each network output, by code: ("none", *kinds)."""
        return self.actions.names


def _spec_of_folder(folder: Path, meta: dict[str, Any]) -> dict[str, Any]:
    spec = meta.get("agent")
    if isinstance(spec, dict):
        return spec
    # trained before model folders carried the agent spec: read it from the dataset, if it is still there
    dataset = meta.get("dataset")
    where = folder / "model.json"
    if not dataset or not (Path(dataset) / "manifest.json").is_file():
        raise CheckpointError(
            f"{where}: no 'agent' section (trained by an older version) and its dataset {dataset!r} is not on "
            "disk to read the feature config from; retrain, or export from a machine that has the dataset"
        )
    from backchannel.dataset import Dataset
    from backchannel.learn._train import agent_spec

    ds = Dataset(dataset)
    return agent_spec(ds, ds.split(int(meta.get("fold", 0)), "train"))


def _features(spec: dict[str, Any], where: str) -> FeatureConfig:
    raw = spec.get("features")
    if not isinstance(raw, dict):
        raise CheckpointError(f"{where}: the agent spec has no feature config")
    try:
        features = config_from_dict(FeatureConfig, raw)
    except ParameterError as exc:
        raise CheckpointError(f"{where}: the agent spec's feature config: {exc}") from None
    expected = spec.get("feature_config_hash")
    if expected and config_hash(features) != expected:
        raise CheckpointError(
            f"{where}: the feature config hashes to {config_hash(features)}, the spec says {expected}: "
            "the states would not be the ones the network was trained on"
        )
    return features


def _actions(spec: dict[str, Any], where: str, outputs: int) -> ActionModel:
    """The spec's one action model, checked against the network's ``outputs`` and the spec's action names:
    ``action_model`` (K kinds; laughs K = 1), or an older spec's ``kind_model`` (its ``action_model`` then
    the laugh's placeholder); an older laugh-only dict is read by :meth:`ActionModel.from_dict`."""
    key = "kind_model" if "kind_model" in spec else "action_model"
    raw = spec.get(key)
    if not isinstance(raw, dict):
        raise CheckpointError(f"{where}: the agent spec has no {key}")
    try:
        model = ActionModel.from_dict(raw)
    except (ParameterError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{where}: the agent spec's {key}: {type(exc).__name__}: {exc}") from None
    if outputs != model.k + 1:
        found = f"the {key} {model.k + 1} actions: {model.names}"
        raise CheckpointError(f"{where}: the network has {outputs} outputs, {found}")
    names = tuple(str(n) for n in spec.get("actions") or model.names)
    if names != model.names:
        raise CheckpointError(f"{where}: the actions {list(names)} are not the {key}'s {list(model.names)}")
    return model


def load_agent_model(source: str | os.PathLike[str], *, backend: str = "auto") -> AgentModel:
    """The agent's model from a RUN folder (its ``model/``), a model folder, or an exported ``.onnx`` file.

    ``backend``: ``torch``, ``onnx`` (an ONNX file only) or ``auto`` (ONNX Runtime for an ONNX file,
    PyTorch for a folder).
    """
    path = Path(source)
    if backend not in ("auto", "torch", "onnx"):
        raise ParameterError(f"backend={backend!r} must be auto|torch|onnx")
    if path.suffix == ".onnx":
        if backend == "torch":
            raise ParameterError(f"{path}: an ONNX file runs on the onnx backend (give the RUN for torch)")
        if not path.is_file():
            raise CheckpointError(f"{path}: no such ONNX file")
        try:
            import onnx

            model = onnx.load(str(path), load_external_data=False)
            meta = {p.key: p.value for p in model.metadata_props}
            spec = json.loads(meta[METADATA_KEY])
            session = OnnxBackend(path)
        except KeyError:
            raise CheckpointError(
                f"{path}: an ONNX file without the {METADATA_KEY} metadata (not exported by backchannel)"
            ) from None
        except Exception as exc:  # onnx's and onnxruntime's own errors for a file that is not a model
            raise CheckpointError(f"{path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from None
        where = str(path)
        return AgentModel(session, _features(spec, where), _actions(spec, where, session.actions), where, spec)
    folder = path / "model" if (path / "model" / "model.json").is_file() else path
    if backend == "onnx":
        raise ParameterError(f"{path}: the onnx backend needs an exported .onnx file (backchannel export)")
    net = load_network(folder)
    try:
        meta = json.loads((folder / "model.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{folder / 'model.json'}: unreadable ({exc})") from None
    spec = dict(_spec_of_folder(folder, meta))
    spec["network"] = meta.get("network")
    where = str(folder / "model.json")
    actions = _actions(spec, where, net.config.actions)
    return AgentModel(TorchBackend(net), _features(spec, where), actions, str(path), spec)
