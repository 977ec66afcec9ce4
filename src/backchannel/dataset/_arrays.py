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

from backchannel._version import __version__
from backchannel.actions import ActionsConfig
from backchannel.config import FeatureConfig, config_hash
from backchannel.dataset._manifest import CorpusInfo
from backchannel.dataset._store import remove_store
from backchannel.dataset._writer import StoreWriter
from backchannel.errors import CheckpointError, DataError, ParameterError

__all__ = ["ArrayTrajectory", "dataset_from_arrays"]


@dataclass(frozen=True)
class ArrayTrajectory:
    """One trajectory: states (T, D), action codes (T,) (0 none, 1..K the kinds), rewards (T,); its
    session names its fold."""

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    session: str
    dialog: str = ""
    events: np.ndarray | None = None
    """(T, 6, 2) per-step connection events by kind and person (optional; the causal estimators need them)"""
    speaking: np.ndarray | None = None
    """(T,) bool, the agent's own speech (optional; the gate of a kind that only starts while listening reads it)"""


def dataset_from_arrays(
    out: str | os.PathLike[str],
    trajectories: Sequence[ArrayTrajectory],
    *,
    step_s: float | None = None,
    kinds: ActionsConfig | None = None,
    features: FeatureConfig | None = None,
    force: bool = False,
) -> Path:
    """Write ``trajectories`` as a dataset at ``out`` (leave-one-session-out folds); returns ``out``.

    ``kinds`` names the action codes (laughs alone by default: codes 0 and 1). ``features``, when the
    states are the toolkit's own, is recorded with its hash (as a built dataset's), so that an agent
    trained on them extracts the same states; ``step_s`` is its step (25 ms without it).
    """
    root = Path(out)
    kinds = kinds or ActionsConfig()
    if features is not None and step_s is not None and step_s != features.step_seconds:
        raise ParameterError(f"step_s={step_s} differs from the features' step of {features.step_seconds} s")
    step = step_s if step_s is not None else features.step_seconds if features is not None else 0.025
    if (root / "manifest.json").exists() and not force:
        raise CheckpointError(f"{root}: a dataset is already there (force=True replaces it)")
    dim = _check_trajectories(root, trajectories, kinds)
    if features is not None and dim != features.n_state_features:
        raise DataError(f"{root}: states of {dim} columns, but the features given make {features.n_state_features}")
    optional = [c for c in ("events", "speaking") if all(getattr(t, c) is not None for t in trajectories)]
    remove_store(root)  # only a dataset's own files; any other non-empty folder is refused
    root.mkdir(parents=True, exist_ok=True)
    total = sum(len(t.states) for t in trajectories)
    # every array filled in place, a memory map: the states may exceed memory
    with StoreWriter(root, rows=total, dim=dim, columns=("actions", "rewards", *optional)) as writer:
        for i, t in enumerate(trajectories):
            name = t.dialog or f"trajectory{i:04d}"
            where = {"dialog": name, "session": t.session, "environment": f"{name}.user", "agent": f"{name}.agent"}
            columns = {"states": t.states, "actions": t.actions, "rewards": t.rewards}
            writer.add(
                {**where, "first_step": 0, "step_s": step},
                {**columns, **{c: np.asarray(getattr(t, c), np.uint8) for c in optional}},
            )
    config = {
        **({"kinds": kinds.to_dict()} if kinds.multi else {}),
        **({} if features is None else {"features": features.to_dict()}),
    }
    writer.finish(
        folds="session",
        config=config or None,  # no reward config made these arrays, and no corpus: no config hash
        feature_config_hash=None if features is None else config_hash(features),
        corpus=CorpusInfo(None, "arrays", "arrays", len(trajectories)),
        versions={"backchannel": __version__},
    )
    return root


def _check_trajectories(root: Path, trajectories: Sequence[ArrayTrajectory], kinds: ActionsConfig) -> int:
    """The width of the states, every trajectory checked: shapes, codes of ``kinds``, finite values."""
    if not trajectories:
        raise DataError(f"{root}: no trajectories given")
    dim = trajectories[0].states.shape[1] if trajectories[0].states.ndim == 2 else -1
    top = len(kinds.actions)
    for i, t in enumerate(trajectories):
        n = len(t.states)
        if t.states.ndim != 2 or t.states.shape[1] != dim:
            raise DataError(f"trajectory {i}: states of shape {t.states.shape}, expected (T, {dim})")
        if t.actions.shape != (n,) or t.rewards.shape != (n,):
            raise DataError(f"trajectory {i}: {n} states but actions {t.actions.shape} and rewards {t.rewards.shape}")
        if n < 2:
            raise DataError(f"trajectory {i}: {n} step(s); a tuple needs at least two")
        if not np.isin(t.actions, np.arange(top + 1)).all():
            codes = "0 or 1" if top == 1 else f"codes 0 to {top} ({', '.join(kinds.names)})"
            raise DataError(f"trajectory {i}: actions must be {codes}")
        if not (np.isfinite(t.states).all() and np.isfinite(t.rewards).all()):
            raise DataError(f"trajectory {i}: states or rewards are not finite")
        if t.events is not None and np.shape(t.events) != (n, 6, 2):
            raise DataError(f"trajectory {i}: events of shape {np.shape(t.events)}, expected ({n}, 6, 2)")
        if t.speaking is not None and np.shape(t.speaking) != (n,):
            raise DataError(f"trajectory {i}: speaking of shape {np.shape(t.speaking)}, expected ({n},)")
    return dim
