"""The on-disk batch: memory-mapped arrays, per-trajectory offsets, a manifest, folds and their statistics.

Layout of ``DATASET/`` (plain ``.npy`` plus JSON; why in ``docs/dataset.md``)::

    manifest.json        format, version, configs and hash, versions, corpus fingerprint, counts,
                         problems, and one entry per trajectory (offset, length, dialog, roles, time base)
    states.npy           (N, 209) float32, every trajectory's states back to back
    actions.npy          (N,) uint8, the agent's action at each step: 0 none, 1 laugh (1..K: the [kinds])
    speaking.npy         (N,) uint8, the agent's own speech (absent in stores built before it)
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
import shutil
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from backchannel.actions import ActionsConfig
from backchannel.dataset._manifest import FORMAT, VERSION, Manifest, Trajectory
from backchannel.dataset._rows import ShardedRows
from backchannel.errors import CheckpointError, DataError, ParameterError
from backchannel.reward import CE_KINDS, RewardConfig, counted_events

__all__ = ["FORMAT", "SHARDS", "STORE_FILES", "VERSION", "Dataset", "Trajectory", "read_marker", "remove_store"]

_C = TypeVar("_C")
STATE_SHARDS = "shards"
"""the folder of a sharded store's state shards (``shards/00000/states.npy``, ...)"""


@dataclass(frozen=True)
class StoreConfig:
    """How a dataset's states are laid out on disk; the numbers are the same whatever the layout.

    ``shard_rows`` (None: one ``states.npy``) caps the rows of each state shard, which holds whole
    trajectories (one longer than the cap gets a shard of its own); ``states`` is the stored type,
    float16 halving the bytes at about 3 significant digits (reads are float32 either way).
    """

    shard_rows: int | None = None
    states: str = "float32"

    def __post_init__(self) -> None:
        if self.shard_rows is not None and (
            not isinstance(self.shard_rows, int) or isinstance(self.shard_rows, bool) or self.shard_rows < 1
        ):
            raise ParameterError(f"StoreConfig.shard_rows={self.shard_rows!r}: expected rows >= 1 (or none: one file)")
        if self.states not in ("float32", "float16"):
            raise ParameterError(f"StoreConfig.states={self.states!r}: expected float32|float16")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (``shard_rows`` only when set)."""
        return {"states": self.states, **({} if self.shard_rows is None else {"shard_rows": self.shard_rows})}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StoreConfig:
        """From :meth:`to_dict` output or a ``[store]`` table; unknown keys are refused."""
        unknown = sorted(set(data) - {"shard_rows", "states"})
        if unknown:
            raise ParameterError(f"unknown key(s) {', '.join(unknown)}; expected shard_rows, states")
        return cls(shard_rows=data.get("shard_rows"), states=data.get("states", "float32"))


SHARDS = ".shards"
"""folder of an unfinished build: one shard per trajectory and ``build.json`` (its identity)"""
STORE_FILES = (
    "manifest.json",
    "states.npy",
    STATE_SHARDS,
    "actions.npy",
    "rewards.npy",
    "events.npy",
    "speaking.npy",
    "folds.json",
    "normalization.npz",
)
"""every file a finished dataset consists of (the writers' temporaries start with a dot and end in tmp)"""


def read_marker(path: Path) -> dict[str, Any]:
    """The JSON object of a dataset's ``manifest.json`` or a build's ``build.json``, or a CheckpointError."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: expected a JSON object, found an unreadable file ({exc})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object, found {type(data).__name__}")
    return data


def _is_store(root: Path) -> bool:
    """Whether ``root`` holds a dataset (a manifest of our format) or an unfinished build (its build.json)."""
    manifest, build = root / "manifest.json", root / SHARDS / "build.json"
    if manifest.is_file():
        # an unreadable manifest is named (CheckpointError): it cannot be told from a foreign file, so
        # nothing is replaced, but the user learns which file to look at
        return read_marker(manifest).get("format") == FORMAT
    if build.is_file():
        try:
            return "config_hash" in read_marker(build)
        except CheckpointError:
            return False
    # a build killed between making its shard folder and writing build.json into it: nothing but the
    # store's own entries, and a shard folder that holds no shard yet
    shards = root / SHARDS
    if shards.is_dir() and all(_own(p.name) for p in root.iterdir()):
        return all(p.name.startswith(".") and "tmp" in p.name for p in shards.iterdir())
    return False


def _own(name: str) -> bool:
    """Whether an entry of a dataset folder is one the store's writers make."""
    return name in STORE_FILES or name == SHARDS or (name.startswith(".") and "tmp" in name)


def check_store_folder(root: Path, *, flag: str = "--out") -> bool:
    """Whether ``root`` is a dataset or an unfinished build (True), or absent or empty (False).

    Anything else (a file, a corpus, an unrelated folder) is a DataError: a dataset is only ever
    written into a folder of its own, so that replacing it can never touch anyone else's files.
    """
    if not root.exists():
        return False
    if not root.is_dir():
        raise ParameterError(f"{root}: {flag} must be a folder, found a file")
    if _is_store(root):
        return True
    entries = sorted(p.name for p in root.iterdir())
    if not entries:
        return False
    shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
    raise DataError(
        f"{root}: expected a dataset folder (its manifest.json) or a new or empty folder, found a folder that "
        f"is not a dataset ({shown}); nothing was changed, choose another {flag}"
    )


def remove_store(root: Path) -> None:
    """Delete the dataset (or unfinished build) at ``root``: only the files the store writes.

    Refuses (DataError, deleting nothing) a folder that is not a dataset; files someone else put
    into a dataset folder are kept.
    """
    if not check_store_folder(root):
        return
    for entry in sorted(root.iterdir()):
        if not _own(entry.name):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


class Dataset:
    """A built dataset, opened read-only and memory-mapped (never loaded whole)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        manifest_path = self.path / "manifest.json"
        if not manifest_path.is_file():
            raise CheckpointError(f"{manifest_path}: no manifest; not a dataset, or its build did not finish")
        self.manifest: Manifest = Manifest.from_dict(read_marker(manifest_path), where=manifest_path)
        """what ``manifest.json`` says: configs and hashes, corpus, counts, problems, trajectories, shards"""
        self.trajectories: list[Trajectory] = list(self.manifest.trajectories)
        n, dim = self.manifest.counts.tuples, self.manifest.counts.state_dim
        self.store = self._config_table("store", StoreConfig.from_dict, StoreConfig())
        """the layout of the states on disk (one file or shards; float32 or float16)"""
        self.states: np.ndarray | ShardedRows = self._open_states(n, dim)
        """(n, dim) float32 as read: a memory map, or :class:`ShardedRows` for shards or float16"""
        self.actions = self._open("actions.npy", (n,), np.uint8)
        self.rewards = self._open("rewards.npy", (n,), np.float32)
        self.kinds = self._config_table("kinds", ActionsConfig.from_dict, ActionsConfig())
        """the agent's backchannel kinds (``[kinds]`` of the config; laughs alone when absent)"""
        # cheap to read whole (a byte and a float per row), and a wrong value would index past Q's
        # actions or poison every return; the states (209 floats per row) are left to the training loop
        top = self.n_actions - 1
        if n and int(np.max(self.actions)) > top:
            row = int(np.argmax(np.asarray(self.actions) > top))
            raise CheckpointError(
                f"{self.path / 'actions.npy'}: expected actions "
                + ("0 or 1" if top == 1 else f"0 to {top} ({', '.join(self.action_names)})")
                + f", found {int(self.actions[row])} at row {row}"
            )
        self.speaking: np.ndarray | None = None
        if (self.path / "speaking.npy").exists():  # the agent's own speech (datasets before it have none)
            self.speaking = self._open("speaking.npy", (n,), np.uint8)
        if not np.isfinite(self.rewards).all():
            row = int(np.argmax(~np.isfinite(self.rewards)))
            raise CheckpointError(
                f"{self.path / 'rewards.npy'}: expected finite rewards, found {self.rewards[row]} at row {row}"
            )
        self.events: np.ndarray | None = None
        if (self.path / "events.npy").exists():  # datasets made from bare arrays may have none
            self.events = self._open("events.npy", (n, len(CE_KINDS), 2), np.uint8)
        self.folds: list[dict[str, Any]] = self._read_folds()
        self._normalization = self._read_normalization(dim)

    def _config_table(self, name: str, from_dict: Callable[[dict[str, Any]], _C], default: _C) -> _C:
        """The ``config.<name>`` table of the manifest (``default`` when absent), checked by ``from_dict``."""
        data = (self.manifest.config or {}).get(name)
        try:
            return from_dict(data) if isinstance(data, dict) else default
        except ParameterError as exc:
            raise CheckpointError(f"{self.path / 'manifest.json'}: config.{name}: {exc}") from None

    def _open_states(self, n: int, dim: int) -> np.ndarray | ShardedRows:
        """The states: ``states.npy``, or the shards the manifest lists, in its stored type."""
        dtype = np.float16 if self.store.states == "float16" else np.float32
        listed = self.manifest.shards
        if self.store.shard_rows is None and listed is None:
            states = self._open("states.npy", (n, dim), dtype)
            return states if dtype == np.float32 else ShardedRows([states])
        where = self.path / "manifest.json"
        if listed is None:
            raise CheckpointError(f"{where}: expected shards, a list of {{path, offset, rows}}, found None")
        at = 0
        maps = []
        for k, entry in enumerate(listed):
            if entry.offset != at or entry.path != f"{STATE_SHARDS}/{k:05d}":
                raise CheckpointError(
                    f"{where}: shard {k}: expected path {STATE_SHARDS}/{k:05d} at row {at}, found {entry.path!r} "
                    f"at row {entry.offset}"
                )
            maps.append(self._open(f"{entry.path}/states.npy", (entry.rows, dim), dtype))
            at += entry.rows
        if at != n:
            raise CheckpointError(f"{where}: the shards hold {at} rows, expected counts.tuples = {n}")
        return ShardedRows(maps)

    @property
    def action_names(self) -> tuple[str, ...]:
        """Names of the action codes: ("none", "laugh", ...)."""
        return self.kinds.names

    @property
    def n_actions(self) -> int:
        """Actions of a Q-network on this dataset: none plus each kind (2 for the paper's laughs)."""
        return len(self.action_names)

    def agent_speaking(self, rows: slice | np.ndarray) -> np.ndarray:
        """The agent's own speech at ``rows`` (bool); all False for a dataset that does not store it."""
        if self.speaking is None:
            return np.zeros(len(self.actions), bool)[rows]
        return np.asarray(self.speaking[rows]).astype(bool)

    def _read_folds(self) -> list[dict[str, Any]]:
        """folds.json, checked: a list of folds whose train and test parts index real trajectories."""
        path = self.path / "folds.json"
        if not path.is_file():
            raise CheckpointError(f"{path}: expected the folds of the dataset, found no file; rebuild the dataset")
        try:
            folds = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{path}: expected the folds as JSON, found an unreadable file ({exc})") from None
        n = len(self.trajectories)
        if not isinstance(folds, list) or not folds:
            raise CheckpointError(f"{path}: expected a non-empty list of folds, found {type(folds).__name__}")
        for k, fold in enumerate(folds):
            parts = [fold.get(p) for p in ("train", "test")] if isinstance(fold, dict) else [None]
            if not all(
                isinstance(part, list) and all(isinstance(i, int) and 0 <= i < n for i in part) for part in parts
            ):
                raise CheckpointError(
                    f"{path}: fold {k}: expected train and test lists of trajectory indices in 0..{n - 1}, "
                    f"found {json.dumps(fold)[:80]}"
                )
        if not all(isinstance(f.get("held_out"), str) for f in folds):
            raise CheckpointError(f"{path}: expected each fold's held_out session or speaker as a string")
        return folds

    def _read_normalization(self, dim: int) -> dict[str, np.ndarray]:
        """normalization.npz, read whole and checked: a finite mean and a positive std (dim,) per fold."""
        path = self.path / "normalization.npz"
        if not path.is_file():
            raise CheckpointError(
                f"{path}: expected the folds' normalisation statistics, found no file; rebuild the dataset"
            )
        try:
            with path.open("rb") as f, np.load(f) as data:  # the file is closed even when np.load fails
                stats = {name: np.asarray(data[name]) for name in data.files}
        except Exception as exc:  # zipfile, pickle and format errors of a damaged file come in many kinds
            raise CheckpointError(
                f"{path}: expected an .npz of float arrays, found an unreadable file ({exc})"
            ) from None
        for k in range(len(self.folds)):
            for key in (f"mean_{k}", f"std_{k}"):
                array = stats.get(key)
                if array is None or array.shape != (dim,) or not np.isfinite(array).all():
                    found = (
                        "no such array" if array is None else f"shape {array.shape}, finite: {np.isfinite(array).all()}"
                    )
                    raise CheckpointError(f"{path}: expected {key}, finite, of shape ({dim},), found {found}")
            if not (stats[f"std_{k}"] > 0).all():
                raise CheckpointError(f"{path}: std_{k} has entries <= 0; expected standard deviations > 0")
        return stats

    def _open(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        path = self.path / name
        try:
            array: np.ndarray = np.load(path, mmap_mode="r")
        except (OSError, ValueError, EOFError) as exc:  # an empty file is an EOFError (click's "aborted")
            raise CheckpointError(f"{path}: unreadable ({exc or type(exc).__name__})") from None
        if array.shape != shape or array.dtype != dtype:
            raise CheckpointError(
                f"{path}: expected {np.dtype(dtype).name} {shape}, found {array.dtype.name} {array.shape}; "
                "the dataset is corrupt or incomplete"
            )
        return array

    @property
    def reward_config(self) -> RewardConfig:
        """The reward the dataset was built with (the default for one made from bare arrays)."""
        config = self.manifest.config or {}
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

    @staticmethod
    def rows(trajectories: Sequence[Trajectory]) -> np.ndarray:
        """(sum of lengths,) int64: the rows of ``trajectories``, in their order (empty for none)."""
        spans = [np.arange(t.offset, t.offset + t.length, dtype=np.int64) for t in trajectories]
        return np.concatenate(spans) if spans else np.zeros(0, np.int64)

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
        if not 0 <= fold < len(self.folds):
            raise CheckpointError(f"{self.path}: no fold {fold} (there are {len(self.folds)})")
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
