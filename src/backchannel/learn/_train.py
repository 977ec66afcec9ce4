"""The training loop: batch Q-learning (or the supervised baseline) on one fold, with metrics and resume.

Reads top to bottom: config -> seeds -> data -> learner (``learn/_learner.py``) -> loop (update, target
sync, metrics every ``eval_every`` samples, checkpoint every ``checkpoint_every``) -> final model, the
RUN folder written by ``learn/_run.py``. ``RUN/metrics.csv``
holds the paper's curves against training samples: the Bellman residual (paper eq. 5) and mean Q on
the training and the test split. A run killed or stopped resumes from its last checkpoint to the
same numbers (CPU, same seed). Divergence is a result: training stops and the status says where.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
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
    model_extra,
    read_metrics,
    remove_unstarted,
    resolve_device,
    resumable,
    save_checkpoint,
    set_up_torch,
)
from backchannel.learn._samplers import DecisionSampler, SequenceSampler, TupleSampler

__all__ = [
    "METRICS",
    "TrainConfig",
    "bellman_residual",
    "load_policy",
    "resolve_device",
    "checked_splits",
    "train",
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
    dev = set_up_torch(device, threads)
    root = Path(run)
    if config.learner.kind == "onestep":
        return _onestep_run(dataset_path, root, config, resume=resume)
    checkpoint_state = resumable(root, config) if resume else None
    if resume:
        remove_temporaries(root)  # a checked run of ours: what its killed writes left behind
    if not resume and root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise CheckpointError(f"{root}: exists; pass --resume to continue it, or choose another RUN")

    # seeding, data, learner: everything checked before the RUN folder is made
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    ds = Dataset(dataset_path)
    train_split, test_split, sampler, per_update = training_data(ds, config)
    learner = Learner(config, int(ds.states.shape[1]), ds.n_actions, *ds.normalization(config.fold), dev)
    samples, updates, status, rows = 0, 0, "running", []
    if checkpoint_state is not None:
        load_checkpoint(root, dev, lambda t: learner.load_state_dict(t, checkpoint_state["optimizer"]["lr"]))
        rng.bit_generator.state = checkpoint_state["numpy_rng"]
        samples, updates, status = checkpoint_state["samples"], checkpoint_state["updates"], checkpoint_state["status"]
        rows = read_metrics(root / "metrics.csv", samples)
    fresh = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    try:
        atomic_write_text(root / "config.json", json.dumps(config.to_dict(), indent=1, sort_keys=True) + "\n")
        started = time.perf_counter()
        from tqdm import tqdm

        bar = tqdm(total=config.samples, initial=samples, unit="sample", unit_scale=True, disable=not progress)
        next_eval = (samples // config.eval_every + 1) * config.eval_every
        next_checkpoint = (samples // config.checkpoint_interval + 1) * config.checkpoint_interval
        board = Board(root, tensorboard, samples)

        def checkpoint() -> None:
            position = (samples, updates, status)
            save_checkpoint(root, config, position, learner.lr, rng, rows, learner.state_dict())

        # the loop
        while status == "running" and samples < config.samples:
            step = learner.update(sampler.sample(rng).to(dev))
            updates += 1
            samples += per_update
            bar.update(per_update)
            if progress and updates % 50 == 0:
                bar.set_postfix(loss=f"{step.loss:.4g}", q=f"{step.mean_q:.3g}", refresh=False)
            if step.diverged(config.diverge_at):
                status = f"diverged at sample {samples}"
                rows.append(diverged_row(samples, updates, step, status, started))
                board.row(rows[-1])
                break
            learner.sync_target(updates)
            if samples >= next_eval:
                rows.append(
                    metrics_row(learner.net, ds, train_split, test_split, config, samples, updates, step.loss, started)
                )
                board.row(rows[-1])
                next_eval += config.eval_every
            if samples >= next_checkpoint:
                checkpoint()
                next_checkpoint += config.checkpoint_interval
        bar.close()
        board.close()
        if status == "running":
            status = "finished"
        checkpoint()
        extra = model_extra(config, dataset_path, ds, status, samples, agent_spec(ds, train_split))
        return finish_run(root, learner.net, extra, samples, updates, status)

    except BaseException:
        if checkpoint_state is None and not (root / "checkpoint").exists():
            remove_unstarted(root, fresh)  # a run that failed before its first checkpoint leaves nothing behind
        raise


def _onestep_run(
    dataset_path: str | os.PathLike[str], root: Path, config: TrainConfig, *, resume: bool
) -> dict[str, Any]:
    """The onestep learner's RUN (``learn/_onestep.py``), fitted in one go: ``fit.json`` holds what the fit
    measured, ``metrics.csv`` one row, the checkpoint the fitted network. A resumed finished RUN of the same
    config stays as it is; any other resume fits afresh (the fit is deterministic)."""
    from backchannel.learn._onestep import fit_onestep

    if resume and (root / "status.json").is_file() and (root / "config.json").is_file():
        if json.loads((root / "config.json").read_text()) == json.loads(json.dumps(config.to_dict())):
            status: dict[str, Any] = json.loads((root / "status.json").read_text())
            return status
    if not resume and root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise CheckpointError(f"{root}: exists; pass --resume to continue it, or choose another RUN")
    started = time.perf_counter()
    ds = Dataset(dataset_path)
    train_split, test_split = checked_splits(ds, config)
    fit = fit_onestep(ds, train_split, test_split, config.fold, seed=config.seed)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "config.json", json.dumps(config.to_dict(), indent=1, sort_keys=True) + "\n")
    atomic_write_text(root / "fit.json", json.dumps(fit.measured, indent=1, sort_keys=True) + "\n")
    samples = fit.measured["rows"]
    row = metrics_row(fit.net, ds, train_split, test_split, config, samples, 1, 0.0, started)
    tensors = {f"online.{k}": v for k, v in fit.net.state_dict().items()}
    save_checkpoint(root, config, (samples, 1, "finished"), 0.0, np.random.default_rng(config.seed), [row], tensors)
    extra = model_extra(config, dataset_path, ds, "finished", samples, agent_spec(ds, train_split))
    return finish_run(root, fit.net, extra | {"fit": fit.measured}, samples, 1, "finished")


def agent_spec(ds: Dataset, trajectories: Sequence[Trajectory]) -> dict[str, Any]:
    """What a live agent needs besides the weights, so that a model folder does without the dataset.

    The feature config (and its hash) that made the states, the step length, the action names and
    the one action model of the dataset's kinds fitted on the training split (its agent speakers'
    lengths and onset rate of each kind; laughs alone are one kind).
    """
    from backchannel.actions import ActionModel

    step_s = trajectories[0].step_s if trajectories else 0.025
    model = ActionModel(ds.kinds, step_s)
    if trajectories:
        rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in trajectories])
        codes, lengths = np.asarray(ds.actions[rows]), np.array([t.length for t in trajectories])
        model = ActionModel.fit(codes, lengths, ds.agent_speaking(rows), config=ds.kinds, step_s=step_s)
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
