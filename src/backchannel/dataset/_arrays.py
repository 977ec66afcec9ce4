"""A dataset from arrays: trajectories someone already has (their own features, a toy MDP, a test).

The result is the same on-disk store ``build_dataset`` writes (memory-mapped arrays, folds by
session, the training split's normalisation, a manifest), so everything downstream (training,
evaluation, export) takes it unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backchannel._io import atomic_binary, atomic_path
from backchannel._version import __version__
from backchannel.dataset._build import _folds, _write_json, _write_npz
from backchannel.dataset._store import FORMAT, VERSION, remove_store
from backchannel.errors import CheckpointError, DataError

__all__ = ["ArrayTrajectory", "dataset_from_arrays"]


@dataclass(frozen=True)
class ArrayTrajectory:
    """One trajectory: states (T, D), actions (T,) in {0, 1}, rewards (T,); its session names its fold."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    session: str
    dialog: str = ""
    events: np.ndarray | None = None
    """(T, 6, 2) per-step connection events by kind and person (optional; the causal estimators need them)"""


def dataset_from_arrays(
    out: str | os.PathLike[str],
    trajectories: Sequence[ArrayTrajectory],
    *,
    step_s: float = 0.025,
    force: bool = False,
) -> Path:
    """Write ``trajectories`` as a dataset at ``out`` (leave-one-session-out folds); returns ``out``."""
    root = Path(out)
    if (root / "manifest.json").exists() and not force:
        raise CheckpointError(f"{root}: a dataset is already there (force=True replaces it)")
    if not trajectories:
        raise DataError(f"{root}: no trajectories given")
    dim = trajectories[0].states.shape[1] if trajectories[0].states.ndim == 2 else -1
    for i, t in enumerate(trajectories):
        n = len(t.states)
        if t.states.ndim != 2 or t.states.shape[1] != dim:
            raise DataError(f"trajectory {i}: states of shape {t.states.shape}, expected (T, {dim})")
        if t.actions.shape != (n,) or t.rewards.shape != (n,):
            raise DataError(f"trajectory {i}: {n} states but actions {t.actions.shape} and rewards {t.rewards.shape}")
        if n < 2:
            raise DataError(f"trajectory {i}: {n} step(s); a tuple needs at least two")
        if not np.isin(t.actions, (0, 1)).all():
            raise DataError(f"trajectory {i}: actions must be 0 or 1")
        if not (np.isfinite(t.states).all() and np.isfinite(t.rewards).all()):
            raise DataError(f"trajectory {i}: states or rewards are not finite")
    with_events = all(t.events is not None for t in trajectories)
    for i, t in enumerate(trajectories):
        if t.events is not None and np.shape(t.events) != (len(t.states), 6, 2):
            raise DataError(f"trajectory {i}: events of shape {np.shape(t.events)}, expected ({len(t.states)}, 6, 2)")
    remove_store(root)  # only a dataset's own files; any other non-empty folder is refused
    root.mkdir(parents=True, exist_ok=True)
    total = sum(len(t.states) for t in trajectories)
    actions = np.empty(total, np.uint8)
    rewards = np.empty(total, np.float32)
    plan = []
    offset = 0
    with atomic_path(root / "states.npy") as tmp:  # filled in place, a memory map: it may exceed memory
        states = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(total, dim))
        for i, t in enumerate(trajectories):
            n = len(t.states)
            states[offset : offset + n] = t.states
            actions[offset : offset + n] = t.actions
            rewards[offset : offset + n] = t.rewards
            name = t.dialog or f"trajectory{i:04d}"
            plan.append(
                {
                    "index": i,
                    "dialog": name,
                    "session": t.session,
                    "environment": f"{name}.user",
                    "agent": f"{name}.agent",
                    "offset": offset,
                    "length": n,
                    "first_step": 0,
                    "step_s": step_s,
                }
            )
            offset += n
        states.flush()
        del states
    columns: dict[str, np.ndarray] = {"actions": actions, "rewards": rewards}
    if with_events:
        columns["events"] = np.concatenate([np.asarray(t.events, np.uint8) for t in trajectories])
    for column, values in columns.items():
        with atomic_binary(root / f"{column}.npy") as f:
            np.save(f, values)
    folds = _folds("session", plan)
    mapped = np.load(root / "states.npy", mmap_mode="r")
    stats = {}
    for k, fold in enumerate(folds):
        spans = [np.arange(plan[i]["offset"], plan[i]["offset"] + plan[i]["length"]) for i in fold["train"]]
        # one session only: no training split, so the statistics of everything (there is nothing to leak into)
        rows = np.concatenate(spans) if spans else np.arange(total)
        x = np.asarray(mapped[rows], np.float64)
        stats[f"mean_{k}"] = x.mean(axis=0)
        stats[f"std_{k}"] = np.maximum(x.std(axis=0), 1e-6)
    _write_json(root / "folds.json", folds)
    _write_npz(root / "normalization.npz", **stats)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "config": None,
        "config_hash": None,  # no feature or reward config made these arrays, and no corpus
        "corpus_fingerprint": None,
        "corpus": {"path": None, "name": "arrays", "format": "arrays", "dialogs": len(trajectories)},
        "versions": {"backchannel": __version__},
        "counts": {
            "tuples": total,
            "trajectories": len(trajectories),
            "state_dim": dim,
            "sessions": sorted({t.session for t in trajectories}),
        },
        "missing_ce_kinds": {},
        "problems": [],
        "trajectories": plan,
    }
    _write_json(root / "manifest.json", manifest)
    return root
