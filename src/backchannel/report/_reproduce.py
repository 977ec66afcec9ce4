"""``backchannel reproduce``: the experiments, resumable, written as one report.

Each experiment of the config (:meth:`ReproduceConfig.plan`: the paper's, of laughs, and the one of
several kinds) runs the same stages in ``REPORT/work/<its folder>``: simulate its world (or read a
corpus of one's own) -> build its datasets -> train every run on each (per fold, those of one
architecture stacked as one model: :func:`~backchannel.learn.train_many`) -> evaluate every fold of
each dataset (ground truth on the simulated world; several kinds: the laugh-only policies and the oracles
replayed beside, then the selected policy deployed) -> the report (``report.md``, ``index.html``, PNGs).
Every stage leaves a finished marker; a rerun skips what is finished and resumes a killed training run
from its checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from backchannel._io import atomic_write_text, remove_temporaries
from backchannel._workers import default_workers, in_parallel, worker_pool
from backchannel.config import config_from_dict
from backchannel.dataset import Dataset, build_dataset
from backchannel.errors import BackchannelError, CheckpointError, ParameterError
from backchannel.evaluate import EvaluateConfig, evaluate_runs, load_results
from backchannel.learn import train_many
from backchannel.report._baselines import baselines, deploy_picks
from backchannel.report._experiment import MODELS, Experiment, ReproduceConfig, RunSpec
from backchannel.report._render import render_report
from backchannel.sim import simulate_corpus, simulated_corpus_complete

__all__ = ["MODELS", "ReproduceConfig", "RunSpec", "reproduce"]


def _marker(path: Path, content: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(content, indent=1, sort_keys=True) + "\n")


@dataclass(frozen=True)
class _Context:
    clock: _Clock
    workers: int
    log: Callable[[str], None]
    progress: bool


def reproduce(
    out: str | os.PathLike[str],
    *,
    corpus: str = "sim",
    config: ReproduceConfig | None = None,
    log: Callable[[str], None] = lambda message: None,
    progress: bool = False,
    workers: int | None = None,
) -> Path:
    """Run (or resume) the experiments of ``config`` into ``out``; returns the path of ``out/index.html``.

    ``workers`` processes (None: every core) share the independent work: the corpus's dialogs, the
    training's stacks and lone runs, the evaluations, the truth's replays. The report does not depend on
    the number.
    """
    c = config or ReproduceConfig.full()
    plan = c.plan(corpus)  # a bad choice is refused before any work
    root = Path(out)
    work = root / "work"
    _claim(work, corpus, c, plan)
    atomic_write_text(work / "reproduce.toml", c.to_toml())  # what the report's command reads back
    ctx = _Context(_Clock(work / "timings.json"), workers or default_workers(), log, progress)
    for e in plan:
        home = work / e.folder
        datasets = _build(e, home, _simulate(e, home, corpus, ctx), ctx)
        _train(e, home, datasets, ctx)
        _evaluate(e, home, datasets, ctx)
    ctx.clock.invocation_done()
    log("writing the report")
    index = render_report(root)
    log(f"timings (work/timings.json): {ctx.clock.summary()}")
    return index


def _claim(work: Path, corpus: str, c: ReproduceConfig, plan: tuple[Experiment, ...]) -> None:
    """Make ``work`` this experiment's, or refuse another's; clean what killed writes left half-written."""
    root, stamp = work.parent, work / "experiment.json"
    if root.exists() and not root.is_dir():
        raise ParameterError(f"{root}: --out must be a folder, found a file")
    if not stamp.exists() and root.is_dir() and any(p != work or any(work.iterdir()) for p in root.iterdir()):
        raise CheckpointError(f"{root}: exists and holds no reproduce experiment; choose another --out")
    work.mkdir(parents=True, exist_ok=True)
    if not stamp.exists():
        _marker(stamp, {"corpus": corpus, "config": c.to_dict()})
        return
    try:
        stored = json.loads(stamp.read_text())
        same = stored["corpus"] == corpus and config_from_dict(ReproduceConfig, stored["config"]) == c
    except (BackchannelError, KeyError, TypeError, ValueError):
        same = False
    if not same:
        raise CheckpointError(
            f"{work.parent}: holds another experiment (other corpus or config); choose another REPORT"
        )
    # ours, resumed: the folders only it writes (the corpus, the datasets and the runs clean their own)
    for e in plan:
        home = work / e.folder
        for folder in (root, root / "figures", home, home / "deploy", *home.glob("eval*/fold*")):
            remove_temporaries(folder)


def _stage(e: Experiment, name: str) -> str:
    """A stage's name in timings.json (the paper's plain, as it always was)."""
    return name if e.name == "paper" else f"{e.name}: {name}"


def _simulate(e: Experiment, home: Path, corpus: str, ctx: _Context) -> Path:
    if e.world is None:
        if not Path(corpus).exists():
            raise ParameterError(f"{corpus}: no such corpus")
        return Path(corpus)
    path, w = home / "corpus", e.world
    if not (home / "corpus.done").exists():
        if not simulated_corpus_complete(path, w, e.seed):  # else killed after simulating, before the marker
            ctx.log(f"simulating {w.dialogs} dialogs x {w.minutes} min{'' if e.name == 'paper' else ' of ' + e.name}")
            with ctx.clock(_stage(e, "corpus")):
                simulate_corpus(path, config=w, seed=e.seed, progress=ctx.progress, workers=ctx.workers)
        _marker(home / "corpus.done", {"dialogs": w.dialogs})
    return path


def _build(e: Experiment, home: Path, corpus: Path, ctx: _Context) -> dict[str, tuple[Path, list[int]]]:
    """Each dataset's path and the experiment's folds it has."""
    found = {}
    for name, config in e.datasets:
        ctx.log(f"building the dataset {home / name}")
        with ctx.clock(_stage(e, "dataset")):  # a finished dataset is only checked (well under a second)
            path = build_dataset(corpus, home / name, config=config, progress=ctx.progress, warn=ctx.log)
        folds = [k for k in e.folds if k < len(Dataset(path).folds)]
        if not folds:
            raise ParameterError(f"{path}: none of folds {e.folds} exists (it has {len(Dataset(path).folds)})")
        found[name] = (path, folds)
    return found


def _train(e: Experiment, home: Path, datasets: dict[str, tuple[Path, list[int]]], ctx: _Context) -> None:
    """Every unfinished run on each dataset, those of one architecture stacked as one model."""
    for name, (path, folds) in datasets.items():
        runs = [(home / e.runs(name) / f"fold{k}" / s.name, e.train_config(s, k)) for k in folds for s in e.models]
        pending = [(run, config) for run, config in runs if not (run / "status.json").exists()]
        if pending:
            ctx.log(
                f"training {len(pending)} runs on {path.name} ({e.samples:,} samples each), stacked by architecture"
            )
            with ctx.clock(_stage(e, "training")):
                train_many(
                    path, pending, resume=True, progress=ctx.progress, device="auto", workers=ctx.workers, log=ctx.log
                )


def _evaluate(e: Experiment, home: Path, datasets: dict[str, tuple[Path, list[int]]], ctx: _Context) -> None:
    """Every fold of every stage: those replaying another stage's policies beside after it, the ones with
    ground truth first; independent jobs, side by side where there are cores. Then the deployments."""
    waves: list[list[tuple[str, str, _Job]]] = [[], []]
    for stage in e.stages:
        path, folds = datasets[stage.dataset]
        for k in folds:
            runs = [home / e.runs(stage.dataset) / f"fold{k}" / s.name for s in e.models]
            truth = k in stage.truth_folds
            settings = dataclasses.replace(stage.config, progress=ctx.progress, truth_workers=ctx.workers)
            beside = home / stage.baseline / f"fold{k}" if stage.baseline else None
            job = _Job(runs, path, k, home / stage.folder / f"fold{k}", settings, truth, beside)
            name = _stage(e, f"evaluation {stage.folder}{' (with ground truth)' if truth else ''}")
            what = f"fold {k}: {stage.folder} of {len(runs)} runs{' with ground truth' if truth else ''}"
            if not _evaluated(job.target, runs):
                waves[bool(beside)].append((name, what, job))
    for jobs in waves:
        jobs.sort(key=lambda job: not job[2].truth)  # the longest (with truth) start first
        if not jobs or not in_parallel(ctx.workers if len(jobs) > 1 else 1):
            for name, what, job in jobs:
                ctx.log(what)
                with ctx.clock(name):
                    job(ctx.log)
            continue
        ctx.log(f"evaluating {len(jobs)} folds and stages on {ctx.workers} processes")
        with ctx.clock(_stage(e, "evaluation (folds side by side)")), worker_pool(ctx.workers) as pool:
            futures = []
            for _, what, job in jobs:
                # a truth replays in a process beside its job's: the other jobs fill the cores around them
                quiet = dataclasses.replace(job.config, progress=False, truth_workers=2)
                futures.append(pool.submit(dataclasses.replace(job, config=quiet), _say))
                ctx.log(f"{what} (in a worker process)")
            for future in futures:
                future.result()
    _deploy(e, home, datasets, ctx)


def _deploy(e: Experiment, home: Path, datasets: dict[str, tuple[Path, list[int]]], ctx: _Context) -> None:
    """Several kinds: per fold, the selected policy, the best laugh-only one and the oracle deployed."""
    for stage in (s for s in e.stages if s.baseline):
        for k in datasets[stage.dataset][1]:
            target = home / "deploy" / f"fold{k}.json"
            if target.exists() or not e.deployed_dialogs or e.world is None:
                continue
            ctx.log(f"fold {k}: deploying the selected policy, the best laugh-only one and the oracle")
            with ctx.clock(_stage(e, "deployed")):
                kinds = load_results(home / stage.folder / f"fold{k}")
                laughs = load_results(home / stage.baseline / f"fold{k}")
                seed, n = e.seed + 1000 + k, e.deployed_dialogs
                found = deploy_picks(kinds, laughs, e.world, dialogs=n, seed=seed, progress=ctx.progress)
                target.parent.mkdir(exist_ok=True)
                _marker(target, {role: d.to_dict() for role, d in found.items()})


def _say(message: str) -> None:
    """A worker process's log line, on the terminal it shares with the parent."""
    print(message, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class _Job:
    """One fold's evaluation (it runs in a worker process too); ``beside``: the evaluation whose laugh-only
    policies are replayed beside, with the oracles."""

    runs: list[Path]
    dataset: Path
    fold: int
    target: Path
    config: EvaluateConfig
    truth: bool
    beside: Path | None

    def __call__(self, log: Callable[[str], None]) -> None:
        extra = None if self.beside is None else baselines(load_results(self.beside), self.dataset, self.fold)
        evaluate_runs(
            self.runs, self.dataset, self.fold, self.target, self.config, truth=self.truth, extra=extra, log=log
        )


def _evaluated(folder: Path, runs: list[Path]) -> bool:
    """Whether ``folder`` holds an evaluation of exactly these runs (its reference policies aside)."""
    if not (folder / "results.json").exists():
        return False
    found = load_results(folder).runs.values()
    return sorted(r.name for r in found if not r.is_reference) == sorted(r.name for r in runs)


class _Clock:
    """Wall and CPU time per stage, summed over every invocation, kept in ``timings.json`` as each piece finishes.

    A resumed experiment reports what its finished work cost in all; the part of a piece that an
    interruption cut short is not counted (it is redone, and that is counted).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        data = json.loads(path.read_text()) if path.exists() else {}
        self.data: dict[str, Any] = data if "stages" in data else {"stages": {}, "invocations": 0}
        self.data.setdefault("cpu", {})
        self.started = time.perf_counter()

    @staticmethod
    def _cpu() -> float:
        """CPU seconds of this process and of its finished children (the worker processes, once joined)."""
        import resource

        own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0, c0 = time.perf_counter(), self._cpu()
        yield
        stages, cpu = self.data["stages"], self.data["cpu"]
        stages[stage] = stages.get(stage, 0.0) + time.perf_counter() - t0
        cpu[stage] = cpu.get(stage, 0.0) + self._cpu() - c0
        _marker(self.path, self.data)

    def summary(self) -> str:
        """Each stage's wall time and the cores it kept busy (CPU time over wall time), and this run's total."""
        stages, cpu = self.data["stages"], self.data["cpu"]
        parts = [
            f"{k} {v:.0f} s" + (f" ({cpu[k] / v:.1f} cores)" if k in cpu and v > 0 else "") for k, v in stages.items()
        ]
        return f"{'; '.join(parts)}; this invocation {time.perf_counter() - self.started:.0f} s wall clock"

    def invocation_done(self) -> None:
        self.data["invocations"] += 1
        _marker(self.path, self.data)
