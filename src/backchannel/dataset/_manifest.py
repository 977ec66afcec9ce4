"""A dataset's ``manifest.json`` as a frozen record: what the store holds, where, and what made it.

:meth:`Manifest.from_dict` reads (and checks) the JSON every version of the store has written;
:meth:`Manifest.to_dict` writes it back key for key, so a manifest read and written again is the same.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from backchannel.corpus import Problem
from backchannel.errors import CheckpointError

__all__ = ["FORMAT", "VERSION", "CorpusInfo", "Counts", "Manifest", "StateShard", "Trajectory"]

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


@dataclass(frozen=True)
class StateShard:
    """One shard of a sharded store's states: its folder and its rows ``[offset, offset + rows)``."""

    path: str
    offset: int
    rows: int


@dataclass(frozen=True)
class CorpusInfo:
    """The corpus a dataset was built from (``path`` None and format ``arrays`` for one made from arrays)."""

    path: str | None
    name: str | None
    format: str | None
    dialogs: int | None


@dataclass(frozen=True)
class Counts:
    """Rows, trajectories, state width and sessions of the store."""

    tuples: int
    trajectories: int
    state_dim: int
    sessions: tuple[str, ...]


@dataclass(frozen=True)
class Manifest:
    """Everything ``manifest.json`` says; written last, so that its presence means a finished store."""

    config: Mapping[str, Any] | None
    """``DatasetConfig.to_dict()`` of the build (None, or only some tables, for a dataset made from arrays)"""
    config_hash: str | None
    """``DatasetConfig.hash()`` (None: no config made the arrays)"""
    corpus_fingerprint: str | None
    feature_config_hash: str | None
    """the hash of the feature config that made the states (None: features of someone else's)"""
    corpus: CorpusInfo
    versions: Mapping[str, str]
    counts: Counts
    trajectories: tuple[Trajectory, ...]
    missing_ce_kinds: Mapping[str, int] = field(default_factory=dict)
    """per CE kind the reward counts, the dialogs that have none of it"""
    problems: tuple[Problem, ...] = ()
    shards: tuple[StateShard, ...] | None = None
    """the state shards of a sharded store (None: one ``states.npy``)"""
    format: str = FORMAT
    version: int = VERSION

    @property
    def identity(self) -> dict[str, str | None]:
        """What a dataset is built from: the config hash and the corpus fingerprint (a build's ``build.json``)."""
        return {"config_hash": self.config_hash, "corpus_fingerprint": self.corpus_fingerprint}

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of ``manifest.json``."""
        out: dict[str, Any] = {
            "format": self.format,
            "version": self.version,
            **self.identity,
            "config": None if self.config is None else dict(self.config),
            "feature_config_hash": self.feature_config_hash,
            "corpus": dataclasses.asdict(self.corpus),
            "versions": dict(self.versions),
            "counts": {**dataclasses.asdict(self.counts), "sessions": list(self.counts.sessions)},
            "missing_ce_kinds": dict(self.missing_ce_kinds),
            "problems": [dataclasses.asdict(p) for p in self.problems],
            "trajectories": [dataclasses.asdict(t) for t in self.trajectories],
        }
        if self.shards is not None:
            out["shards"] = [dataclasses.asdict(s) for s in self.shards]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, where: Path | str = "manifest.json") -> Manifest:
        """The manifest of ``data`` (a parsed ``manifest.json``), checked; a CheckpointError naming ``where``."""
        if data.get("format") != FORMAT:
            raise CheckpointError(f"{where}: format {data.get('format')!r}, expected {FORMAT!r}")
        if data.get("version") != VERSION:
            raise CheckpointError(f"{where}: version {data.get('version')!r}; this toolkit reads version {VERSION}")
        try:
            trajectories = tuple(Trajectory(**t) for t in data["trajectories"])
            n = data["counts"]["tuples"]
            dim = data["counts"]["state_dim"]
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(
                f"{where}: expected trajectories and counts (tuples, state_dim) in the manifest, "
                f"found {type(exc).__name__}: {exc}"
            ) from None
        if not all(_count(v) for v in (n, dim)):
            raise CheckpointError(f"{where}: expected counts.tuples and state_dim >= 0, found {n!r}, {dim!r}")
        _check_trajectories(where, trajectories, n)
        _check_fields(where, data)
        counts = data["counts"]
        corpus = data.get("corpus", {})
        shards = data.get("shards")
        if shards is not None and not (isinstance(shards, list) and shards and all(_is_shard(e) for e in shards)):
            raise CheckpointError(f"{where}: expected shards, a list of {{path, offset, rows}}, found {shards!r:.80}")
        return cls(
            config=data.get("config"),
            config_hash=data.get("config_hash"),
            corpus_fingerprint=data.get("corpus_fingerprint"),
            feature_config_hash=data.get("feature_config_hash"),
            corpus=CorpusInfo(*(corpus.get(k) for k in ("path", "name", "format", "dialogs"))),
            versions=dict(data.get("versions") or {}),
            counts=Counts(n, counts.get("trajectories", len(trajectories)), dim, tuple(counts.get("sessions", ()))),
            trajectories=trajectories,
            missing_ce_kinds=dict(data.get("missing_ce_kinds") or {}),
            problems=tuple(
                Problem(p["where"], p.get("message", ""), p.get("severity", "error")) for p in data.get("problems", [])
            ),
            shards=None if shards is None else tuple(StateShard(e["path"], e["offset"], e["rows"]) for e in shards),
        )


def _count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_shard(entry: object) -> bool:
    """A manifest entry of a state shard: a path and non-negative integer offset and rows."""
    return (
        isinstance(entry, dict)
        and isinstance(entry.get("path"), str)
        and all(_count(entry.get(k)) for k in ("offset", "rows"))
        and entry["rows"] >= 1
    )


def _check_fields(where: Path | str, manifest: Mapping[str, Any]) -> None:
    """The manifest's descriptive fields have the types their readers (info, export) expect."""
    kinds = manifest.get("missing_ce_kinds", {})
    config = manifest.get("config")
    problems = manifest.get("problems", [])
    optional_text = ("config_hash", "corpus_fingerprint", "feature_config_hash")
    checks = {
        **{k: manifest.get(k) is None or isinstance(manifest.get(k), str) for k in optional_text},
        "corpus": isinstance(manifest.get("corpus", {}), dict),
        "versions": isinstance(manifest.get("versions", {}), dict),
        "counts.sessions": isinstance(manifest["counts"].get("sessions", []), list),
        "config": config is None
        or (
            isinstance(config, dict)
            and all(isinstance(config.get(k, {}), dict) for k in ("features", "reward", "kinds", "store"))
        ),
        "missing_ce_kinds": isinstance(kinds, dict) and all(isinstance(v, int) for v in kinds.values()),
        "problems": isinstance(problems, list)
        and all(isinstance(p, dict) and isinstance(p.get("where"), str) for p in problems),
    }
    wrong = [k for k, ok in checks.items() if not ok]
    if wrong:
        raise CheckpointError(f"{where}: expected {', '.join(wrong)} of the manifest's types, found other values")


def _check_trajectories(where: Path | str, trajectories: tuple[Trajectory, ...], rows: int) -> None:
    """Each manifest entry typed as :class:`Trajectory` says, its rows inside the ``rows`` of the arrays."""
    for k, t in enumerate(trajectories):
        ints = (t.index, t.offset, t.length, t.first_step)
        typed = all(isinstance(v, int) and not isinstance(v, bool) for v in ints) and all(
            isinstance(v, str) for v in (t.dialog, t.session, t.environment, t.agent)
        )
        if not (typed and isinstance(t.step_s, int | float) and not isinstance(t.step_s, bool) and t.step_s > 0):
            raise CheckpointError(f"{where}: trajectory {k}: expected the types of a Trajectory, found {t}")
        if t.index != k or t.offset < 0 or t.length < 2 or t.first_step < 0 or t.offset + t.length > rows:
            raise CheckpointError(
                f"{where}: trajectory {k}: expected index {k}, offset >= 0, length >= 2 and rows inside the "
                f"{rows} of the arrays, found index {t.index}, offset {t.offset}, length {t.length}"
            )
