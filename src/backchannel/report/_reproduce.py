"""``backchannel reproduce``: the paper's whole experiment, resumable, written as a report.

Reads top to bottom: corpus (simulated, or a path) -> dataset -> per fold, every model of the paper
(MLP, FC-LSTM L = 80, FC-LSTM L = 240, LSTM-2, linear, supervised) and the conservative learners
(CQL, BCQ on the MLP and the FC-LSTM), the runs of one architecture trained as one stacked model
(:func:`~backchannel.learn.train_many`) -> per fold, ``evaluate`` of all of them (ground truth on the
simulated corpus) -> the report (``report.md``, ``index.html``, PNGs). Every stage leaves a
finished marker in ``REPORT/work``; a rerun skips what is finished and resumes a killed training
run from its checkpoint.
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
from backchannel.errors import CheckpointError, ParameterError

__all__ = ["MODELS", "ReproduceConfig", "RunSpec", "reproduce"]


@dataclass(frozen=True)
class RunSpec:
    """One trained model of the experiment."""

    name: str
    model: str
    learner: str
    seq_len: int = 80
    section: str = "paper"
    """paper: the paper's models; conservative: the learners the paper did not have"""


MODELS = (
    RunSpec("mlp", "mlp", "dqn"),
    RunSpec("fc-lstm-80", "fc-lstm", "dqn", 80),
    RunSpec("fc-lstm-240", "fc-lstm", "dqn", 240),
    RunSpec("lstm2", "lstm2", "dqn", 80),
    RunSpec("linear", "linear", "dqn"),
    RunSpec("supervised", "supervised", "dqn"),
    RunSpec("mlp-cql", "mlp", "cql", section="conservative"),
    RunSpec("mlp-bcq", "mlp", "bcq", section="conservative"),
    RunSpec("fc-lstm-80-cql", "fc-lstm", "cql", 80, section="conservative"),
    RunSpec("fc-lstm-80-bcq", "fc-lstm", "bcq", 80, section="conservative"),
)


@dataclass(frozen=True)
class ReproduceConfig:
    """The experiment's size. ``full()`` is the paper's (on 2 cores in under 2 hours); ``quick()`` the demo."""

    dialogs: int = 151
    """simulated corpus only"""
    minutes: float = 4.5
    """simulated corpus only: minutes per dialog"""
    folds: tuple[int, ...] = (0, 1, 2, 3, 4)
    samples: int = 1_000_000
    """training transitions per run"""
    eval_every: int = 100_000
    lr: float = 3e-4
    target_sync_samples: int = 25_600
    """training samples between hard target syncs (MLP: every 100 updates of 256; FC-LSTM: every 10 of 32 x 80)"""
    truth_folds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """folds whose policies get ground truth (simulated corpus only; each policy costs a replay)"""
    truth_per_trajectory: int = 4
    truth_fractions: tuple[float, ...] = (0.05,)
    """the rate policies (besides greedy and the references) that get ground truth (each costs a replay)"""
    deployed_dialogs: int = 4
    """ground truth deployed: new dialogs per test session and role for each greedy policy"""
    fqe_updates: int = 3000
    """fitted-Q evaluation of each greedy policy, for the doubly robust estimator"""
    models: tuple[RunSpec, ...] = MODELS
    seed: int = 0

    @classmethod
    def full(cls) -> ReproduceConfig:
        return cls()

    @classmethod
    def quick(cls) -> ReproduceConfig:
        """A small corpus and short runs: every stage and every figure in a few minutes."""
        return cls(
            dialogs=20,
            minutes=1.5,
            folds=(0, 1),
            samples=200_000,
            eval_every=20_000,
            truth_per_trajectory=8,
            truth_fractions=(0.05, 0.2),
            truth_folds=(0,),
            deployed_dialogs=1,
            fqe_updates=800,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _marker(path: Path, content: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(content, indent=1, sort_keys=True) + "\n")


def reproduce(
    out: str | os.PathLike[str],
    *,
    corpus: str = "sim",
    config: ReproduceConfig | None = None,
    log: Callable[[str], None] = lambda message: None,
    progress: bool = False,
    workers: int | None = None,
    kinds: bool = False,
) -> Path:
    """Run (or resume) the experiment into ``out``; returns the path of ``out/index.html``.

    ``workers`` processes (None: every core) share the independent work: the corpus's dialogs, the
    training's stacks and lone runs, the truth's replays. The report does not depend on the number.
    ``kinds`` adds the experiment of five backchannel kinds (:mod:`backchannel.report._kinds`, its
    quick size with a quick config) into ``out/beyond-laughs`` and its section to the report.
    """
    from backchannel._workers import default_workers

    n_workers = workers or default_workers()
    from backchannel.dataset import Dataset, build_dataset
    from backchannel.learn import LearnerConfig, TrainConfig, train_many
    from backchannel.report._render import render_report
    from backchannel.sim import SimConfig, simulate_corpus
    from backchannel.sim._corpus import _complete

    c = config or ReproduceConfig.full()
    if kinds and corpus != "sim":  # refused before any work, not after the laugh experiment
        raise ParameterError(f"--kinds: runs on the built-in simulated world only (--corpus sim), not {corpus}")
    root = Path(out)
    work = root / "work"
    work.mkdir(parents=True, exist_ok=True)
    identity = {"corpus": corpus, "config": c.to_dict()}
    stamp = work / "experiment.json"
    if stamp.exists():
        if json.loads(stamp.read_text()) != json.loads(json.dumps(identity)):
            raise CheckpointError(f"{root}: holds another experiment (other corpus or config); choose another REPORT")
        # our experiment, resumed: what its killed writes left half-written in the folders only it writes
        # (the corpus, the dataset and every run clean their own when they resume)
        for folder in (root, root / "figures", work, *work.glob("eval*/fold*")):
            remove_temporaries(folder)
    else:
        _marker(stamp, identity)
    clock = _Clock(work / "timings.json")

    # 1. corpus and dataset
    simulated = corpus == "sim"
    corpus_path = work / "corpus" if simulated else Path(corpus)
    if simulated:
        sim = SimConfig(dialogs=c.dialogs, minutes=c.minutes)
        if not (work / "corpus.done").exists():
            if not _complete(corpus_path, sim, c.seed):  # else killed after simulating, before the marker
                log(f"simulating {c.dialogs} dialogs x {c.minutes} min")
                with clock("corpus"):
                    simulate_corpus(corpus_path, config=sim, seed=c.seed, progress=progress, workers=n_workers)
            _marker(work / "corpus.done", {"dialogs": c.dialogs})
    elif not corpus_path.exists():
        raise ParameterError(f"{corpus_path}: no such corpus")
    dataset_path = work / "dataset"
    log("building the dataset")
    with clock("dataset"):  # a finished dataset is only checked (well under a second)
        build_dataset(corpus_path, dataset_path, progress=progress, warn=log)
    ds = Dataset(dataset_path)
    folds = [k for k in c.folds if k < len(ds.folds)]
    if not folds:
        raise ParameterError(f"{dataset_path}: none of folds {c.folds} exists (it has {len(ds.folds)})")

    # 2. training: every unfinished run, those of one architecture stacked as one model
    pending = []
    for k in folds:
        for spec in c.models:
            run = work / "runs" / f"fold{k}" / spec.name
            if (run / "status.json").exists():
                continue
            run_config = TrainConfig(
                model=spec.model,  # type: ignore[arg-type]
                learner=LearnerConfig(kind=spec.learner),  # type: ignore[arg-type]
                fold=k,
                samples=c.samples,
                seq_len=spec.seq_len,
                lr=c.lr,
                target_update=max(
                    1, c.target_sync_samples // (32 * spec.seq_len if spec.model in ("fc-lstm", "lstm2") else 256)
                ),
                eval_every=c.eval_every,
                checkpoint_every=max(c.eval_every, c.samples // 5),
                seed=c.seed,
            )
            pending.append((run, run_config))
    if pending:
        log(f"training {len(pending)} runs ({c.samples:,} samples each), those of one architecture stacked")
        with clock("training"):
            train_many(dataset_path, pending, resume=True, progress=progress, device="auto", workers=n_workers, log=log)

    # 3. evaluation of every fold, and 4. the paper's protocol beside it (per-step 0.95 / 0.05 policies,
    # per-step kNN, step-wise WIS; no truth): independent jobs, the ones with ground truth first
    from backchannel.actions import ActionsConfig
    from backchannel.evaluate import EvaluateConfig, FQEConfig, OPEConfig

    jobs: list[tuple[str, str, list[Path], int, Path, EvaluateConfig, bool]] = []
    for k in folds:
        runs = [work / "runs" / f"fold{k}" / spec.name for spec in c.models]
        truth = simulated and k in c.truth_folds
        settings = EvaluateConfig(
            ope=OPEConfig(),
            truth_per_trajectory=c.truth_per_trajectory,
            truth_fractions=c.truth_fractions,
            deployed_dialogs=c.deployed_dialogs,
            fqe=FQEConfig(updates=c.fqe_updates),
            progress=progress,
            truth_workers=n_workers,
        )
        stage = "evaluation (with ground truth)" if truth else "evaluation"
        what = f"fold {k}: evaluating {len(runs)} runs{' with ground truth' if truth else ''}"
        jobs.append((stage, what, runs, k, work / "eval" / f"fold{k}", settings, truth))
    for k in folds:
        runs = [work / "runs" / f"fold{k}" / spec.name for spec in c.models]
        settings = EvaluateConfig(
            ope=OPEConfig(),
            estimators=("step_wis", "trajectory_wis"),
            headline="step_wis",
            action_model=ActionsConfig(model="step"),
            behavior_source="knn",
            references=False,
            compare_oracle=False,
            deployed_dialogs=0,
            progress=progress,
        )
        what = f"fold {k}: the paper's protocol (per-step policies, per-step kNN, step-wise WIS)"
        jobs.append(("evaluation, paper's protocol", what, runs, k, work / "eval-paper" / f"fold{k}", settings, False))
    jobs = [job for job in jobs if not _evaluated(job[4] / "results.json", job[2])]
    jobs.sort(key=lambda job: not job[6])  # the longest (with truth) start first
    from backchannel._workers import default_workers, in_parallel, worker_pool

    if not jobs or not in_parallel(n_workers if len(jobs) > 1 else 1):
        for stage, what, runs, k, target, settings, truth in jobs:
            log(what)
            with clock(stage):
                _evaluate_job(runs, dataset_path, k, target, settings, truth, log)
    else:  # the folds' evaluations side by side, one process (of one thread) each
        log(f"evaluating {len(jobs)} folds and protocols on {n_workers} processes")
        with clock("evaluation (folds side by side)"):
            with worker_pool(n_workers) as pool:
                futures = []
                for _, what, runs, k, target, settings, truth in jobs:
                    # a truth replays in a process beside its job's (the longest jobs are the truth's: the
                    # other jobs fill the cores around them)
                    quiet = dataclasses.replace(settings, progress=False, truth_workers=2)
                    futures.append(pool.submit(_evaluate_job, runs, dataset_path, k, target, quiet, truth, _say))
                    log(f"{what} (in a worker process)")
                for future in futures:
                    future.result()
    # 5. beyond laughs: the world of five kinds, its own corpus, datasets, runs and truth
    if kinds:
        from backchannel.report._kinds import QUICK_KINDS, BeyondLaughsConfig, beyond_laughs

        quick = c.to_dict() == ReproduceConfig.quick().to_dict()
        kinds_config = dataclasses.replace(QUICK_KINDS if quick else BeyondLaughsConfig(), workers=n_workers)
        with clock("beyond laughs"):
            beyond_laughs(root / "beyond-laughs", kinds_config, log=log, progress=progress)
    clock.invocation_done()
    log("writing the report")
    index = render_report(root, command=_command(corpus, c))
    log(f"timings (work/timings.json): {clock.summary()}")
    return index


def _say(message: str) -> None:
    """A worker process's log line, on the terminal it shares with the parent."""
    print(message, file=sys.stderr, flush=True)


def _evaluate_job(
    runs: list[Path], dataset: Path, fold: int, target: Path, config: Any, truth: bool, log: Callable[[str], None]
) -> None:
    """One fold's evaluation (a top-level function: it runs in a worker process too)."""
    from backchannel.evaluate import evaluate_runs

    evaluate_runs(runs, dataset, fold, target, config, truth=truth, log=log)


def _evaluated(results: Path, runs: list[Path]) -> bool:
    """Whether ``results`` (an evaluation's results.json) holds exactly these runs (its reference policies aside)."""
    if not results.exists():
        return False
    return sorted(set(json.loads(results.read_text())["runs"]) - {"reference"}) == sorted(r.name for r in runs)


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


def _command(corpus: str, c: ReproduceConfig) -> str:
    quick = c.to_dict() == ReproduceConfig.quick().to_dict()  # the report redrawn later reads the same rule
    return f"backchannel reproduce --corpus {corpus}{' --quick' if quick else ''} --out REPORT"
