"""A RUN folder, written alike by a run trained alone and by a run of a stack.

``config.json``; ``metrics.csv`` (:data:`METRICS`: the Bellman residual of paper eq. 5 and the mean Q on
both splits, every ``eval_every`` samples, and the row of a run that diverged); ``checkpoint/``
(``state.safetensors``: the learner's tensors; ``state.json``: the config, the position, the learning
rate and the sampler's RNG), replaced whole; ``tensorboard/`` mirroring the metrics; and at the end
``model/`` and ``status.json``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from backchannel._io import atomic_folder, atomic_text, atomic_write_text, is_temporary, previous_folder
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import CheckpointError, ParameterError
from backchannel.learn._checkpoint import save_network
from backchannel.learn._learner import Update
from backchannel.learn._networks import QNetwork

if TYPE_CHECKING:  # the loop's config; a RUN folder only reads it
    from backchannel.learn._config import TrainConfig

__all__ = [
    "METRICS",
    "Board",
    "bellman_residual",
    "diverged_row",
    "finish_run",
    "load_checkpoint",
    "metrics_row",
    "read_metrics",
    "remove_unstarted",
    "resolve_device",
    "resumable",
    "save_checkpoint",
    "set_up_torch",
]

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


class Board:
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
        else:  # only the rows that enter the metric and their successors, each once (stride 1: every row)
            rows = np.union1d(keep, keep + 1)
            x = torch.from_numpy(np.asarray(dataset.states[t.offset + rows], np.float32)).to(net.mean.device)
            q = net(x)[0].cpu().numpy()
            q_s.append(q[np.searchsorted(rows, keep)])
            q_n.append(q[np.searchsorted(rows, keep + 1)])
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
    return _row(samples, updates, loss_value, (tr, te, trq, teq), "ok", started)


def diverged_row(samples: int, updates: int, update: Update, status: str, started: float) -> dict[str, Any]:
    """The last row of ``metrics.csv`` of a run that diverged: its loss and mean Q, no residuals."""
    return _row(samples, updates, update.loss, (None, None, update.mean_q, None), status, started)


def _row(
    samples: int, updates: int, loss: float, values: tuple[float | None, ...], status: str, started: float
) -> dict[str, Any]:
    """A row of ``metrics.csv``, as printed: ``values`` the residuals and mean Qs (None: left blank)."""
    row: dict[str, Any] = {"samples": samples, "updates": updates, "loss": f"{loss:.6g}"}
    row |= {key: "" if v is None else f"{v:.6g}" for key, v in zip(METRICS[3:7], values, strict=True)}
    return row | {"seconds": f"{time.perf_counter() - started:.1f}", "status": status}


def load_checkpoint(root: Path, device: torch.device, take: Callable[[dict[str, torch.Tensor]], None]) -> None:
    """Hand the tensors of ``root/checkpoint`` to ``take`` (a learner's ``load_state_dict``), or a
    CheckpointError naming the file when they are unreadable or do not fit the run's networks."""
    where = root / "checkpoint" / "state.safetensors"
    try:
        take(load_file(str(where), device=str(device)))
    except Exception as exc:  # safetensors and load_state_dict raise several kinds for damaged files
        raise CheckpointError(
            f"{where}: expected the weights of this run's networks, found an unreadable or mismatched file "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from None


def resumable(root: Path, config: TrainConfig) -> dict[str, Any] | None:
    """The checkpoint state of the RUN at ``root`` to resume (``--resume``), checked; None for a restart.

    A RUN with no checkpoint is an error (nothing to resume: most often a mistyped path), except an
    empty folder or one that holds only the ``config.json`` of this very config (a run killed before
    its first checkpoint), which starts again from the beginning, as an uninterrupted run would; the
    temporaries of killed writes (a ``config.json`` killed while written, say) do not count.
    """
    where = root / "checkpoint" / "state.json"
    aside = previous_folder(root / "checkpoint")
    if not (root / "checkpoint").is_dir() and aside.is_dir():
        os.replace(aside, root / "checkpoint")  # killed while replacing it: the older checkpoint, complete
    if not (root / "checkpoint").is_dir():
        if root.is_dir() and all(is_temporary(entry.name) for entry in root.iterdir()):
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


def read_metrics(path: Path, samples: int) -> list[dict[str, Any]]:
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


def remove_unstarted(root: Path, fresh: bool) -> None:
    """Remove what a run that failed before its first checkpoint wrote (the folder too, if it made it)."""
    for name in ("config.json", "metrics.csv", "status.json"):
        (root / name).unlink(missing_ok=True)
    shutil.rmtree(root / "tensorboard", ignore_errors=True)
    if fresh and root.is_dir() and not any(root.iterdir()):
        root.rmdir()


def set_up_torch(device: str, threads: int | None) -> torch.device:
    """The device of :func:`resolve_device`, with PyTorch's CPU threads capped at ``threads`` (None: its choice)."""
    dev = resolve_device(device)
    if threads is not None and threads < 1:
        raise ParameterError(f"threads={threads}: expected a number of CPU threads >= 1 (or None: PyTorch's choice)")
    if threads is not None:
        torch.set_num_threads(threads)
    return dev


def save_checkpoint(
    root: Path,
    config: TrainConfig,
    position: tuple[int, int, str],
    lr: float,
    rng: np.random.Generator,
    rows: list[dict[str, Any]],
    tensors: dict[str, torch.Tensor],
) -> None:
    """The run's metrics, then its checkpoint at ``position`` (samples, updates, status).

    Metrics first: a run killed between the two resumes from the older checkpoint and drops the newer
    rows (it keeps rows up to its samples); the other order would lose rows it needs.
    """
    samples, updates, status = position
    with atomic_text(root / "metrics.csv") as f:
        w = csv.DictWriter(f, fieldnames=METRICS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    state = {"config": config.to_dict(), "samples": samples, "updates": updates, "status": status}
    state |= {"optimizer": {"lr": lr}, "numpy_rng": rng.bit_generator.state}
    with atomic_folder(root / "checkpoint") as tmp:  # replaced whole: a kill leaves the old one or the new one
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp / "state.safetensors"))
        (tmp / "state.json").write_text(json.dumps(state, indent=1, sort_keys=True, default=int))


def finish_run(
    root: Path,
    net: QNetwork,
    config: TrainConfig,
    dataset_path: str | os.PathLike[str],
    ds: Dataset,
    agent: dict[str, Any],
    position: tuple[int, int, str],
    **more: Any,
) -> dict[str, Any]:
    """Write ``RUN/model`` (the network, the run's outcome, its data, the ``agent`` spec and ``more``) and,
    last, ``status.json`` (whole or absent: reproduce skips a run that has it)."""
    samples, updates, status = position
    extra = {"status": status, "samples": samples, "fold": config.fold, "dataset": str(dataset_path)}
    extra |= {"dataset_identity": ds.manifest.identity, "train_config": config.to_dict(), "agent": agent} | more
    save_network(net, root / "model", extra=extra)
    result = {"status": status, "samples": samples, "updates": updates}
    atomic_write_text(root / "status.json", json.dumps(result, indent=1) + "\n")
    return result
