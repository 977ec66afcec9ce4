"""The training loop: batch Q-learning (or the supervised baseline) on one fold, with metrics and resume.

Reads top to bottom: config -> seeds -> data -> networks -> loop (update, target sync, metrics every
``eval_every`` samples, checkpoint every ``checkpoint_every``) -> final model. ``RUN/metrics.csv``
holds the paper's curves against training samples: the Bellman residual (paper eq. 5) and mean Q on
the training and the test split. A run killed or stopped resumes from its last checkpoint to the
same numbers (CPU, same seed). Divergence is a result: training stops and the status says where.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from backchannel._io import atomic_folder, atomic_text, atomic_write_text, previous_folder, remove_temporaries
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import CheckpointError, ParameterError
from backchannel.learn._checkpoint import load_network, save_network
from backchannel.learn._losses import LearnerConfig, q_loss, supervised_loss
from backchannel.learn._networks import NetworkConfig, QNetwork
from backchannel.learn._samplers import DecisionSampler, SequenceSampler, TupleSampler

__all__ = ["METRICS", "TrainConfig", "bellman_residual", "load_policy", "resolve_device", "train"]

METRICS = [
    "samples",
    "updates",
    "loss",
    "train_bellman_residual",
    "test_bellman_residual",
    "train_mean_q",
    "test_mean_q",
    "seconds",
    "status",
]


@dataclass(frozen=True)
class TrainConfig:
    """One training run: the model, the learner, the fold and the budget."""

    model: Literal["linear", "mlp", "fc-lstm", "lstm2", "supervised"] = "mlp"
    """a Q-network, or the supervised baseline (the MLP with softmax and cross-entropy)"""
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    fold: int = 0
    samples: int = 1_000_000
    """training transitions (a feed-forward batch counts its tuples, a sequence batch its loss steps)"""
    batch: int = 256
    """tuples per update (feed-forward)"""
    sequences: int = 32
    """windows per update (recurrent)"""
    seq_len: int = 80
    """L, steps per window (80 = 2 s)"""
    burn_in: int = 0
    """steps at the start of each window that only warm the LSTM"""
    lr: float = 3e-4
    """Adam's learning rate (chosen by experiment: docs/learning.md)"""
    target_update: int = 100
    """hard target sync every this many updates (chosen by experiment: docs/learning.md)"""
    polyak: float = 0.0
    """soft target update rate tau (0: hard updates)"""
    laugh_weight: float = 1.0
    """supervised baseline: weight of the laugh class in the cross-entropy"""
    eval_every: int = 100_000
    """samples between metric rows"""
    eval_rows: int = 200_000
    """at most this many rows of each split enter a metric (spread evenly; all when smaller)"""
    checkpoint_every: int | None = None
    """samples between checkpoints (None: a fifth of the run, at least ``eval_every``: ``checkpoint_interval``)"""
    seed: int = 0
    diverge_at: float = 1e5
    """|loss| or |mean Q| beyond this (or not finite) means divergence"""
    transitions: Literal["step", "decision"] = "step"
    """step: the paper's tuples, one per 25 ms; decision: the semi-MDP of the bout model (a bout's reward
    and discount accumulate over its length; feed-forward networks, trained alone: docs/kinds.md)"""

    def __post_init__(self) -> None:
        if self.model not in ("linear", "mlp", "fc-lstm", "lstm2", "supervised"):
            raise ParameterError(f"TrainConfig.model={self.model!r} must be linear|mlp|fc-lstm|lstm2|supervised")
        for name in ("samples", "batch", "sequences", "seq_len", "target_update", "eval_every", "eval_rows"):
            if getattr(self, name) < 1:
                raise ParameterError(f"TrainConfig.{name}={getattr(self, name)!r} must be >= 1")
        if self.checkpoint_interval < 1:
            raise ParameterError(f"TrainConfig.checkpoint_every={self.checkpoint_every!r} must be >= 1")
        if not 0 <= self.burn_in < self.seq_len:
            raise ParameterError(f"TrainConfig.burn_in={self.burn_in!r} must be in [0, seq_len)")
        if not 0 <= self.polyak <= 1:
            raise ParameterError(f"TrainConfig.polyak={self.polyak!r} must be in [0, 1]")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ParameterError(f"TrainConfig.lr={self.lr!r} must be a finite number > 0")
        if not (math.isfinite(self.laugh_weight) and self.laugh_weight > 0):
            raise ParameterError(f"TrainConfig.laugh_weight={self.laugh_weight!r} must be a finite number > 0")
        if self.fold < 0:
            raise ParameterError(f"TrainConfig.fold={self.fold!r} must be >= 0")
        if self.transitions not in ("step", "decision"):
            raise ParameterError(f"TrainConfig.transitions={self.transitions!r} must be step|decision")
        if self.transitions == "decision" and self.recurrent:
            raise ParameterError("TrainConfig.transitions='decision' is for feed-forward networks (linear, mlp)")

    @property
    def checkpoint_interval(self) -> int:
        """Samples between checkpoints."""
        return self.checkpoint_every or max(self.eval_every, self.samples // 5)

    @property
    def recurrent(self) -> bool:
        return self.model in ("fc-lstm", "lstm2")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; ``transitions`` only when not the default, so a run's config.json (and a resume's
        check of it) is what it was before decision transitions existed."""
        out = dataclasses.asdict(self)
        if out["transitions"] == "step":
            del out["transitions"]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        data = dict(data)
        data["learner"] = LearnerConfig(**data.get("learner", {}))
        return cls(**data)


def resolve_device(device: str) -> torch.device:
    """``auto`` is CUDA when a GPU is present and the CPU otherwise; ``cpu``/``cuda[:N]`` as given."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError:
        raise ParameterError(f"device {device!r}: expected auto, cpu or cuda[:N]") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ParameterError(f"device {device!r}: no CUDA GPU is available here (use auto or cpu)")
    if resolved.type not in ("cpu", "cuda"):
        raise ParameterError(f"device {device!r}: expected auto, cpu or cuda[:N]")
    return resolved


class _Board:
    """TensorBoard scalars beside metrics.csv (``RUN/tensorboard``); silent when tensorboard is absent."""

    def __init__(self, root: Path, enabled: bool, start: int) -> None:
        self.writer: Any = None
        if not enabled:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is a declared dependency; a trimmed install just loses the mirror
            return
        self.writer = SummaryWriter(str(root / "tensorboard"), purge_step=start or None)

    def row(self, row: dict[str, Any]) -> None:
        if self.writer is None:
            return
        for key in METRICS[2:-1]:
            if row.get(key) not in ("", None):
                self.writer.add_scalar(key, float(row[key]), int(row["samples"]))
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _network(config: TrainConfig, inputs: int, actions: int = 2) -> QNetwork:
    """The run's network: ``actions`` outputs, none plus each backchannel kind of the dataset."""
    kind = "mlp" if config.model == "supervised" else config.model
    return QNetwork(NetworkConfig(kind=kind, inputs=inputs, actions=actions))


@torch.no_grad()
def _q_over(net: QNetwork, dataset: Dataset, trajectories: list[Trajectory], limit: int) -> tuple[np.ndarray, ...]:
    """Q at every kept row and at its next row, with the actions and rewards (recurrent: stateful per dialog)."""
    q_s, q_n, acts, rews = [], [], [], []
    total = sum(t.length - 1 for t in trajectories)
    stride = max(1, math.ceil(total / limit))
    if net.recurrent and stride > 1:  # whole dialogs (stateful), so a subset of them rather than of rows
        trajectories = trajectories[::stride]
        stride = 1
    for t in trajectories:
        keep = np.arange(0, t.length - 1, stride)
        if net.recurrent:  # stateful over the whole dialog, as the agent runs
            x = torch.from_numpy(np.array(dataset.states[t.rows])).to(net.mean.device)  # the map is read-only
            q = net(x[None])[0][0].cpu()
            q_s.append(q[keep].numpy())
            q_n.append(q[keep + 1].numpy())
        else:  # only the rows that enter the metric, and their successors
            rows = t.offset + np.stack([keep, keep + 1], axis=1).ravel()
            x = torch.from_numpy(np.asarray(dataset.states[rows], np.float32)).to(net.mean.device)
            q = net(x)[0].cpu().reshape(len(keep), 2, -1)
            q_s.append(q[:, 0].numpy())
            q_n.append(q[:, 1].numpy())
        acts.append(np.asarray(dataset.actions[t.rows])[keep])
        rews.append(np.asarray(dataset.rewards[t.rows])[keep])
    return np.concatenate(q_s), np.concatenate(q_n), np.concatenate(acts), np.concatenate(rews)


def bellman_residual(
    net: QNetwork, dataset: Dataset, trajectories: list[Trajectory], *, gamma: float = 0.99, limit: int = 10**9
) -> tuple[float, float]:
    """Paper eq. 5 over a split, ``mean (Q(s, a) - [r + gamma max_a' Q(s', a')])^2``, and the mean Q(s, a)."""
    q, qn, a, r = _q_over(net, dataset, trajectories, limit)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged net's residual is inf: a result, not noise
        taken = q[np.arange(len(a)), a.astype(np.int64)].astype(np.float64)
        residual = taken - (r + gamma * qn.max(axis=1))
        return float(np.mean(residual**2)), float(np.mean(taken))


def metrics_row(
    net: QNetwork,
    ds: Dataset,
    train_split: list[Trajectory],
    test_split: list[Trajectory],
    config: TrainConfig,
    samples: int,
    updates: int,
    loss_value: float,
    started: float,
) -> dict[str, Any]:
    """One row of ``metrics.csv``: eq. 5's Bellman residual and the mean Q on both splits, as printed.

    Shared by a run trained alone and a run of a stack, whose rows must be the same text.
    """
    net.eval()
    gamma, limit = config.learner.gamma, config.eval_rows
    tr, trq = bellman_residual(net, ds, train_split, gamma=gamma, limit=limit)
    te, teq = bellman_residual(net, ds, test_split, gamma=gamma, limit=limit)
    net.train()
    return {
        "samples": samples,
        "updates": updates,
        "loss": f"{loss_value:.6g}",
        "train_bellman_residual": f"{tr:.6g}",
        "test_bellman_residual": f"{te:.6g}",
        "train_mean_q": f"{trq:.6g}",
        "test_mean_q": f"{teq:.6g}",
        "seconds": f"{time.perf_counter() - started:.1f}",
        "status": "ok",
    }


def _save_state(root: Path, state: dict[str, Any], tensors: dict[str, torch.Tensor]) -> None:
    """Replace ``root/checkpoint`` (weights and state) as a whole: a kill leaves the old one or the new one."""
    with atomic_folder(root / "checkpoint") as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp / "state.safetensors"))
        (tmp / "state.json").write_text(json.dumps(state, indent=1, sort_keys=True, default=int))


def _resumable(root: Path, config: TrainConfig) -> dict[str, Any] | None:
    """The checkpoint state of the RUN at ``root`` to resume (``--resume``), checked; None for a restart.

    A RUN with no checkpoint is an error (nothing to resume: most often a mistyped path), except an
    empty folder or one that holds only the ``config.json`` of this very config (a run killed before
    its first checkpoint), which starts again from the beginning, as an uninterrupted run would.
    """
    where = root / "checkpoint" / "state.json"
    aside = previous_folder(root / "checkpoint")
    if not (root / "checkpoint").is_dir() and aside.is_dir():
        os.replace(aside, root / "checkpoint")  # killed while replacing it: the older checkpoint, complete
    if not (root / "checkpoint").is_dir():
        if root.is_dir() and not any(root.iterdir()):
            return None  # made and killed before anything was written (a stack makes its runs' folders first)
        config_path = root / "config.json"
        if config_path.is_file():
            try:
                same = json.loads(config_path.read_text()) == json.loads(json.dumps(config.to_dict()))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                same = False
            if same:
                return None
        raise CheckpointError(
            f"{where}: expected a checkpoint to resume, found none; run without --resume to start afresh"
        )
    try:
        state: dict[str, Any] = json.loads(where.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(
            f"{where}: expected the checkpoint's JSON state, found an unreadable file ({exc})"
        ) from None
    kinds = {"config": dict, "samples": int, "updates": int, "status": str, "optimizer": dict, "numpy_rng": dict}
    wrong = [k for k, kind in kinds.items() if not isinstance(state, dict) or not isinstance(state.get(k), kind)]
    if not wrong and not isinstance(state["optimizer"].get("lr"), (int, float)):
        wrong = ["optimizer.lr"]
    if wrong:
        raise CheckpointError(
            f"{where}: expected the keys {', '.join(kinds)} with their types, found {', '.join(wrong)} missing or wrong"
        )
    try:  # the generator's own check of its state (PCG64: two uint64 and two flags)
        np.random.default_rng().bit_generator.state = state["numpy_rng"]
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise CheckpointError(
            f"{where}: expected numpy_rng to be the state of a PCG64 generator, found {type(exc).__name__}: {exc}"
        ) from None
    wanted = json.loads(json.dumps(config.to_dict()))
    if state["config"] != wanted:
        changed = sorted(k for k in set(wanted) | set(state["config"]) if wanted.get(k) != state["config"].get(k))
        shown = ", ".join(f"{k} {state['config'].get(k)!r} -> {wanted.get(k)!r}" for k in changed[:3])
        raise CheckpointError(
            f"{root}: was trained with another config ({shown}); resume with its settings, or start a new RUN"
        )
    return state


def _read_metrics(path: Path, samples: int) -> list[dict[str, Any]]:
    """The metric rows of a resumed run up to its checkpoint, or a CheckpointError naming the file."""
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames != METRICS:
                raise CheckpointError(f"{path}: expected the columns {','.join(METRICS)}, found {reader.fieldnames}")
            rows = []
            for line, row in enumerate(reader, start=2):
                try:
                    if int(row["samples"]) <= samples:
                        rows.append(row)
                except (TypeError, ValueError):
                    raise CheckpointError(
                        f"{path}:{line}: expected a whole number of samples, found {row['samples']!r}"
                    ) from None
            return rows
    except (OSError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: expected the run's metrics, found an unreadable file ({exc})") from None


def _remove_unstarted(root: Path, fresh: bool) -> None:
    """Remove what a run that failed before its first checkpoint wrote (the folder too, if it made it)."""
    for name in ("config.json", "metrics.csv", "status.json"):
        (root / name).unlink(missing_ok=True)
    shutil.rmtree(root / "tensorboard", ignore_errors=True)
    if fresh and root.is_dir() and not any(root.iterdir()):
        root.rmdir()


def _write_metrics(path: Path, rows: list[dict[str, Any]]) -> None:
    with atomic_text(path) as f:
        w = csv.DictWriter(f, fieldnames=METRICS, lineterminator="\n")
        w.writeheader()
        for row in rows:
            w.writerow(row)


def _checkpoint_state(
    config: TrainConfig, samples: int, updates: int, status: str, lr: float, rng: np.random.Generator
) -> dict[str, Any]:
    """The JSON half of a run's checkpoint (its tensors are the other half)."""
    return {
        "config": config.to_dict(),
        "samples": samples,
        "updates": updates,
        "status": status,
        "optimizer": {"lr": lr},
        "numpy_rng": rng.bit_generator.state,
    }


def _model_extra(
    config: TrainConfig,
    dataset_path: str | os.PathLike[str],
    ds: Dataset,
    train_split: list[Trajectory],
    status: str,
    samples: int,
) -> dict[str, Any]:
    """What ``RUN/model/model.json`` holds besides the network: the run's outcome, data and agent spec."""
    return {
        "status": status,
        "samples": samples,
        "fold": config.fold,
        "dataset": str(dataset_path),
        "dataset_identity": ds.manifest.identity,
        "train_config": config.to_dict(),
        "agent": agent_spec(ds, train_split),
    }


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
    dev = resolve_device(device)
    if threads is not None and threads < 1:
        raise ParameterError(f"threads={threads}: expected a number of CPU threads >= 1 (or None: PyTorch's choice)")
    if threads is not None:
        torch.set_num_threads(threads)
    root = Path(run)
    checkpoint_state = _resumable(root, config) if resume else None
    if resume:
        remove_temporaries(root)  # a checked run of ours: what its killed writes left behind
    if not resume and root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise CheckpointError(f"{root}: exists; pass --resume to continue it, or choose another RUN")

    # seeding, data, networks: everything checked before the RUN folder is made
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    ds = Dataset(dataset_path)
    train_split, test_split = ds.split(config.fold, "train"), ds.split(config.fold, "test")
    for part, split in (("train", train_split), ("test", test_split)):
        if not split:
            raise ParameterError(
                f"{ds.path / 'folds.json'}: fold {config.fold}: expected trajectories in its {part} split, found none"
            )
    dim = int(ds.states.shape[1])
    net = _network(config, dim, ds.n_actions)
    mean, std = ds.normalization(config.fold)
    net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    target = copy.deepcopy(net)
    bc = _network(config, dim, ds.n_actions) if config.learner.kind == "bcq" else None
    if bc is not None:
        bc.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    for module in (net, target, bc):
        if module is not None:
            module.to(dev)
    params = list(net.parameters()) + (list(bc.parameters()) if bc is not None else [])
    # fused Adam: one kernel for all parameters instead of a dozen small ops per tensor
    opt = torch.optim.Adam(params, lr=config.lr, fused=True)
    sampler: TupleSampler | SequenceSampler | DecisionSampler
    if config.transitions == "decision":
        sampler = DecisionSampler(ds, train_split, config.batch, config.learner.gamma)
        per_update = config.batch
    elif config.recurrent:
        sampler = SequenceSampler(ds, train_split, config.sequences, config.seq_len, config.burn_in)
        per_update = config.sequences * (config.seq_len - config.burn_in)
    else:
        sampler = TupleSampler(ds, train_split, config.batch)
        per_update = config.batch

    samples = updates = 0
    rows: list[dict[str, Any]] = []
    status = "running"
    if checkpoint_state is not None:
        state = checkpoint_state
        where = root / "checkpoint" / "state.safetensors"
        try:
            tensors = load_file(str(where), device=str(dev))
            net.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("online.")})
            target.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("target.")})
            if bc is not None:
                bc.load_state_dict({k[3:]: v for k, v in tensors.items() if k.startswith("bc.")})
            for i, p in enumerate(params):
                if f"opt.{i}.exp_avg" in tensors:
                    opt.state[p] = {
                        "step": tensors[f"opt.{i}.step"].float(),
                        "exp_avg": tensors[f"opt.{i}.exp_avg"],
                        "exp_avg_sq": tensors[f"opt.{i}.exp_avg_sq"],
                    }
            torch.set_rng_state(tensors["torch_rng"].cpu())
        except Exception as exc:  # safetensors and load_state_dict raise several kinds for damaged files
            raise CheckpointError(
                f"{where}: expected the weights of this run's networks, found an unreadable or mismatched file "
                f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
            ) from None
        opt.param_groups[0]["lr"] = state["optimizer"]["lr"]
        rng.bit_generator.state = state["numpy_rng"]
        samples, updates = state["samples"], state["updates"]
        rows = _read_metrics(root / "metrics.csv", samples)
        status = state["status"]
    fresh = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    try:
        atomic_write_text(root / "config.json", json.dumps(config.to_dict(), indent=1, sort_keys=True) + "\n")
        started = time.perf_counter()
        from tqdm import tqdm

        bar = tqdm(total=config.samples, initial=samples, unit="sample", unit_scale=True, disable=not progress)
        next_eval = (samples // config.eval_every + 1) * config.eval_every
        next_checkpoint = (samples // config.checkpoint_interval + 1) * config.checkpoint_interval
        loss_value = float("nan")
        board = _Board(root, tensorboard, samples)

        def metrics() -> dict[str, Any]:
            return metrics_row(net, ds, train_split, test_split, config, samples, updates, loss_value, started)

        def checkpoint() -> None:
            tensors = {f"online.{k}": v for k, v in net.state_dict().items()}
            tensors |= {f"target.{k}": v for k, v in target.state_dict().items()}
            if bc is not None:
                tensors |= {f"bc.{k}": v for k, v in bc.state_dict().items()}
            for i, p in enumerate(params):
                st = opt.state.get(p)
                if st:
                    tensors |= {
                        f"opt.{i}.step": st["step"],
                        f"opt.{i}.exp_avg": st["exp_avg"],
                        f"opt.{i}.exp_avg_sq": st["exp_avg_sq"],
                    }
            tensors["torch_rng"] = torch.get_rng_state()
            state = _checkpoint_state(config, samples, updates, status, opt.param_groups[0]["lr"], rng)
            # metrics first: a run killed between the two resumes from the older checkpoint and drops the
            # newer rows (it keeps rows up to its samples); the other order would lose rows it needs
            _write_metrics(root / "metrics.csv", rows)
            _save_state(root, state, tensors)

        # the loop
        while status == "running" and samples < config.samples:
            batch = sampler.sample(rng).to(dev)
            # gradients flow only through Q(s, .): s' goes through the online and target nets without them
            if config.recurrent:
                q_all, _ = net(batch.states)
                q, q_next_online = q_all[:, :-1], q_all[:, 1:].detach()
                with torch.no_grad():
                    q_next_target = target(batch.states)[0][:, 1:]
                # one pass of the imitation net over the window gives both s (with gradient) and s' (without)
                b_all = None if bc is None else bc(batch.states)[0]
                b = None if b_all is None else b_all[:, :-1]
                bn = None if b_all is None else b_all[:, 1:].detach()
            else:
                s0, s1 = batch.states[:, 0], batch.states[:, 1]
                q, _ = net(s0)
                with torch.no_grad():
                    if config.model == "supervised":  # cross-entropy at s only
                        q_next_online = q_next_target = q
                    else:
                        q_next_online = net(s1)[0] if config.learner.kind != "dqn" else q
                        q_next_target = target(s1)[0]
                    bn = None if bc is None else bc(s1)[0]
                b = None if bc is None else bc(s0)[0]
            if config.model == "supervised":
                loss = supervised_loss(q, batch.actions, laugh_weight=config.laugh_weight)
            else:
                loss, _ = q_loss(
                    config.learner,
                    q,
                    batch.actions,
                    batch.rewards,
                    q_next_online,
                    q_next_target,
                    batch.mask,
                    bc_logits=b,
                    bc_logits_next=bn,
                    discount=batch.discount,
                )
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            updates += 1
            samples += per_update
            bar.update(per_update)
            loss_value = float(loss.detach())
            mean_q = float(q.detach().mean())
            if progress and updates % 50 == 0:
                bar.set_postfix(loss=f"{loss_value:.4g}", q=f"{mean_q:.3g}", refresh=False)
            if (
                not (math.isfinite(loss_value) and math.isfinite(mean_q))
                or max(abs(loss_value), abs(mean_q)) > config.diverge_at
            ):
                status = f"diverged at sample {samples}"
                rows.append(
                    {
                        "samples": samples,
                        "updates": updates,
                        "loss": f"{loss_value:.6g}",
                        "train_bellman_residual": "",
                        "test_bellman_residual": "",
                        "train_mean_q": f"{mean_q:.6g}",
                        "test_mean_q": "",
                        "seconds": f"{time.perf_counter() - started:.1f}",
                        "status": status,
                    }
                )
                board.row(rows[-1])
                break
            if config.polyak > 0:
                with torch.no_grad():
                    for pt, po in zip(target.parameters(), net.parameters(), strict=True):
                        pt.mul_(1 - config.polyak).add_(config.polyak * po)
            elif updates % config.target_update == 0:
                target.load_state_dict(net.state_dict())
            if samples >= next_eval:
                rows.append(metrics())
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
        save_network(
            net,
            root / "model",
            extra=_model_extra(config, dataset_path, ds, train_split, status, samples),
        )
        result = {"status": status, "samples": samples, "updates": updates}
        # whole or absent: reproduce skips a run whose status.json exists
        atomic_write_text(root / "status.json", json.dumps(result, indent=1) + "\n")
        return result

    except BaseException:
        if checkpoint_state is None and not (root / "checkpoint").exists():
            _remove_unstarted(root, fresh)  # a run that failed before its first checkpoint leaves nothing behind
        raise


def agent_spec(ds: Dataset, trajectories: Sequence[Trajectory]) -> dict[str, Any]:
    """What a live agent needs besides the weights, so that a model folder does without the dataset.

    The feature config (and its hash) that made the states, the step length, and the action model
    fitted on the training split (its agent speakers' laugh lengths and onset rate; with several
    kinds, each kind's, and the action names, beside the laugh model's defaults).
    """
    from backchannel.actions import ActionModel

    step_s = trajectories[0].step_s if trajectories else 0.025
    model = ActionModel(step_s=step_s)
    spec: dict[str, Any] = {
        "features": (ds.manifest.config or {}).get("features"),  # None for an array-built dataset
        "feature_config_hash": ds.manifest.feature_config_hash,
        "step_s": step_s,
    }
    if trajectories:
        rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in trajectories])
        codes, lengths = np.asarray(ds.actions[rows]), np.array([t.length for t in trajectories])
        if ds.kinds.multi:
            kinds = ActionModel.fit(codes, lengths, ds.agent_speaking(rows), config=ds.kinds, step_s=step_s)
            spec["kind_model"] = kinds.to_dict()
            spec["actions"] = list(ds.action_names)
        else:
            model = ActionModel.fit(codes, lengths, step_s=step_s)
    spec["action_model"] = model.to_dict()
    return spec


def load_policy(run: str | os.PathLike[str]) -> QNetwork:
    """The trained network of a RUN (its ``model/``), in evaluation mode, taking raw states."""
    net = load_network(Path(run) / "model")
    net.eval()
    return net
