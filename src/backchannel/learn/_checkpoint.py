"""Saving and loading networks without pickle: safetensors weights + a JSON config, written atomically."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file

from backchannel._io import atomic_write, atomic_write_text
from backchannel.errors import CheckpointError
from backchannel.learn._networks import NetworkConfig, QNetwork

__all__ = ["load_network", "save_network"]

FORMAT = "backchannel-qnetwork"


def save_network(network: QNetwork, folder: str | os.PathLike[str], *, extra: dict[str, Any] | None = None) -> Path:
    """Write ``folder/model.safetensors`` and ``folder/model.json`` (each atomically)."""
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in network.state_dict().items()}
    atomic_write(root / "model.safetensors", lambda tmp: save_file(tensors, str(tmp)))
    meta = {"format": FORMAT, "version": 1, "network": dataclasses.asdict(network.config), **(extra or {})}
    atomic_write_text(root / "model.json", json.dumps(meta, indent=1, sort_keys=True))
    return root


def load_network(folder: str | os.PathLike[str]) -> QNetwork:
    """Rebuild a network saved by :func:`save_network` (no pickle involved)."""
    root = Path(folder)
    try:
        meta = json.loads((root / "model.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{root / 'model.json'}: unreadable model config ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != 1:
        raise CheckpointError(f"{root / 'model.json'}: not a version-1 {FORMAT} file")
    try:
        network = QNetwork(NetworkConfig(**meta["network"]))
    except Exception as exc:  # a missing, foreign or impossible network config
        raise CheckpointError(
            f"{root / 'model.json'}: expected the network's config, found {type(exc).__name__}: {exc}"
        ) from None
    weights = root / "model.safetensors"
    try:
        state = load_file(str(weights))
        network.load_state_dict(state)
    except Exception as exc:  # safetensors raises several kinds for damaged files
        raise CheckpointError(f"{weights}: unreadable or mismatched weights ({exc})") from None
    # a run that diverged, or a file damaged in a way that still parses, must not be evaluated as a policy
    bad = [name for name, tensor in state.items() if tensor.is_floating_point() and not tensor.isfinite().all()]
    if bad:
        raise CheckpointError(
            f"{weights}: expected finite weights, found NaN or infinite values in {', '.join(sorted(bad)[:3])}"
            + (f" and {len(bad) - 3} more" if len(bad) > 3 else "")
        )
    return network
