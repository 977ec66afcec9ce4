"""The on-disk batch: memory-mapped arrays, per-trajectory offsets, a manifest, folds and their statistics.

Layout of ``DATASET/`` (plain ``.npy`` plus JSON; why in ``docs/dataset.md``)::

    manifest.json        format, version, configs and hash, versions, corpus fingerprint, counts,
                         problems, and one entry per trajectory (offset, length, dialog, roles, time base)
    states.npy           (N, 209) float32, every trajectory's states back to back
    actions.npy          (N,) uint8, the agent's laugh at each step
    rewards.npy          (N,) float32, the pace at each step
    events.npy           (N, 6, 2) uint8, each connection-event kind (CE_KINDS order) at each step, of the
                         user (0) and the agent (1), a mutual kind in both: what causal estimators weight
    folds.json           the folds: held-out sessions (or speakers), train / test trajectories
    normalization.npz    per fold, mean and std of the states over its training split (float64 sums)

Row ``offset + i`` of a trajectory is its step ``first_step + i``; its next state is the next row;
the last row of a trajectory is a truncation (the dialog ended), never a terminal state.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backchannel.errors import CheckpointError
from backchannel.reward import CE_KINDS, RewardConfig, counted_events

__all__ = ["FORMAT", "VERSION", "Dataset", "Trajectory"]

FORMAT = "backchannel-dataset"
VERSION = 1


@dataclass(frozen=True)
class Trajectory:
    """One dialog seen from one role: where its rows are and what they mean."""

    index: int
    dialog: str
    session: str
    environment: str
    """speaker whose audio makes the states (the user)"""
    agent: str
    """speaker whose laughs are the actions"""
    offset: int
    length: int
    first_step: int
    """step of the first row (the first step with 1 s of history)"""
    step_s: float

    @property
    def rows(self) -> slice:
        return slice(self.offset, self.offset + self.length)

    def seconds(self, row: int) -> float:
        """Time (end of the step) of row ``row`` of this trajectory."""
        return (self.first_step + row + 1) * self.step_s


class Dataset:
    """A built dataset, opened read-only and memory-mapped (never loaded whole)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        manifest_path = self.path / "manifest.json"
        if not manifest_path.is_file():
            raise CheckpointError(f"{manifest_path}: no manifest; not a dataset, or its build did not finish")
        try:
            self.manifest: dict[str, Any] = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{manifest_path}: corrupt manifest ({exc})") from None
        if self.manifest.get("format") != FORMAT:
            raise CheckpointError(f"{manifest_path}: format {self.manifest.get('format')!r}, expected {FORMAT!r}")
        if self.manifest.get("version") != VERSION:
            raise CheckpointError(
                f"{manifest_path}: version {self.manifest.get('version')!r}; this toolkit reads version {VERSION}"
            )
        self.trajectories = [Trajectory(**t) for t in self.manifest["trajectories"]]
        n = self.manifest["counts"]["tuples"]
        self.states = self._open("states.npy", (n, self.manifest["counts"]["state_dim"]), np.float32)
        self.actions = self._open("actions.npy", (n,), np.uint8)
        self.rewards = self._open("rewards.npy", (n,), np.float32)
        self.events: np.ndarray | None = None
        if (self.path / "events.npy").exists():  # datasets made from bare arrays may have none
            self.events = self._open("events.npy", (n, len(CE_KINDS), 2), np.uint8)
        self.folds: list[dict[str, Any]] = json.loads((self.path / "folds.json").read_text())
        self._normalization = np.load(self.path / "normalization.npz")

    def _open(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        path = self.path / name
        try:
            array: np.ndarray = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise CheckpointError(f"{path}: unreadable ({exc})") from None
        if array.shape != shape or array.dtype != dtype:
            raise CheckpointError(
                f"{path}: expected {np.dtype(dtype).name} {shape}, found {array.dtype.name} {array.shape}; "
                "the dataset is corrupt or incomplete"
            )
        return array

    @property
    def reward_config(self) -> RewardConfig:
        """The reward the dataset was built with (the default for one made from bare arrays)."""
        config = self.manifest.get("config") or {}
        return RewardConfig.from_dict(config["reward"]) if "reward" in config else RewardConfig()

    def connection_events(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows),) the CEs that the dataset's reward counts at each row; a clear error without events.npy."""
        if self.events is None:
            raise CheckpointError(
                f"{self.path}: no events.npy (per-step connection events); rebuild the dataset with this version"
            )
        return counted_events(np.asarray(self.events[rows]), self.reward_config)

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self.trajectories)

    @property
    def timeouts(self) -> np.ndarray:
        """(N,) bool, True at the last row of every trajectory (a truncation)."""
        t = np.zeros(len(self), bool)
        t[[tr.offset + tr.length - 1 for tr in self.trajectories]] = True
        return t

    def normalization(self, fold: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation (209,) of the states over fold ``fold``'s training split."""
        return self._normalization[f"mean_{fold}"], self._normalization[f"std_{fold}"]

    def split(self, fold: int, part: str) -> list[Trajectory]:
        """Trajectories of fold ``fold``'s ``train`` or ``test`` part."""
        if not 0 <= fold < len(self.folds):
            raise CheckpointError(f"{self.path}: no fold {fold} (there are {len(self.folds)})")
        return [self.trajectories[i] for i in self.folds[fold][part]]

    def sample(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Tuples at ``rows`` (which must not be the last row of a trajectory): s, a, r, s', truncated."""
        rows = np.sort(np.asarray(rows))
        nxt = rows + 1
        return {
            "states": np.asarray(self.states[rows]),
            "actions": np.asarray(self.actions[rows]),
            "rewards": np.asarray(self.rewards[rows]),
            "next_states": np.asarray(self.states[nxt]),
        }
