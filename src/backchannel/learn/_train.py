"""The training loop: batch Q-learning (or the supervised baseline) on one fold, with metrics and resume;
one run alone, or many stacked as one (``learn/_stacked.py``), by the same loop.

Reads top to bottom: config -> seeds -> data -> learner (``learn/_learner.py``, or a stack of them) ->
loop (update, target sync, metrics every ``eval_every`` samples, checkpoint every ``checkpoint_every``)
-> final model, each RUN folder written by ``learn/_run.py``. ``RUN/metrics.csv``
holds the paper's curves against training samples: the Bellman residual (paper eq. 5) and mean Q on
the training and the test split. A run killed or stopped resumes from its last checkpoint to the
same numbers (CPU, same seed). Divergence is a result: training stops and the status says where.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backchannel._io import atomic_write_text, remove_temporaries
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import CheckpointError, ParameterError
from backchannel.learn._checkpoint import load_network
from backchannel.learn._config import TrainConfig
from backchannel.learn._learner import Learner
from backchannel.learn._networks import QNetwork
from backchannel.learn._run import (
    METRICS,
    Board,
    bellman_residual,
    diverged_row,
    finish_run,
    load_checkpoint,
    metrics_row,
    read_metrics,
    remove_unstarted,
    resolve_device,
    resumable,
    save_checkpoint,
    set_up_torch,
)
from backchannel.learn._samplers import Batch, DecisionSampler, SequenceSampler, TupleSampler
from backchannel.learn._stacked import StackedBatches, StackedLearner, stack_family, stack_groups

__all__ = [
    "METRICS",
    "TrainConfig",
    "bellman_residual",
    "checked_splits",
    "load_policy",
    "resolve_device",
    "train",
    "train_many",
    "training_data",
]


def checked_splits(ds: Dataset, config: TrainConfig) -> tuple[list[Trajectory], list[Trajectory]]:
    """The run's training and test splits, or a ParameterError naming the fold that leaves one empty."""
    train_split, test_split = ds.split(config.fold, "train"), ds.split(config.fold, "test")
    for part, split in (("train", train_split), ("test", test_split)):
        if not split:
            raise ParameterError(
                f"{ds.path / 'folds.json'}: fold {config.fold}: expected trajectories in its {part} split, found none"
            )
    return train_split, test_split


def training_data(
    ds: Dataset, config: TrainConfig
) -> tuple[list[Trajectory], list[Trajectory], TupleSampler | SequenceSampler | DecisionSampler, int]:
    """A run's splits (:func:`checked_splits`), its sampler, and the samples one update counts (a
    feed-forward batch its tuples, a sequence batch its loss steps)."""
    train_split, test_split = checked_splits(ds, config)
    sampler: TupleSampler | SequenceSampler | DecisionSampler
    if config.transitions == "decision":
        sampler = DecisionSampler(ds, train_split, config.batch, config.learner.gamma)
    elif config.recurrent:
        sampler = SequenceSampler(ds, train_split, config.sequences, config.seq_len, config.burn_in)
        return train_split, test_split, sampler, config.sequences * (config.seq_len - config.burn_in)
    else:
        sampler = TupleSampler(ds, train_split, config.batch)
    return train_split, test_split, sampler, config.batch


def train(
    dataset_path: str | os.PathLike[str],
    run: str | os.PathLike[str],
    config: TrainConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = False,
    device: str = "cpu",
    tensorboard: bool = True,
    threads: int | None = 1,
) -> dict[str, Any]:
    """Train on fold ``config.fold`` of the dataset; write ``run``; return the final status.

    ``device`` is ``auto`` (a GPU when present), ``cpu`` or ``cuda[:N]``; resuming reproduces an
    uninterrupted run exactly on the CPU (GPU kernels need not be deterministic). ``tensorboard``
    mirrors every metrics row to ``RUN/tensorboard``. ``threads`` caps PyTorch's CPU threads (one by
    default: these networks are too small to gain from more, and several jobs sharing a few cores
    with one OpenMP pool each slow each other down many times over; None leaves PyTorch's choice).
    """
    config = config or TrainConfig()
    root = Path(run)
    if not resume and root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise CheckpointError(f"{root}: exists; pass --resume to continue it, or choose another RUN")
    if config.learner.kind == "onestep":
        set_up_torch(device, threads)
        return _onestep_run(dataset_path, root, config, resume=resume)
    return _train_runs(
        dataset_path,
        [(root, config, resume)],
        stacked=False,
        progress=progress,
        device=device,
        tensorboard=tensorboard,
        threads=threads,
    )[0]


@dataclass
class _Member:
    """One run of the loop: its folder, learner (its own, or its part of a stack's), data stream and position."""

    root: Path
    config: TrainConfig
    learner: Learner
    rng: np.random.Generator
    sampler: TupleSampler | SequenceSampler | DecisionSampler
    per_update: int
    train_split: list[Trajectory]
    test_split: list[Trajectory]
    torch_rng: torch.Tensor
    checkpoint_state: dict[str, Any] | None
    fresh: bool
    samples: int = 0
    updates: int = 0
    status: str = "running"
    rows: list[dict[str, Any]] = field(default_factory=list)
    board: Board | None = None
    next_eval: int = 0
    next_checkpoint: int = 0


def _member(ds: Dataset, root: Path, config: TrainConfig, resume: bool, dev: torch.device) -> _Member:
    """A run set up: its checkpoint checked, seeded, its data and learner, its resumed position."""
    checkpoint_state = resumable(root, config) if resume else None
    if resume:
        remove_temporaries(root)  # a checked run of ours: what its killed writes left behind
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    train_split, test_split, sampler, per_update = training_data(ds, config)
    learner = Learner(config, int(ds.states.shape[1]), ds.n_actions, *ds.normalization(config.fold), dev)
    m = _Member(
        root, config, learner, rng, sampler, per_update, train_split, test_split, torch.get_rng_state(),
        checkpoint_state, fresh=not root.exists(),
    )  # fmt: skip
    if checkpoint_state is not None:
        rng.bit_generator.state = checkpoint_state["numpy_rng"]
        m.samples, m.updates = checkpoint_state["samples"], checkpoint_state["updates"]
        m.rows = read_metrics(root / "metrics.csv", m.samples)
        m.status = checkpoint_state["status"]
    return m


def _train_runs(
    dataset_path: str | os.PathLike[str],
    runs: Sequence[tuple[Path, TrainConfig, bool]],
    *,
    stacked: bool,
    progress: bool,
    device: str,
    tensorboard: bool,
    threads: int | None,
) -> list[dict[str, Any]]:
    """The one training loop: (RUN, config, resume) runs standing at the same point, one run with its own
    learner, or (``stacked``) runs of one stack key as one :class:`StackedLearner`. Each update steps every
    run; each run then checks its divergence, syncs its target, and writes metrics and checkpoints when due."""
    dev = set_up_torch(device, threads)
    ds = Dataset(dataset_path)
    members = [_member(ds, root, config, resume, dev) for root, config, resume in runs]
    first = members[0]
    learner: Learner | StackedLearner = first.learner
    draw: Callable[[], Batch] = functools.partial(first.sampler.sample, first.rng)
    if stacked:
        nets, targets = [m.learner.net for m in members], [m.learner.target for m in members]
        learner = StackedLearner([m.config for m in members], nets, targets, [m.torch_rng for m in members], dev)
        draw = StackedBatches(ds, first.config, [(m.sampler, m.rng) for m in members]).draw
    for r, m in enumerate(members):
        if m.checkpoint_state is not None:
            lr = m.checkpoint_state["optimizer"]["lr"]
            load_checkpoint(m.root, dev, functools.partial(learner.load_state_dict, lr=lr, run=r))
    for m in members:
        m.root.mkdir(parents=True, exist_ok=True)
    try:
        for m in members:
            atomic_write_text(m.root / "config.json", json.dumps(m.config.to_dict(), indent=1, sort_keys=True) + "\n")
            m.board = Board(m.root, tensorboard, m.samples)
            m.next_eval = (m.samples // m.config.eval_every + 1) * m.config.eval_every
            m.next_checkpoint = (m.samples // m.config.checkpoint_interval + 1) * m.config.checkpoint_interval
        started = time.perf_counter()
        from tqdm import tqdm

        samples, updates, total, p = first.samples, first.updates, first.config.samples, len(members)
        bar = tqdm(total=total * p, initial=samples * p, unit="sample", unit_scale=True, disable=not progress)
        results: dict[int, dict[str, Any]] = {}

        # the loop: one update of every run
        while samples < total and any(m.status == "running" for m in members):
            steps = learner.update(draw().to(dev))
            updates += 1
            samples += first.per_update
            bar.update(first.per_update * p)
            if progress and updates % 50 == 0:
                bar.set_postfix(loss=f"{steps[0].loss:.4g}", q=f"{steps[0].mean_q:.3g}", refresh=False)
            live = []
            for r, m in enumerate(members):
                if m.status != "running":
                    continue
                m.samples, m.updates = samples, updates
                if steps[r].diverged(m.config.diverge_at):
                    m.status = f"diverged at sample {samples}"
                    m.rows.append(diverged_row(samples, updates, steps[r], m.status, started))
                    assert m.board is not None
                    m.board.row(m.rows[-1])
                    results[r] = _finish(m, learner, r, ds, dataset_path)  # a stack's slice trains on, unused
                else:
                    live.append(r)
            learner.sync_target(updates, live)
            for r in live:
                m, c = members[r], members[r].config
                if samples >= m.next_eval:
                    net = learner.network(r)
                    m.rows.append(
                        metrics_row(net, ds, m.train_split, m.test_split, c, samples, updates, steps[r].loss, started)
                    )
                    assert m.board is not None
                    m.board.row(m.rows[-1])
                    m.next_eval += c.eval_every
                if samples >= m.next_checkpoint:
                    _checkpoint(m, learner, r)
                    m.next_checkpoint += c.checkpoint_interval
        bar.close()
        for r, m in enumerate(members):
            if r not in results:
                results[r] = _finish(m, learner, r, ds, dataset_path)
        return [results[r] for r in range(len(members))]
    except BaseException:
        for m in members:
            if m.checkpoint_state is None and not (m.root / "checkpoint").exists():
                remove_unstarted(m.root, m.fresh)  # a run that failed before its first checkpoint leaves nothing
        raise


def _checkpoint(m: _Member, learner: Learner | StackedLearner, r: int) -> None:
    """Run r's checkpoint."""
    position = (m.samples, m.updates, m.status)
    save_checkpoint(m.root, m.config, position, learner.lr, m.rng, m.rows, learner.state_dict(r))


def _finish(
    m: _Member, learner: Learner | StackedLearner, r: int, ds: Dataset, dataset_path: str | os.PathLike[str]
) -> dict[str, Any]:
    """Run r's last checkpoint, model and status."""
    assert m.board is not None
    m.board.close()
    if m.status == "running":
        m.status = "finished"
    _checkpoint(m, learner, r)
    agent = agent_spec(ds, m.train_split)
    return finish_run(m.root, learner.network(r), m.config, dataset_path, ds, agent, (m.samples, m.updates, m.status))


def _position(root: Path, config: TrainConfig, resume: bool) -> tuple[int, int, str]:
    """Where a run stands: (samples, updates, status) of its checkpoint, or the start."""
    state = resumable(root, config) if resume else None
    if state is None:
        return 0, 0, "running"
    return int(state["samples"]), int(state["updates"]), str(state["status"])


def train_many(
    dataset_path: str | os.PathLike[str],
    runs: Sequence[tuple[str | os.PathLike[str], TrainConfig]],
    *,
    resume: bool = False,
    progress: bool = False,
    device: str = "cpu",
    tensorboard: bool = True,
    threads: int | None = 1,
    stack: bool = True,
    workers: int | None = 1,
    log: Callable[[str], None] = lambda message: None,
) -> list[dict[str, Any]]:
    """Train every (RUN, config) of ``runs`` on the dataset, the runs of one architecture stacked.

    Each RUN folder ends as :func:`~backchannel.learn.train` would leave it for that config alone.
    With ``resume``, a RUN that exists continues from its checkpoint (:func:`train`'s rules) and one
    that does not starts afresh, so a killed product of runs is resumed by the same call; runs whose
    checkpoints stand at different points train in separate stacks. ``stack=False`` trains every run
    alone (the reference the stacked runs are checked against); ``log`` hears which runs train
    together. ``workers`` > 1 (None: every core) trains the independent pieces (a stack, or a run
    alone) on that many spawned processes of ``threads`` threads each; every RUN folder ends the same
    whatever the number. Returns each run's final status, in the order of ``runs``.
    """
    roots = [Path(r) for r, _ in runs]
    if len(set(map(os.path.abspath, roots))) != len(roots):
        raise ParameterError("train_many: two runs share a RUN folder")
    resumes = [resume and root.exists() for root in roots]
    for root, (_, config), again in zip(roots, runs, resumes, strict=True):  # refuse before training any
        if again:
            resumable(root, config)
        elif root.exists() and (not root.is_dir() or any(root.iterdir())):
            raise CheckpointError(f"{root}: exists; pass --resume to continue it, or choose another RUN")
    configs = [config for _, config in runs]
    if runs:  # the data each run needs, checked before any trains (a product fails whole or not at all)
        resolve_device(device)
        ds = Dataset(dataset_path)
        for config in configs:
            training_data(ds, config)  # its sampler too: it refuses windows longer than the dialogs
    results: list[dict[str, Any] | None] = [None] * len(runs)
    options = {"progress": progress, "device": device, "tensorboard": tensorboard, "threads": threads}
    units: list[tuple[bool, list[int]]] = []  # (stacked, members): independent pieces of work
    for group in stack_groups(configs) if stack else [[i] for i in range(len(runs))]:
        by_position: dict[tuple[int, int, str], list[int]] = {}
        for i in group:
            by_position.setdefault(_position(roots[i], configs[i], resumes[i]), []).append(i)
        for (samples, _, status), members in by_position.items():
            # a stackable run trains stacked even when alone (R = 1): its numbers then do not depend on
            # which runs share its stack, so a resumed product ends in the same bytes as an uninterrupted one
            alone = not stack or stack_family(configs[members[0]]) is None
            if alone or status != "running" or samples >= configs[members[0]].samples:
                units += [(False, [i]) for i in members]
            else:
                units.append((True, members))
    jobs = [
        (str(dataset_path), [(str(roots[i]), configs[i], resumes[i]) for i in members], stacked)
        for stacked, members in units
    ]
    from backchannel._workers import default_workers, in_parallel, worker_pool

    n = max(1, min(workers or default_workers(), len(jobs)))
    if not in_parallel(n) or not jobs:
        for (stacked, members), job in zip(units, jobs, strict=True):
            names = ", ".join(str(roots[i]) for i in members)
            log(f"training {len(members)} runs stacked: {names}" if stacked else f"training {names}")
            for i, result in zip(members, _train_unit(*job, options), strict=True):
                results[i] = result
    else:  # one thread each in `n` spawned processes, the costliest pieces first; the bytes do not depend on n
        order = sorted(range(len(jobs)), key=lambda u: -sum(_cost(configs[i]) for i in units[u][1]))
        quiet = {**options, "progress": False}
        log(f"training {len(runs)} runs as {len(jobs)} pieces on {n} processes")
        from concurrent.futures import as_completed

        from tqdm import tqdm

        with (
            worker_pool(n) as pool,
            tqdm(total=len(runs), unit="run", disable=not progress, desc="runs finished") as bar,
        ):  # the workers train without bars of their own: this one counts the runs they finish
            futures = {pool.submit(_train_unit, *jobs[u], quiet): u for u in order}
            for future in as_completed(futures):
                members = units[futures[future]][1]
                for i, result in zip(members, future.result(), strict=True):
                    results[i] = result
                bar.update(len(members))
    return [r for r in results if r is not None]


def _cost(config: TrainConfig) -> float:
    """A rough relative cost of a run, to start the longest pieces first: a recurrent net's transition
    costs several feed-forward ones (measured: about 5x on this CPU), LSTM-2's twice that."""
    return float(config.samples) * (5.0 if config.recurrent else 1.0) * (2.0 if config.model == "lstm2" else 1.0)


def _train_unit(
    dataset_path: str, members: list[tuple[str, TrainConfig, bool]], stacked: bool, options: dict[str, Any]
) -> list[dict[str, Any]]:
    """One independent piece of :func:`train_many`: a stack of runs, or one run alone.

    A run folder that :func:`train_many` found empty but that holds files now was begun by an earlier
    attempt of this very piece (a Ray task rerun after its node died, killed at any moment, even between
    two members' checkpoints): the piece then resumes its runs as ``train_many --resume`` would, grouped
    by where each stopped, and they end in the bytes of an uninterrupted run.
    """
    if any(not again and Path(r).is_dir() and any(Path(r).iterdir()) for r, _, again in members):
        runs = [(r, c) for r, c, _ in members]
        return train_many(dataset_path, runs, resume=True, stack=stacked, workers=1, **options)
    if stacked:
        return _train_runs(dataset_path, [(Path(r), c, again) for r, c, again in members], stacked=True, **options)
    return [train(dataset_path, Path(r), c, resume=again, **options) for r, c, again in members]


def _onestep_run(
    dataset_path: str | os.PathLike[str], root: Path, config: TrainConfig, *, resume: bool
) -> dict[str, Any]:
    """The onestep learner's RUN (``learn/_onestep.py``), fitted in one go: ``fit.json`` holds what the fit
    measured, ``metrics.csv`` one row, the checkpoint the fitted network. A resumed finished RUN of the same
    config stays as it is; any other resume fits afresh (the fit is deterministic)."""
    from backchannel.learn._onestep import OnestepConfig, fit_onestep

    if resume and all((root / name).is_file() for name in ("status.json", "config.json", "fit.json")):
        same_fit = json.loads((root / "fit.json").read_text()).get("config") == OnestepConfig().to_dict()
        if same_fit and json.loads((root / "config.json").read_text()) == json.loads(json.dumps(config.to_dict())):
            status: dict[str, Any] = json.loads((root / "status.json").read_text())
            return status
    started = time.perf_counter()
    ds = Dataset(dataset_path)
    train_split, test_split = checked_splits(ds, config)
    fit = fit_onestep(ds, train_split, test_split, config.fold, seed=config.seed, network=config.model)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "config.json", json.dumps(config.to_dict(), indent=1, sort_keys=True) + "\n")
    atomic_write_text(root / "fit.json", json.dumps(fit.measured, indent=1, sort_keys=True) + "\n")
    samples = fit.measured["rows"]
    row = metrics_row(fit.net, ds, train_split, test_split, config, samples, 1, 0.0, started)
    tensors = {f"online.{k}": v for k, v in fit.net.state_dict().items()}
    save_checkpoint(root, config, (samples, 1, "finished"), 0.0, np.random.default_rng(config.seed), [row], tensors)
    agent = agent_spec(ds, train_split, min_gap_s=fit.config.refractory_s)
    return finish_run(root, fit.net, config, dataset_path, ds, agent, (samples, 1, "finished"), fit=fit.measured)


def agent_spec(ds: Dataset, trajectories: Sequence[Trajectory], *, min_gap_s: float = 0.0) -> dict[str, Any]:
    """What a live agent needs besides the weights, so that a model folder does without the dataset.

    The feature config (and its hash) that made the states, the step length, the action names and
    the one action model of the dataset's kinds fitted on the training split (its agent speakers'
    lengths and onset rate of each kind; laughs alone are one kind), each kind's gap at least
    ``min_gap_s`` (the policy's refractory period).
    """
    from backchannel.actions import ActionModel

    step_s = trajectories[0].step_s if trajectories else 0.025
    model = ActionModel(ds.kinds, step_s)
    if trajectories:
        rows = ds.rows(trajectories)
        codes, lengths = np.asarray(ds.actions[rows]), np.array([t.length for t in trajectories])
        model = ActionModel.fit(codes, lengths, ds.agent_speaking(rows), config=ds.kinds, step_s=step_s)
    if min_gap_s > 0:
        model = model.with_min_gap(tuple(max(min_gap_s, model.config.gap_s(k)) for k in model.config.actions))
    return {
        "features": (ds.manifest.config or {}).get("features"),  # None for an array-built dataset
        "feature_config_hash": ds.manifest.feature_config_hash,
        "step_s": step_s,
        "action_model": model.to_dict(),
        "actions": list(model.names),
    }


def load_policy(run: str | os.PathLike[str]) -> QNetwork:
    """The trained network of a RUN (its ``model/``), in evaluation mode, taking raw states."""
    net = load_network(Path(run) / "model")
    net.eval()
    return net
