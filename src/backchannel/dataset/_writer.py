"""The one writer of a dataset store: its arrays filled in place, then folds, normalisation, the manifest.

``build_dataset`` (from a corpus) and ``dataset_from_arrays`` (from someone's arrays) both hand their
trajectories to a :class:`StoreWriter`, so that every store has the same files, the same folds and the
same normalisation, computed one way (float64 sums and sums of squares of the stored states)::

    with StoreWriter(root, rows=n, dim=209) as writer:
        for t in trajectories:
            writer.add(placed, {"states": x, "actions": a, "rewards": r})
    manifest = writer.finish(folds="session", corpus=CorpusInfo(...))
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from backchannel._io import atomic_binary, atomic_path, atomic_write_text
from backchannel.corpus import Problem
from backchannel.dataset._manifest import CorpusInfo, Counts, Manifest, StateShard, Trajectory
from backchannel.reward import CE_KINDS

__all__ = ["COLUMNS", "StateSums", "StoreWriter", "fold_plan", "normalization", "write_json", "write_npz"]

COLUMNS: dict[str, tuple[type, tuple[int, ...]]] = {
    "actions": (np.uint8, ()),
    "rewards": (np.float32, ()),
    "events": (np.uint8, (len(CE_KINDS), 2)),
    "speaking": (np.uint8, ()),
}
"""the per-row arrays besides the states: dtype and the shape of one row"""

StateSums = tuple[np.ndarray, np.ndarray, int]
"""a trajectory's float64 sum and sum of squares of its states (dim,), and its rows"""


def write_npz(path: Path, **arrays: np.ndarray) -> None:
    """``arrays`` as an uncompressed ``.npz`` at ``path``, atomically."""
    with atomic_binary(path) as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]


def write_json(path: Path, data: Any) -> None:
    """``data`` as the store's JSON (indented, keys sorted) at ``path``, atomically."""
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def state_sums(states: np.ndarray) -> StateSums:
    """The :data:`StateSums` of ``states`` (T, dim) as stored."""
    x = np.asarray(states, np.float64)
    return x.sum(axis=0), (x * x).sum(axis=0), len(x)


def fold_plan(by: str, trajectories: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Leave-one-out folds over ``trajectories`` by ``session`` (or by ``speaker``, the user's)."""
    key = "session" if by == "session" else "environment"
    groups = sorted({t[key] for t in trajectories})
    folds = []
    for g in groups:
        test = [i for i, t in enumerate(trajectories) if t[key] == g]
        train = [i for i, t in enumerate(trajectories) if t[key] != g]
        folds.append({"held_out": g, "by": by, "train": train, "test": test})
    return folds


def normalization(folds: Sequence[Mapping[str, Any]], sums: Sequence[StateSums]) -> dict[str, np.ndarray]:
    """Per fold ``k``, ``mean_k`` and ``std_k`` (floored at 1e-6) of the states of its training split.

    One session only: no training split, so the statistics of everything (there is nothing to leak
    into); a sum over nothing would store a scalar where (dim,) belongs.
    """
    stats: dict[str, np.ndarray] = {}
    for k, fold in enumerate(folds):
        members = fold["train"] or range(len(sums))
        s = sum(sums[i][0] for i in members)
        ss = sum(sums[i][1] for i in members)
        count = sum(sums[i][2] for i in members)
        mean = s / max(count, 1)
        var = np.maximum(ss / max(count, 1) - mean * mean, 0.0)
        stats[f"mean_{k}"] = np.asarray(mean)
        stats[f"std_{k}"] = np.maximum(np.sqrt(var), 1e-6)
    return stats


class StoreWriter:
    """Writes one store at ``root`` (a folder of its own, already made): ``rows`` rows of ``dim`` states.

    Inside ``with``, :meth:`add` fills each trajectory's rows of every array, memory maps of
    temporaries that are renamed in together when the block ends (a killed writer leaves only
    temporaries). ``states`` is the stored type, or None when the states are written elsewhere (the
    shards of a sharded store); ``columns`` names the per-row arrays written (of :data:`COLUMNS`).
    :meth:`finish` then writes the folds, their normalisation and, last, the manifest.
    """

    def __init__(
        self,
        root: Path,
        *,
        rows: int,
        dim: int,
        states: str | None = "float32",
        columns: Sequence[str] = tuple(COLUMNS),
    ) -> None:
        self.root = root
        self.rows = rows
        self.dim = dim
        self.shapes: dict[str, tuple[Any, tuple[int, ...]]] = {
            **({} if states is None else {"states": (np.dtype(states), (rows, dim))}),
            **{name: (COLUMNS[name][0], (rows, *COLUMNS[name][1])) for name in columns},
        }
        self.trajectories: list[Trajectory] = []
        self.sums: list[StateSums] = []
        self._arrays: dict[str, np.memmap[Any, Any]] = {}
        self._files = contextlib.ExitStack()

    @property
    def offset(self) -> int:
        """The first row not yet written."""
        return sum(t.length for t in self.trajectories)

    def __enter__(self) -> StoreWriter:
        for name, (dtype, shape) in self.shapes.items():
            tmp = self._files.enter_context(atomic_path(self.root / f"{name}.npy"))
            self._arrays[name] = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape)
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        for array in self._arrays.values():
            array.flush()
        self._arrays.clear()  # the maps closed before their files are renamed (or, on an error, removed)
        self._files.__exit__(kind, exc, traceback)

    def add(
        self, where: Mapping[str, Any], columns: Mapping[str, np.ndarray], *, sums: StateSums | None = None
    ) -> Trajectory:
        """Write one trajectory's ``columns`` at the next rows; ``where`` names its dialog, session, roles,
        first step and step; ``sums`` of its states when they are not among ``columns``."""
        offset = self.offset
        n = len(next(iter(columns.values())))
        for name, array in self._arrays.items():
            if name in columns:  # a build shard from before the agent's speech was kept has none
                array[offset : offset + n] = columns[name]
        trajectory = Trajectory(index=len(self.trajectories), offset=offset, length=n, **where)
        self.trajectories.append(trajectory)
        self.sums.append(sums if sums is not None else state_sums(columns["states"]))
        return trajectory

    def finish(
        self,
        *,
        folds: str,
        corpus: CorpusInfo,
        versions: Mapping[str, str],
        config: Mapping[str, Any] | None = None,
        config_hash: str | None = None,
        corpus_fingerprint: str | None = None,
        feature_config_hash: str | None = None,
        missing_ce_kinds: Mapping[str, int] | None = None,
        problems: Sequence[Problem] = (),
        shards: Sequence[StateShard] | None = None,
    ) -> Manifest:
        """The folds (leave one ``folds`` out), their normalisation and the manifest, written last."""
        if self.offset != self.rows:
            raise ValueError(f"StoreWriter: {self.offset} rows written of the {self.rows} announced")
        placed = [dataclasses.asdict(t) for t in self.trajectories]
        plan = fold_plan(folds, placed)
        write_json(self.root / "folds.json", plan)
        write_npz(self.root / "normalization.npz", **normalization(plan, self.sums))
        manifest = Manifest(
            config=config,
            config_hash=config_hash,
            corpus_fingerprint=corpus_fingerprint,
            feature_config_hash=feature_config_hash,
            corpus=corpus,
            versions=versions,
            counts=Counts(self.rows, len(placed), self.dim, tuple(sorted({t.session for t in self.trajectories}))),
            trajectories=tuple(self.trajectories),
            missing_ce_kinds=dict(missing_ce_kinds or {}),
            problems=tuple(problems),
            shards=None if shards is None else tuple(shards),
        )
        write_json(self.root / "manifest.json", manifest.to_dict())
        return manifest
