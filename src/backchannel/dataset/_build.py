"""Building the batch: every dialog seen from both roles, as states, actions and rewards on disk.

``build_dataset(corpus, out)`` reads the corpus, and for every dialog x role (one speaker the
environment, the other the agent) extracts the environment speaker's states, the agent's laughs as
actions and the connection events of both as the reward. Each trajectory is computed by a worker
process and committed atomically as a shard; when all are there they are joined into memory-mapped
arrays and the manifest is written last. A build killed at any point resumes from its shards and
ends byte-identical to an uninterrupted one; the output does not depend on the worker count.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

from backchannel._io import atomic_path, remove_temporaries
from backchannel._records import read_toml
from backchannel._version import __version__
from backchannel._workers import default_workers, in_parallel, worker_pool
from backchannel.actions import CORPUS_EVENT, ActionsConfig, logged_actions
from backchannel.config import FeatureConfig, config_hash
from backchannel.corpus import Corpus, Dialog, Problem, read_corpus
from backchannel.dataset._manifest import CorpusInfo, StateShard, Trajectory
from backchannel.dataset._reward import (
    RewardConfig,
    actions_of,
    agent_speaking,
    ce_per_step,
    connection_events,
    events_per_step,
    pace,
)
from backchannel.dataset._store import SHARDS, STATE_SHARDS, StoreConfig, check_store_folder, read_marker, remove_store
from backchannel.dataset._writer import StoreWriter, write_json, write_npz
from backchannel.errors import BackchannelError, DataError, ParameterError, field_error_if
from backchannel.features import extract_states

__all__ = ["DatasetConfig", "build_dataset", "corpus_fingerprint", "missing_kinds"]

_T = TypeVar("_T")


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that decides a dataset's numbers: features, reward, folds."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    folds: Literal["session", "speaker"] = "session"
    """leave one session out (IEMOCAP: 5 folds, 4:1), or leave one speaker out"""
    kinds: ActionsConfig = field(default_factory=ActionsConfig)
    """the agent's backchannel kinds (``[kinds] actions = ["laugh"]``, the default, is the paper's action)"""
    store: StoreConfig = field(default_factory=StoreConfig)
    """the states' layout on disk (``[store] shard_rows``, ``states = "float16"``); one float32 file by default"""

    def __post_init__(self) -> None:
        field_error_if(self.folds not in ("session", "speaker"), self, "folds", "must be session|speaker")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; ``kinds`` only when it is more than laughs, so a laugh dataset keeps its identity
        (its hash, the caches keyed by it) from before there were kinds."""
        out = {"features": self.features.to_dict(), "reward": self.reward.to_dict(), "folds": self.folds}
        if self.kinds != ActionsConfig():
            out["kinds"] = self.kinds.to_dict()
        if self.store != StoreConfig():  # likewise: the default layout keeps the hash of before there were layouts
            out["store"] = self.store.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DatasetConfig:
        """Rebuild from :meth:`to_dict` output (or a TOML file); unknown keys and wrong types are refused.

        Errors name the table and key, e.g. ``[reward]: RewardConfig.window_s='ten': expected a number``.
        """
        unknown = sorted(set(data) - {"features", "reward", "folds", "kinds", "store"})
        if unknown:
            raise ParameterError(
                f"unknown key(s) {', '.join(unknown)}; expected [features], [reward], [kinds], [store], folds"
            )
        kinds = data.get("reward", {}).get("kinds", []) if isinstance(data.get("reward"), dict) else []
        if not isinstance(kinds, list | tuple):  # RewardConfig.from_dict would take a string for its letters
            raise ParameterError(
                f"[reward]: RewardConfig.kinds={kinds!r}: expected a list of str, found {type(kinds).__name__}"
            )
        features = _table(data, "features", FeatureConfig.from_dict)
        reward = _table(data, "reward", RewardConfig.from_dict)
        folds = data.get("folds", "session")
        if folds not in ("session", "speaker"):
            raise ParameterError(f"folds={folds!r}: expected session|speaker")
        kinds_config = _table(data, "kinds", ActionsConfig.from_dict)
        store = _table(data, "store", StoreConfig.from_dict)
        return cls(features=features, reward=reward, folds=folds, kinds=kinds_config, store=store)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> DatasetConfig:
        """From a TOML file (``dataset build --config``); errors name the file."""
        return read_toml(cls, path, cls.from_dict)

    def hash(self) -> str:
        """Hash of the content (16 hex digits)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def _table(data: dict[str, Any], name: str, build: Callable[[dict[str, Any]], _T]) -> _T:
    """The config of table ``[name]`` of ``data`` (defaults when absent); errors name the table."""
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise ParameterError(f"[{name}] must be a table, found {type(table).__name__} {table!r}")
    try:
        return build(table)
    except (TypeError, ParameterError) as exc:
        raise ParameterError(f"[{name}]: {exc}") from None


def corpus_fingerprint(corpus: Corpus) -> str:
    """A hash of what the corpus holds: dialogs, speakers, events, and each audio file's size and edges.

    Reading every sample would cost as much as the build; the size and the first and last 64 KiB of
    each file catch any re-recording or truncation, and the events are hashed whole.
    """
    h = hashlib.sha256()
    seen: set[Path] = set()
    for d in sorted(corpus.dialogs, key=lambda d: d.id):
        h.update(f"{d.id}|{d.session}".encode())
        for s in d.speakers:
            h.update(f"|{s.id}|{s.audio.path.name}|{s.audio.channel}".encode())
            for e in s.events:
                h.update(f"{e.kind},{e.start:.6f},{e.end:.6f};".encode())
            if s.audio.path not in seen:
                seen.add(s.audio.path)
                size = s.audio.path.stat().st_size
                h.update(str(size).encode())
                with s.audio.path.open("rb") as f:
                    h.update(f.read(65536))
                    f.seek(max(0, size - 65536))
                    h.update(f.read(65536))
    return h.hexdigest()[:16]


def missing_kinds(corpus: Corpus, reward: RewardConfig) -> dict[str, int]:
    """For each CE kind the reward asks for, how many dialogs have none of it."""
    counts = dict.fromkeys(reward.kinds, 0)
    for d in corpus.dialogs:
        a, b = d.speakers
        for kind in reward.kinds:
            if kind == "mutual_gaze":
                present = bool(a.of("gaze")) and bool(b.of("gaze"))
            elif kind == "adjacency_pair":
                present = bool(a.of("utterance")) and bool(b.of("utterance"))
            else:
                present = bool(a.of(kind)) or bool(b.of(kind))  # type: ignore[arg-type]
            counts[kind] += not present
    return {k: v for k, v in counts.items() if v}


def _trajectory(dialog: Dialog, environment: str, agent: str, config_json: str, shard: str) -> dict[str, Any]:
    """Worker: one dialog from one role, written as a shard. Returns its summary (or its problem)."""
    config = DatasetConfig.from_dict(json.loads(config_json))
    f = config.features
    source = dialog.speaker(environment).audio
    try:
        audio = source.read(sample_rate=f.sample_rate)
    except BackchannelError as exc:
        return {"where": str(source.path), "problem": f"{dialog.id} ({environment} as user): {exc}; trajectory skipped"}
    n_steps = audio.shape[0] // f.hop_length
    first = f.window_frames - 1
    if n_steps <= first + 1:
        return {
            "problem": f"{dialog.id} ({environment} as user): {audio.shape[0] / f.sample_rate:.2f} s of audio, "
            f"shorter than the {f.window_frames * f.step_seconds:.2f} s a state needs; trajectory skipped"
        }
    states = extract_states(audio, config=f, where=f"{dialog.id}/{environment}")
    events = connection_events(dialog, environment=environment, agent=agent, config=config.reward)
    ce = ce_per_step(events, step_s=f.step_seconds, n_steps=n_steps)
    rewards = pace(ce, step_s=f.step_seconds, config=config.reward)[first:]
    speaking = agent_speaking(dialog.speaker(agent), n_steps=n_steps, step_s=f.step_seconds)
    if config.kinds.multi:
        bouts = {k: [(e.start, e.end) for e in dialog.speaker(agent).of(CORPUS_EVENT[k])] for k in config.kinds.actions}
        actions = logged_actions(bouts, speaking, config=config.kinds, n_steps=n_steps, step_s=f.step_seconds)[first:]
    else:
        actions = actions_of(dialog.speaker(agent), n_steps=n_steps, step_s=f.step_seconds)[first:]
    kinds = events_per_step(
        dialog, environment=environment, agent=agent, step_s=f.step_seconds, n_steps=n_steps, config=config.reward
    )[first:]
    stored = states.astype(np.float16) if config.store.states == "float16" else states  # rounded once, here
    s64 = stored.astype(np.float64)  # the normalisation of the values the store holds
    write_npz(
        Path(shard),
        states=stored,
        actions=actions,
        rewards=rewards,
        events=kinds,
        speaking=speaking[first:].astype(np.uint8),
        sum=s64.sum(axis=0),
        sumsq=(s64 * s64).sum(axis=0),
        ce=np.array([len(v) for v in events.values()]),
    )
    return {"length": int(states.shape[0]), "first_step": first}


def _write_state_shards(
    root: Path, pieces: list[str], trajectories: list[Trajectory], store: StoreConfig, dim: int, *, n_workers: int
) -> list[StateShard]:
    """The states of the joined trajectories as shards of whole trajectories, each at most
    ``store.shard_rows`` rows; written side by side (each shard one piece of the pool); their manifest entries.
    """
    assert store.shard_rows is not None
    groups: list[list[int]] = []
    rows = 0
    for k, t in enumerate(trajectories):
        if not groups or (rows and rows + t.length > store.shard_rows):
            groups.append([])
            rows = 0
        groups[-1].append(k)
        rows += t.length
    folder = root / STATE_SHARDS
    shutil.rmtree(folder, ignore_errors=True)  # a killed join's: shards are redone from the pieces
    folder.mkdir()
    entries = [
        StateShard(
            f"{STATE_SHARDS}/{g:05d}", trajectories[members[0]].offset, sum(trajectories[k].length for k in members)
        )
        for g, members in enumerate(groups)
    ]
    jobs = [
        (str(root / e.path), [pieces[k] for k in members], e.rows, dim, store.states)
        for e, members in zip(entries, groups, strict=True)
    ]
    n = max(1, min(n_workers, len(jobs)))
    if not in_parallel(n):
        for job in jobs:
            _write_state_shard(*job)
    else:
        with worker_pool(n, "fork") as pool:
            for future in [pool.submit(_write_state_shard, *job) for job in jobs]:
                future.result()
    return entries


def _write_state_shard(out: str, pieces: list[str], rows: int, dim: int, dtype: str) -> None:
    """Worker: the states of ``pieces`` (trajectory npz files), in order, as ``out/states.npy`` of ``dtype``."""
    Path(out).mkdir(exist_ok=True)
    with atomic_path(Path(out) / "states.npy") as tmp:
        states = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.dtype(dtype), shape=(rows, dim))
        at = 0
        for piece in pieces:
            with np.load(piece) as data:
                block = data["states"]
                states[at : at + len(block)] = block
                at += len(block)
        states.flush()
        del states


def _plan(corpus: Corpus) -> list[dict[str, Any]]:
    plan = []
    for d in sorted(corpus.dialogs, key=lambda d: d.id):
        a, b = d.speakers
        for env, agent in ((a.id, b.id), (b.id, a.id)):
            plan.append({"dialog": d.id, "session": d.session, "environment": env, "agent": agent})
    return plan


def build_dataset(
    corpus: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    config: DatasetConfig | None = None,
    workers: int | None = None,
    strict: bool = False,
    force: bool = False,
    progress: bool = False,
    warn: Callable[[str], None] | None = None,
) -> Path:
    """Build (or resume, or confirm) the dataset of ``corpus`` at ``out``; see the module docstring.

    A dataset (or an unfinished build) of another config or corpus at ``out`` is refused, naming what
    changed, unless ``force``. ``strict`` turns corpus problems and missing CE kinds into errors.
    """
    config = config or DatasetConfig()
    warn = warn or (lambda message: print(message, file=sys.stderr))
    root = Path(out)
    check_store_folder(root)  # before any work: a dataset is only ever written into a folder of its own
    source = read_corpus(Path(corpus), strict=strict)
    plan = _plan(source)
    if not plan:
        raise DataError(f"{corpus}: no readable dialogs to build a dataset from")
    held_out = {p["session" if config.folds == "session" else "environment"] for p in plan}
    if len(held_out) < 2 and not source.problems:  # the corpus itself, not what reading it dropped: no fold can exist
        by = "session" if config.folds == "session" else "speaker"
        raise DataError(
            f"{corpus}: one {by} ({', '.join(sorted(held_out))}); leave-one-{by}-out folds need at least two"
            + ('; build with folds = "speaker" to leave one speaker out instead' if by == "session" else "")
        )
    lacking = missing_kinds(source, config.reward)
    if lacking:
        message = "the reward counts connection events that dialogs lack: " + ", ".join(
            f"{k} (missing in {v} of {len(source)} dialogs)" for k, v in lacking.items()
        )
        if strict:
            raise DataError(f"{corpus}: {message}")
        warn(f"warning: {corpus}: {message}")
    identity = {"config_hash": config.hash(), "corpus_fingerprint": corpus_fingerprint(source)}
    if _built_before(root, identity, force=force):
        return root
    created = _start_build(root, identity, force=force)
    summaries = _build_shards(root, source, plan, config, workers=workers, progress=progress)
    dropped = _dropped(plan, summaries, warn)
    kept = [i for i in range(len(plan)) if "length" in summaries[i]]
    if not kept:  # nothing to resume either: leave no partial output behind
        remove_store(root)
        if created and not any(root.iterdir()):
            root.rmdir()
        raise DataError(
            f"{corpus}: every trajectory failed ({len(plan)}); nothing to build. The first: {dropped[0].message}"
        )
    described = {
        "corpus": CorpusInfo(str(corpus), source.name, source.format, len(source)),
        **identity,
        "missing_ce_kinds": lacking,
        "problems": source.all_problems() + dropped,
    }
    _join(
        root, [{**plan[i], **summaries[i], "piece": _shard(root, i)} for i in kept], config, described, workers=workers
    )
    shutil.rmtree(root / SHARDS, ignore_errors=True)
    return root


def _shard(root: Path, i: int) -> str:
    """The shard (npz) of trajectory ``i`` of the plan; its summary is the same name in ``.json``."""
    return str(root / SHARDS / f"{i:05d}.npz")


def _built_before(root: Path, identity: dict[str, str], *, force: bool) -> bool:
    """Whether ``root`` already holds this dataset; a dataset or an unfinished build of other inputs is
    refused (unless ``force``)."""
    for marker in (root / "manifest.json", root / SHARDS / "build.json"):
        if marker.exists() and not force:
            old = read_marker(marker)
            changed = [k for k in identity if old.get(k) != identity[k]]
            if changed:
                what = " and ".join("the config" if k == "config_hash" else "the corpus" for k in changed)
                raise DataError(
                    f"{root}: built from another {what.replace('the ', '')} ({what} changed); pass --force to rebuild"
                )
            if marker.name == "manifest.json":
                shutil.rmtree(root / SHARDS, ignore_errors=True)  # a build killed after its manifest
                return True
    return False


def _start_build(root: Path, identity: dict[str, str], *, force: bool) -> bool:
    """Make (or clean, to resume) the build's folders and mark them with ``identity``; whether ``root`` is new."""
    if force:
        remove_store(root)  # only a dataset's own files; a folder that is not a dataset was refused before
    created = not root.exists()
    (root / SHARDS).mkdir(parents=True, exist_ok=True)
    for folder in (root, root / SHARDS):  # what a killed build left half-written (it is the store's only writer)
        remove_temporaries(folder)
    write_json(root / SHARDS / "build.json", identity)
    return created


def _build_shards(
    root: Path,
    source: Corpus,
    plan: list[dict[str, Any]],
    config: DatasetConfig,
    *,
    workers: int | None,
    progress: bool,
) -> dict[int, dict[str, Any]]:
    """Every trajectory of ``plan`` as a shard (those a killed build committed are kept); their summaries."""
    summaries: dict[int, dict[str, Any]] = {}
    todo = []
    for i in range(len(plan)):
        done = root / SHARDS / f"{i:05d}.json"
        if done.exists():
            summaries[i] = json.loads(done.read_text())
        else:
            todo.append(i)
    from tqdm import tqdm

    bar = tqdm(total=len(plan), initial=len(plan) - len(todo), unit="trajectory", disable=not progress)

    def finish(i: int, summary: dict[str, Any]) -> None:
        summaries[i] = summary
        write_json(root / SHARDS / f"{i:05d}.json", summary)  # the shard is committed before this
        bar.update(1)

    dialogs = {d.id: d for d in source.dialogs}
    config_json = json.dumps(config.to_dict())
    n_workers = max(1, min(workers or default_workers(), len(todo) or 1))
    args = [
        (dialogs[plan[i]["dialog"]], plan[i]["environment"], plan[i]["agent"], config_json, _shard(root, i))
        for i in todo
    ]
    if not in_parallel(n_workers) or not todo:
        for i, a in zip(todo, args, strict=True):
            finish(i, _trajectory(*a))
    else:
        with worker_pool(n_workers, "fork") as pool:
            futures = {pool.submit(_trajectory, *a): i for i, a in zip(todo, args, strict=True)}
            for future in as_completed(futures):
                finish(futures[future], future.result())
    bar.close()
    return summaries


def _dropped(
    plan: list[dict[str, Any]], summaries: dict[int, dict[str, Any]], warn: Callable[[str], None]
) -> list[Problem]:
    """The trajectories that failed, in plan order, each warned about."""
    problems = []
    for i in range(len(plan)):
        if "problem" in summaries[i]:
            problems.append(Problem(summaries[i].get("where", plan[i]["dialog"]), summaries[i]["problem"], "error"))
            warn(f"warning: {summaries[i]['problem']}")
    return problems


def _join(
    root: Path, kept: list[dict[str, Any]], config: DatasetConfig, described: dict[str, Any], *, workers: int | None
) -> None:
    """The shards of the ``kept`` trajectories (plan entries with their summaries), in order, as the store."""
    total = sum(int(t["length"]) for t in kept)
    dim = config.features.n_state_features
    sharded = config.store.shard_rows is not None
    # a killed join is redone from the shards; the manifest, written last, says the store is finished
    with StoreWriter(root, rows=total, dim=dim, states=None if sharded else config.store.states) as writer:
        for t in kept:
            with np.load(t["piece"]) as data:
                where = {k: t[k] for k in ("dialog", "session", "environment", "agent")}
                writer.add(
                    {**where, "first_step": int(t["first_step"]), "step_s": config.features.step_seconds},
                    {name: data[name] for name in data.files if name in writer.shapes},
                    sums=(data["sum"].copy(), data["sumsq"].copy(), int(t["length"])),
                )
    shards = None
    if sharded:
        pieces = [t["piece"] for t in kept]
        n_workers = max(1, workers or default_workers())
        shards = _write_state_shards(root, pieces, writer.trajectories, config.store, dim, n_workers=n_workers)
    writer.finish(
        folds=config.folds,
        config=config.to_dict(),
        feature_config_hash=config_hash(config.features),
        versions=_versions(),
        shards=shards,
        **described,
    )


def _versions() -> dict[str, str]:
    """The versions of the packages that decide a dataset's numbers."""
    import importlib.metadata as md

    versions = {"backchannel": __version__}
    for package in ("numpy", "scipy", "numba", "soundfile", "soxr"):
        try:
            versions[package] = md.version(package)
        except md.PackageNotFoundError:
            pass
    return versions
