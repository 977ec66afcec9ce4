"""Saving and loading networks without pickle: safetensors weights + a JSON config, written atomically."""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file

from backchannel._io import publish
from backchannel.errors import CheckpointError
from backchannel.learn._networks import NetworkConfig, QNetwork

__all__ = ["load_network", "save_network"]

FORMAT = "backchannel-qnetwork"


def save_network(network: QNetwork, folder: str | os.PathLike[str], *, extra: dict[str, Any] | None = None) -> Path:
    """Write ``folder/model.safetensors`` and ``folder/model.json`` (each atomically)."""
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    fd, tmp = tempfile.mkstemp(prefix=".model.", suffix=".safetensors", dir=root)
    os.close(fd)
    save_file(tensors, tmp)
    publish(tmp)
    os.replace(tmp, root / "model.safetensors")
    meta = {"format": FORMAT, "version": 1, "network": dataclasses.asdict(network.config), **(extra or {})}
    fd, tmp = tempfile.mkstemp(prefix=".model.", suffix=".json", dir=root)
    with os.fdopen(fd, "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
    publish(tmp)
    os.replace(tmp, root / "model.json")
    return root


def load_network(folder: str | os.PathLike[str]) -> QNetwork:
    """Rebuild a network saved by :func:`save_network` (no pickle involved)."""
    root = Path(folder)
    try:
        meta = json.loads((root / "model.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{root / 'model.json'}: unreadable model config ({exc})") from None
    if meta.get("format") != FORMAT or meta.get("version") != 1:
        raise CheckpointError(f"{root / 'model.json'}: not a version-1 {FORMAT} file")
    network = QNetwork(NetworkConfig(**meta["network"]))
    try:
        state = load_file(str(root / "model.safetensors"))
        network.load_state_dict(state)
    except Exception as exc:  # safetensors raises several kinds for damaged files
        raise CheckpointError(f"{root / 'model.safetensors'}: unreadable or mismatched weights ({exc})") from None
    return network
