"""Building the batch: every dialog seen from both roles, as states, actions and rewards on disk.

``build_dataset(corpus, out)`` reads the corpus, and for every dialog x role (one speaker the
environment, the other the agent) extracts the environment speaker's states, the agent's laughs as
actions and the connection events of both as the reward. Each trajectory is computed by a worker
process and committed atomically as a shard; when all are there they are joined into memory-mapped
arrays and the manifest is written last. A build killed at any point resumes from its shards and
ends byte-identical to an uninterrupted one; the output does not depend on the worker count.
"""

from __future__ import annotations

import contextlib
import dataclasses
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

from backchannel._io import atomic_binary, atomic_path, atomic_write_text, remove_temporaries
from backchannel._version import __version__
from backchannel._workers import default_workers, in_parallel, worker_pool
from backchannel.actions import CORPUS_EVENT, ActionsConfig, logged_actions
from backchannel.config import FeatureConfig, config_hash
from backchannel.corpus import Corpus, Dialog, Problem, read_corpus
from backchannel.dataset._reward import (
    RewardConfig,
    actions_of,
    agent_speaking,
    ce_per_step,
    connection_events,
    events_per_step,
    pace,
)
from backchannel.dataset._store import (
    FORMAT,
    SHARDS,
    STATE_SHARDS,
    VERSION,
    StoreConfig,
    check_store_folder,
    read_marker,
    remove_store,
)
from backchannel.errors import BackchannelError, DataError, ParameterError
from backchannel.features import extract_states
from backchannel.reward import CE_KINDS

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
        if self.folds not in ("session", "speaker"):
            raise ParameterError(f"DatasetConfig.folds={self.folds!r} must be session|speaker")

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


def _write_npz(path: Path, **arrays: np.ndarray) -> None:
    """``arrays`` as an uncompressed ``.npz`` at ``path``, atomically."""
    with atomic_binary(path) as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]


def _write_json(path: Path, data: Any) -> None:
    """``data`` as the store's JSON (indented, keys sorted) at ``path``, atomically."""
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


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
    _write_npz(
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
    root: Path,
    pieces: list[str],
    trajectories: list[dict[str, Any]],
    store: StoreConfig,
    dim: int,
    *,
    n_workers: int,
) -> list[dict[str, Any]]:
    """The states of the joined trajectories as shards of whole trajectories, each at most
    ``store.shard_rows`` rows; written side by side (each shard one piece of the pool); their manifest entries.
    """
    assert store.shard_rows is not None
    groups: list[list[int]] = []
    rows = 0
    for k, t in enumerate(trajectories):
        if not groups or (rows and rows + t["length"] > store.shard_rows):
            groups.append([])
            rows = 0
        groups[-1].append(k)
        rows += t["length"]
    folder = root / STATE_SHARDS
    shutil.rmtree(folder, ignore_errors=True)  # a killed join's: shards are redone from the pieces
    folder.mkdir()
    entries = [
        {
            "path": f"{STATE_SHARDS}/{g:05d}",
            "offset": trajectories[members[0]]["offset"],
            "rows": sum(trajectories[k]["length"] for k in members),
        }
        for g, members in enumerate(groups)
    ]
    jobs = [
        (str(root / e["path"]), [pieces[k] for k in members], e["rows"], dim, store.states)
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


def _folds(kind: str, plan: list[dict[str, Any]]) -> list[dict[str, Any]]:
    key = "session" if kind == "session" else "environment"
    groups = sorted({p[key] for p in plan})
    folds = []
    for g in groups:
        test = [i for i, p in enumerate(plan) if p[key] == g]
        train = [i for i, p in enumerate(plan) if p[key] != g]
        folds.append({"held_out": g, "by": kind, "train": train, "test": test})
    return folds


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
    problems: list[Problem] = source.all_problems()
    lacking = missing_kinds(source, config.reward)
    if lacking:
        message = "the reward counts connection events that dialogs lack: " + ", ".join(
            f"{k} (missing in {v} of {len(source)} dialogs)" for k, v in lacking.items()
        )
        if strict:
            raise DataError(f"{corpus}: {message}")
        warn(f"warning: {corpus}: {message}")
    plan = _plan(source)
    if not plan:
        raise DataError(f"{corpus}: no readable dialogs to build a dataset from")
    identity = {"config_hash": config.hash(), "corpus_fingerprint": corpus_fingerprint(source)}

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
                return root  # already built from the same inputs
    if force:
        remove_store(root)  # only a dataset's own files; a folder that is not a dataset was refused above
    created = not root.exists()
    (root / SHARDS).mkdir(parents=True, exist_ok=True)
    for folder in (root, root / SHARDS):  # what a killed build left half-written (it is the store's only writer)
        remove_temporaries(folder)
    _write_json(root / SHARDS / "build.json", identity)

    dialogs = {d.id: d for d in source.dialogs}
    config_json = json.dumps(config.to_dict())
    shard = [str(root / SHARDS / f"{i:05d}.npz") for i in range(len(plan))]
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
        _write_json(root / SHARDS / f"{i:05d}.json", summary)  # the shard is committed before this
        bar.update(1)

    n_workers = max(1, min(workers or default_workers(), len(todo) or 1))
    args = [(dialogs[plan[i]["dialog"]], plan[i]["environment"], plan[i]["agent"], config_json, shard[i]) for i in todo]
    if not in_parallel(n_workers) or not todo:
        for i, a in zip(todo, args, strict=True):
            finish(i, _trajectory(*a))
    else:
        with worker_pool(n_workers, "fork") as pool:
            futures = {pool.submit(_trajectory, *a): i for i, a in zip(todo, args, strict=True)}
            for future in as_completed(futures):
                finish(futures[future], future.result())
    bar.close()

    # join the shards (in plan order) into memory-mapped arrays, then the manifest
    kept = [i for i in range(len(plan)) if "length" in summaries[i]]
    for i in range(len(plan)):
        if "problem" in summaries[i]:
            problems.append(Problem(summaries[i].get("where", plan[i]["dialog"]), summaries[i]["problem"], "error"))
            warn(f"warning: {summaries[i]['problem']}")
    if not kept:  # nothing to resume either: leave no partial output behind
        remove_store(root)
        if created and not any(root.iterdir()):
            root.rmdir()
        first = next(summaries[i]["problem"] for i in range(len(plan)))
        raise DataError(f"{corpus}: every trajectory failed ({len(plan)}); nothing to build. The first: {first}")
    total = sum(summaries[i]["length"] for i in kept)
    dim = config.features.n_state_features
    states_dtype = np.float16 if config.store.states == "float16" else np.float32
    sharded = config.store.shard_rows is not None
    shapes = {
        **({} if sharded else {"states": (states_dtype, (total, dim))}),
        "actions": (np.uint8, (total,)),
        "rewards": (np.float32, (total,)),
        "events": (np.uint8, (total, len(CE_KINDS), 2)),
        "speaking": (np.uint8, (total,)),
    }
    trajectories = []
    sums = {}
    offset = 0
    # each array filled in place as a memory map of a temporary, all four renamed in once complete (a
    # killed join is redone from the shards; the manifest, written last, says the store is finished)
    with contextlib.ExitStack() as stack:
        arrays = {
            name: np.lib.format.open_memmap(
                stack.enter_context(atomic_path(root / f"{name}.npy")), mode="w+", dtype=dtype, shape=shape
            )
            for name, (dtype, shape) in shapes.items()
        }
        for new_index, i in enumerate(kept):
            with np.load(shard[i]) as data:
                n = int(summaries[i]["length"])
                for name in arrays:
                    if name in data:  # a shard from before the agent's speech was kept has none
                        arrays[name][offset : offset + n] = data[name]
                sums[new_index] = (data["sum"].copy(), data["sumsq"].copy(), n)
            p = plan[i]
            trajectories.append(
                {
                    "index": new_index,
                    "dialog": p["dialog"],
                    "session": p["session"],
                    "environment": p["environment"],
                    "agent": p["agent"],
                    "offset": offset,
                    "length": n,
                    "first_step": int(summaries[i]["first_step"]),
                    "step_s": config.features.step_seconds,
                }
            )
            offset += n
        for name in arrays:
            arrays[name].flush()
        arrays.clear()  # the maps closed before their files are renamed

    shards = (
        _write_state_shards(
            root,
            [shard[i] for i in kept],
            trajectories,
            config.store,
            dim,
            n_workers=max(1, workers or default_workers()),
        )
        if sharded
        else None
    )
    folds = _folds(config.folds, trajectories)
    stats = {}
    for k, fold in enumerate(folds):
        # one session only: no training split, so the statistics of everything (nothing to leak into), as
        # dataset_from_arrays does; a sum over nothing would store a scalar where (209,) belongs
        members = fold["train"] or range(len(trajectories))
        s = sum(sums[i][0] for i in members)
        ss = sum(sums[i][1] for i in members)
        count = sum(sums[i][2] for i in members)
        mean = s / max(count, 1)
        var = np.maximum(ss / max(count, 1) - mean * mean, 0.0)
        stats[f"mean_{k}"] = mean
        stats[f"std_{k}"] = np.maximum(np.sqrt(var), 1e-6)
    _write_json(root / "folds.json", folds)
    _write_npz(root / "normalization.npz", **stats)

    import importlib.metadata as md

    versions = {"backchannel": __version__}
    for package in ("numpy", "scipy", "numba", "soundfile", "soxr"):
        try:
            versions[package] = md.version(package)
        except md.PackageNotFoundError:
            pass
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        **identity,
        "config": config.to_dict(),
        "feature_config_hash": config_hash(config.features),
        "corpus": {"path": str(corpus), "name": source.name, "format": source.format, "dialogs": len(source)},
        "versions": versions,
        "counts": {
            "tuples": total,
            "trajectories": len(trajectories),
            "state_dim": dim,
            "sessions": sorted({t["session"] for t in trajectories}),
        },
        "missing_ce_kinds": lacking,
        "problems": [dataclasses.asdict(p) for p in problems],
        "trajectories": trajectories,
        **({} if shards is None else {"shards": shards}),
    }
    _write_json(root / "manifest.json", manifest)
    shutil.rmtree(root / SHARDS, ignore_errors=True)
    return root
