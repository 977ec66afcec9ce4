"""Many runs trained as one: the runs of one architecture as a single stacked model (issue 15).

A small Q-network's update is a few dozen small tensor operations, and on a CPU the cost of
dispatching them rivals their arithmetic. Runs that share a network shape (folds, seeds, and the
learners of one loss family: DQN, Double DQN and CQL, or the supervised baseline) are therefore
trained together: every weight gets a leading run dimension R, the layers become batched matrix
products (``torch.baddbmm``), the loss is the sum of the runs' own losses (so each run's gradient
is its own loss's) and one fused Adam step updates all of them (Adam is elementwise, so this *is*
per-run Adam; no gradient clipping is involved). Each run keeps its own sampler and seed (the same
batches as when trained alone), target sync, divergence check, metrics, checkpoint and RUN folder,
written in exactly the format of :func:`~backchannel.learn.train`: a stacked run's results equal
the same run trained alone to floating-point rounding, and either can resume the other's checkpoint.

Networks other than ``linear``, ``mlp`` (and ``supervised``) and ``fc-lstm``, and BCQ (which trains
a second, imitation network), train one at a time.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from backchannel._io import atomic_write_text, remove_temporaries
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import CheckpointError, ParameterError
from backchannel.learn._checkpoint import save_network
from backchannel.learn._networks import QNetwork
from backchannel.learn._samplers import Batch, SequenceSampler, TupleSampler, gather_tuples
from backchannel.learn._train import (
    TrainConfig,
    _Board,
    _checkpoint_state,
    _model_extra,
    _network,
    _read_metrics,
    _remove_unstarted,
    _resumable,
    _save_state,
    _write_metrics,
    metrics_row,
    resolve_device,
    train,
)

__all__ = ["StackedQNetwork", "run_name", "stack_groups", "train_many"]

STACKED_NETWORKS = ("linear", "mlp", "fc-lstm")


class StackedQNetwork:
    """R Q-networks of one shape as one: each weight of :class:`QNetwork` with a leading run dimension.

    Built from R networks (their weights copied, in their order); :meth:`forward` maps normalised
    states (R, B, inputs) to Q-values (R, B, actions) -- recurrent: time-major (R, L, B, inputs), from
    a zero state, to (R, B, L, actions); :meth:`state_dict` gives run r's weights under
    :class:`QNetwork`'s names, so a run's checkpoint and model are the same files as when it trains alone.

    A trained stack (``requires_grad``) keeps each run's weights in one flat tensor of its own, the
    optimizer's parameters, and stacks them per forward pass (a copy of a few hundred kB): fused Adam
    then treats every run alike whatever R is (its vectorised body and scalar tail would otherwise fall
    on other elements for another R), so a run's numbers do not depend on which runs share its stack.
    """

    def __init__(self, networks: Sequence[QNetwork], *, requires_grad: bool) -> None:
        config = networks[0].config
        if config.kind not in STACKED_NETWORKS or any(n.config != config for n in networks):
            raise ParameterError(f"a stack takes networks of one shape among {', '.join(STACKED_NETWORKS)}")
        self.config = config
        first = dict(networks[0].named_parameters())
        self.names = list(first)
        self.shapes = [tuple(first[name].shape) for name in self.names]
        sizes = [first[name].numel() for name in self.names]
        self.offsets = [sum(sizes[:i]) for i in range(len(sizes))]
        self.sizes = sizes
        self.flats: list[torch.Tensor] = []
        self.stacked: list[torch.Tensor] = []
        if requires_grad:
            self.flats = [
                torch.cat([p.detach().reshape(-1) for p in n.parameters()]).requires_grad_() for n in networks
            ]
        else:
            self.stacked = [
                torch.stack([dict(n.named_parameters())[name].detach() for n in networks]) for name in self.names
            ]
        self.mean = torch.stack([n.mean for n in networks])  # (R, inputs)
        self.std = torch.stack([n.std for n in networks])

    def __len__(self) -> int:
        return len(self.mean)

    def _view(self, flat: torch.Tensor, i: int) -> torch.Tensor:
        return flat[self.offsets[i] : self.offsets[i] + self.sizes[i]].view(self.shapes[i])

    def weights(self) -> dict[str, torch.Tensor]:
        """Every weight stacked, (R, *shape), by :class:`QNetwork`'s name (through the flat tensors' graph)."""
        if not self.flats:
            return dict(zip(self.names, self.stacked, strict=True))
        # one stack and one split: their backward is one cat and views (a slice per run and weight
        # would write a zero-filled flat tensor each)
        pieces = torch.split(torch.stack(self.flats), self.sizes, dim=1)
        r = len(self.flats)
        return {name: piece.view(r, *shape) for name, piece, shape in zip(self.names, pieces, self.shapes, strict=True)}

    def normalize_(self, x: torch.Tensor) -> torch.Tensor:
        """(x - mean) / std of each run's raw states x (R, ..., inputs), as :class:`QNetwork` computes it,
        in place (a fresh tensor of a whole stack's batch costs more in page faults than the arithmetic)."""
        shape = (len(self),) + (1,) * (x.dim() - 2) + (x.shape[-1],)
        return x.sub_(self.mean.view(shape)).div_(self.std.view(shape))

    def forward(self, z: torch.Tensor, weights: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Q-values of normalised states z (see the class docstring for the shapes); ``weights`` as
        :meth:`weights` gives them (stacked once per update when two passes share them)."""
        p = self.weights() if weights is None else weights

        def linear(x: torch.Tensor, prefix: str) -> torch.Tensor:
            return torch.baddbmm(p[f"{prefix}.bias"].unsqueeze(1), x, p[f"{prefix}.weight"].transpose(1, 2))

        kind = self.config.kind
        if kind == "linear":
            return linear(z, "body")
        if kind == "mlp":
            h = linear(z, "body.0").relu_()  # in place: a fresh (R, B, 100) costs page faults
            h = linear(h, "body.2").relu_()
            return linear(h, "body.4")
        r, steps, b, _ = z.shape
        h_all = self._lstm(p, z.view(r, steps * b, -1), steps, b)
        h = linear(h_all, "head.0").relu_()
        return linear(h, "head.2").view(r, steps, b, -1).transpose(1, 2)

    def _lstm(self, p: dict[str, torch.Tensor], z: torch.Tensor, steps: int, batch: int) -> torch.Tensor:
        """nn.LSTM's recurrence (gates i, f, g, o) for every run at once, time-major: (R, L * B, H) out."""
        hidden = self.config.hidden1
        bias = (p["lstm.bias_ih_l0"] + p["lstm.bias_hh_l0"]).unsqueeze(1)
        gates_x = torch.baddbmm(bias, z, p["lstm.weight_ih_l0"].transpose(1, 2)).view(len(self), steps, batch, -1)
        w_hh = p["lstm.weight_hh_l0"].transpose(1, 2)
        outs = []
        h = c = None
        # unbind, not gates_x[:, t]: the backward of a slice writes a whole zero tensor per step
        for x_t in gates_x.unbind(1):
            gates = x_t if h is None else torch.baddbmm(x_t, h, w_hh)
            i, f, g, o = gates.chunk(4, dim=-1)
            i, f, o, g = i.sigmoid(), f.sigmoid(), o.sigmoid(), g.tanh()
            c = i * g if c is None else f * c + i * g
            h = o * c.tanh()
            outs.append(h)
        return torch.stack(outs, dim=1).view(len(self), steps * batch, hidden)

    def parameter(self, run: int, i: int) -> torch.Tensor:
        """Run ``run``'s i-th weight (in :class:`QNetwork`'s parameter order), a view."""
        return self._view(self.flats[run], i) if self.flats else self.stacked[i][run]

    def state_dict(self, run: int) -> dict[str, torch.Tensor]:
        """Run ``run``'s weights and normalisation under :class:`QNetwork`'s names (copies)."""
        out = {"mean": self.mean[run].clone(), "std": self.std[run].clone()}
        return out | {name: self.parameter(run, i).detach().clone() for i, name in enumerate(self.names)}

    @torch.no_grad()
    def copy_from(self, other: StackedQNetwork, runs: Sequence[int]) -> None:
        """A hard target sync: these runs' weights become ``other``'s."""
        for r in runs:
            for i in range(len(self.names)):
                self.parameter(r, i).copy_(other.parameter(r, i))

    @torch.no_grad()
    def soft_update(self, other: StackedQNetwork, run: int, tau: float) -> None:
        """Polyak averaging of one run, as :func:`train` does it."""
        for i in range(len(self.names)):
            self.parameter(run, i).mul_(1 - tau).add_(tau * other.parameter(run, i))


def run_name(model: str, learner: str, fold: int, seed: int) -> str:
    """The RUN folder of one combination of ``backchannel train --model A,B ...``: ``MODEL-LEARNER-foldK-seedS``."""
    return f"{model}-{learner}-fold{fold}-seed{seed}"


def _family(config: TrainConfig) -> str | None:
    """Runs stack with the runs of their family: Q-learners (DQN, Double DQN, CQL) or supervised; None: alone."""
    if config.transitions != "step":  # the stacked sampler draws per-step tuples
        return None
    if config.model == "supervised":
        return "supervised"
    if config.model not in STACKED_NETWORKS or config.learner.kind == "bcq":
        return None
    return "q"


def _stack_key(config: TrainConfig) -> tuple[Any, ...] | None:
    """What runs must share to train as one: network, loss family, batch shape, learning rate and budget."""
    family = _family(config)
    if family is None:
        return None
    shape = (config.sequences, config.seq_len, config.burn_in) if config.recurrent else (config.batch,)
    return (config.model if family == "q" else "mlp", family, shape, config.lr, config.samples)


def stack_groups(configs: Sequence[TrainConfig]) -> list[list[int]]:
    """The indices of ``configs`` grouped into the runs that train stacked (groups of one train alone).

    Runs stack when they share the network shape, the loss family (DQN, Double DQN and CQL; or the
    supervised baseline), the batch shape, the learning rate and the number of samples; folds, seeds,
    learners of the family, discount, TD loss, target syncs and evaluation settings may differ.
    Groups keep the order of first appearance.
    """
    groups: dict[Any, list[int]] = {}
    for i, config in enumerate(configs):
        key = _stack_key(config)
        groups.setdefault(("alone", i) if key is None else key, []).append(i)
    return list(groups.values())


@dataclass
class _Member:
    """One run of a stack: its folder, data stream and bookkeeping (what :func:`train` keeps in locals)."""

    root: Path
    config: TrainConfig
    net: QNetwork
    target: QNetwork
    rng: np.random.Generator
    sampler: TupleSampler | SequenceSampler
    train_split: list[Trajectory]
    test_split: list[Trajectory]
    torch_rng: torch.Tensor
    checkpoint_state: dict[str, Any] | None
    opt_tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    samples: int = 0
    updates: int = 0
    status: str = "running"
    rows: list[dict[str, Any]] = field(default_factory=list)
    loss_value: float = float("nan")
    fresh: bool = True
    live: bool = True
    board: _Board | None = None
    next_eval: int = 0
    next_checkpoint: int = 0


def _position(root: Path, config: TrainConfig, resume: bool) -> tuple[int, int, str]:
    """Where a run stands: (samples, updates, status) of its checkpoint, or the start."""
    state = _resumable(root, config) if resume else None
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
            _resumable(root, config)
        elif root.exists() and (not root.is_dir() or any(root.iterdir())):
            raise CheckpointError(f"{root}: exists; pass --resume to continue it, or choose another RUN")
    configs = [config for _, config in runs]
    if runs:  # the data each run needs, checked before any trains (a product fails whole or not at all)
        resolve_device(device)
        ds = Dataset(dataset_path)
        for config in configs:
            _data(ds, config)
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
            alone = not stack or _family(configs[members[0]]) is None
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
        return _train_stacked(dataset_path, [(Path(r), c, again) for r, c, again in members], **options)
    return [train(dataset_path, Path(r), c, resume=again, **options) for r, c, again in members]


def _data(
    ds: Dataset, config: TrainConfig
) -> tuple[list[Trajectory], list[Trajectory], TupleSampler | SequenceSampler]:
    """A run's training and test splits and its sampler, checked as :func:`train` checks them."""
    train_split, test_split = ds.split(config.fold, "train"), ds.split(config.fold, "test")
    for part, split in (("train", train_split), ("test", test_split)):
        if not split:
            raise ParameterError(
                f"{ds.path / 'folds.json'}: fold {config.fold}: expected trajectories in its {part} split, found none"
            )
    if config.recurrent:
        return (
            train_split,
            test_split,
            SequenceSampler(ds, train_split, config.sequences, config.seq_len, config.burn_in),
        )
    return train_split, test_split, TupleSampler(ds, train_split, config.batch)


def _member(
    ds: Dataset, root: Path, config: TrainConfig, resume: bool, dev: torch.device, dataset_path: Any
) -> _Member:
    """A run set up as :func:`train` sets it up: seeded, its networks, sampler and (resumed) state."""
    checkpoint_state = _resumable(root, config) if resume else None
    if resume:
        remove_temporaries(root)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    train_split, test_split, sampler = _data(ds, config)
    net = _network(config, int(ds.states.shape[1]), ds.n_actions)
    mean, std = ds.normalization(config.fold)
    net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    target = copy.deepcopy(net)
    net.to(dev)
    target.to(dev)
    m = _Member(root, config, net, target, rng, sampler, train_split, test_split, torch.get_rng_state(), None)
    m.checkpoint_state = checkpoint_state
    if checkpoint_state is not None:
        where = root / "checkpoint" / "state.safetensors"
        try:
            tensors = load_file(str(where), device=str(dev))
            net.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("online.")})
            target.load_state_dict({k[7:]: v for k, v in tensors.items() if k.startswith("target.")})
            m.opt_tensors = {k: v for k, v in tensors.items() if k.startswith("opt.")}
            m.torch_rng = tensors["torch_rng"].cpu()
        except Exception as exc:  # safetensors and load_state_dict raise several kinds for damaged files
            raise CheckpointError(
                f"{where}: expected the weights of this run's networks, found an unreadable or mismatched file "
                f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
            ) from None
        rng.bit_generator.state = checkpoint_state["numpy_rng"]
        m.samples, m.updates = checkpoint_state["samples"], checkpoint_state["updates"]
        m.rows = _read_metrics(root / "metrics.csv", m.samples)
        m.status = checkpoint_state["status"]
    m.fresh = not root.exists()
    return m


class _Losses:
    """Each run's loss (R,), as :func:`~backchannel.learn.q_loss` or ``supervised_loss`` gives it alone;
    the runs' learner settings become per-run constants once."""

    def __init__(self, members: list[_Member], family: str, dims: int, device: torch.device) -> None:
        learners = [m.config.learner for m in members]
        shape = (-1,) + (1,) * dims

        def per_run(values: Sequence[float | bool], dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.tensor(values, dtype=dtype, device=device).view(shape)

        self.family, self.dims = family, tuple(range(1, dims + 1))
        self.laugh_weight = per_run([m.config.laugh_weight for m in members])
        self.kinds = {lc.kind for lc in learners}
        self.is_dqn = per_run([lc.kind == "dqn" for lc in learners], torch.bool)
        gammas = {lc.gamma for lc in learners}
        self.gamma: float | torch.Tensor = (
            next(iter(gammas)) if len(gammas) == 1 else per_run([lc.gamma for lc in learners])
        )
        self.td_kinds = {lc.td_loss for lc in learners}
        self.is_huber = per_run([lc.td_loss == "huber" for lc in learners], torch.bool)
        self.alpha = per_run([lc.cql_alpha if lc.kind == "cql" else 0.0 for lc in learners]).view(-1)
        self.one = torch.ones((), device=device)

    def __call__(
        self, q: torch.Tensor, q_next_online: torch.Tensor, q_next_target: torch.Tensor, batch: Batch
    ) -> torch.Tensor:
        dims, actions = self.dims, batch.actions
        if self.family == "supervised":
            w = torch.where(actions > 0, self.laugh_weight, self.one)  # every kind alike against none
            nll = -F.log_softmax(q, dim=-1).gather(-1, actions.unsqueeze(-1)).squeeze(-1)
            return (w * nll).sum(dims) / w.sum(dims)
        with torch.no_grad():
            nxt_max = q_next_target.max(dim=-1).values if "dqn" in self.kinds else None
            nxt_double = None
            if self.kinds - {"dqn"}:
                nxt_double = q_next_target.gather(-1, q_next_online.argmax(dim=-1, keepdim=True)).squeeze(-1)
            if nxt_max is None or nxt_double is None:
                nxt = nxt_max if nxt_double is None else nxt_double
            else:
                nxt = torch.where(self.is_dqn, nxt_max, nxt_double)
            assert nxt is not None
            y = batch.rewards + self.gamma * nxt
        q_taken = q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        m = batch.mask.float()
        count = m.sum(dims).clamp(min=1.0)
        huber = F.smooth_l1_loss(q_taken, y, reduction="none") if "huber" in self.td_kinds else None
        mse = (q_taken - y) ** 2 if "mse" in self.td_kinds else None
        if huber is None or mse is None:
            err = huber if mse is None else mse
        else:
            err = torch.where(self.is_huber, huber, mse)
        assert err is not None
        total = (err * m).sum(dims) / count
        if "cql" in self.kinds:
            conservative = ((torch.logsumexp(q, dim=-1) - q_taken) * m).sum(dims) / count
            total = total + self.alpha * conservative
        return total


def _checkpoint(m: _Member, online: StackedQNetwork, target: StackedQNetwork, opt: torch.optim.Adam, r: int) -> None:
    """Run r's checkpoint, the same files as :func:`train` writes (metrics first, for the same reason)."""
    tensors = {f"online.{k}": v for k, v in online.state_dict(r).items()}
    tensors |= {f"target.{k}": v for k, v in target.state_dict(r).items()}
    st = opt.state.get(online.flats[r])
    if st:
        for i in range(len(online.names)):
            tensors |= {
                f"opt.{i}.step": st["step"].clone(),
                f"opt.{i}.exp_avg": online._view(st["exp_avg"], i).clone(),
                f"opt.{i}.exp_avg_sq": online._view(st["exp_avg_sq"], i).clone(),
            }
    tensors["torch_rng"] = m.torch_rng
    state = _checkpoint_state(m.config, m.samples, m.updates, m.status, opt.param_groups[0]["lr"], m.rng)
    _write_metrics(m.root / "metrics.csv", m.rows)
    _save_state(m.root, state, tensors)


def _finish(
    m: _Member,
    online: StackedQNetwork,
    target: StackedQNetwork,
    opt: torch.optim.Adam,
    r: int,
    ds: Dataset,
    dataset_path: Any,
) -> dict[str, Any]:
    """Run r's last checkpoint, model and status, as :func:`train` ends."""
    if m.status == "running":
        m.status = "finished"
    _checkpoint(m, online, target, opt, r)
    m.net.load_state_dict(online.state_dict(r))
    save_network(
        m.net, m.root / "model", extra=_model_extra(m.config, dataset_path, ds, m.train_split, m.status, m.samples)
    )
    result = {"status": m.status, "samples": m.samples, "updates": m.updates}
    atomic_write_text(m.root / "status.json", json.dumps(result, indent=1) + "\n")
    if m.board is not None:
        m.board.close()
    m.live = False
    return result


def _metrics_row(m: _Member, online: StackedQNetwork, r: int, ds: Dataset, started: float) -> dict[str, Any]:
    m.net.load_state_dict(online.state_dict(r))
    return metrics_row(m.net, ds, m.train_split, m.test_split, m.config, m.samples, m.updates, m.loss_value, started)


def _train_stacked(
    dataset_path: str | os.PathLike[str],
    runs: Sequence[tuple[Path, TrainConfig, bool]],
    *,
    progress: bool,
    device: str,
    tensorboard: bool,
    threads: int | None,
) -> list[dict[str, Any]]:
    """Train runs of one stack key standing at the same point as one stacked model (see the module)."""
    dev = resolve_device(device)
    if threads is not None and threads < 1:
        raise ParameterError(f"threads={threads}: expected a number of CPU threads >= 1 (or None: PyTorch's choice)")
    if threads is not None:
        torch.set_num_threads(threads)
    ds = Dataset(dataset_path)
    members = [_member(ds, root, config, resume, dev, dataset_path) for root, config, resume in runs]
    first = members[0].config
    family = "supervised" if first.model == "supervised" else "q"
    online = StackedQNetwork([m.net for m in members], requires_grad=True)
    target = StackedQNetwork([m.target for m in members], requires_grad=False)
    opt = torch.optim.Adam(online.flats, lr=first.lr, fused=True)
    if members[0].checkpoint_state is not None:
        count = len(online.names)
        for m, flat in zip(members, online.flats, strict=True):
            t = m.opt_tensors
            if all(f"opt.{i}.exp_avg" in t for i in range(count)):
                opt.state[flat] = {
                    "step": t["opt.0.step"].float(),
                    "exp_avg": torch.cat([t[f"opt.{i}.exp_avg"].reshape(-1) for i in range(count)]),
                    "exp_avg_sq": torch.cat([t[f"opt.{i}.exp_avg_sq"].reshape(-1) for i in range(count)]),
                }
        opt.param_groups[0]["lr"] = members[0].checkpoint_state["optimizer"]["lr"]
    per_update = first.sequences * (first.seq_len - first.burn_in) if first.recurrent else first.batch
    for m in members:
        m.root.mkdir(parents=True, exist_ok=True)
    try:
        for m in members:
            atomic_write_text(m.root / "config.json", json.dumps(m.config.to_dict(), indent=1, sort_keys=True) + "\n")
            m.board = _Board(m.root, tensorboard, m.samples)
            m.next_eval = (m.samples // m.config.eval_every + 1) * m.config.eval_every
            m.next_checkpoint = (m.samples // m.config.checkpoint_interval + 1) * m.config.checkpoint_interval
        started = time.perf_counter()
        from tqdm import tqdm

        samples, updates = members[0].samples, members[0].updates
        bar = tqdm(
            total=first.samples * len(members),
            initial=samples * len(members),
            unit="sample",
            unit_scale=True,
            disable=not progress,
        )
        results: dict[int, dict[str, Any]] = {}
        need_online_next = family == "q" and any(m.config.learner.kind != "dqn" for m in members)
        mean_dims: tuple[int, ...] = (1, 2, 3) if first.recurrent else (1, 2)
        losses = _Losses(members, family, 2 if first.recurrent else 1, dev)
        # one buffer for every run's batch, each sampler writing its slice: (R, 2, B, D) s then s',
        # recurrent time-major (R, L + 1, B, D), so that each step of the recurrence reads contiguous rows
        dim = int(ds.states.shape[1])
        shape = (first.seq_len + 1, first.sequences) if first.recurrent else (2, first.batch)
        buffer = torch.empty((len(members), *shape, dim), dtype=torch.float32)
        slices = (
            buffer.numpy().transpose(0, 2, 1, 3) if first.recurrent else buffer.numpy()
        )  # samplers write (B, L + 1)
        mask = torch.ones(
            (len(members), first.sequences, first.seq_len) if first.recurrent else (len(members), first.batch),
            dtype=torch.bool,
        )
        if first.recurrent:
            mask[:, :, : first.burn_in] = False

        # the loop: one update of every run
        while any(m.live for m in members) and samples < first.samples:
            if first.recurrent:
                drawn = [m.sampler.sample_into(m.rng, slices[r]) for r, m in enumerate(members)]  # type: ignore[union-attr]
                actions, rewards = np.stack([a for a, _ in drawn]), np.stack([w for _, w in drawn])
            else:
                rows = np.stack([m.sampler.draw(m.rng) for m in members])  # type: ignore[union-attr]
                actions, rewards = gather_tuples(ds, rows, slices)
            batch = Batch(buffer, torch.from_numpy(actions), torch.from_numpy(rewards), mask).to(dev)
            z = online.normalize_(batch.states)  # the target's normalisation is the same buffers
            weights = online.weights()
            if first.recurrent:
                q_all = online.forward(z, weights)
                q, q_next_online = q_all[:, :, :-1], q_all[:, :, 1:].detach()
                with torch.no_grad():
                    q_next_target = target.forward(z)[:, :, 1:]
            else:
                s0, s1 = z[:, 0], z[:, 1]
                q = online.forward(s0, weights)
                with torch.no_grad():
                    if family == "supervised":
                        q_next_online = q_next_target = q
                    else:
                        q_next_online = online.forward(s1, weights) if need_online_next else q
                        q_next_target = target.forward(s1)
            loss = losses(q, q_next_online, q_next_target, batch)
            opt.zero_grad()
            loss.sum().backward()  # type: ignore[no-untyped-call]
            opt.step()
            updates += 1
            samples += per_update
            bar.update(per_update * len(members))
            loss_values, mean_qs = torch.stack([loss.detach(), q.detach().mean(dim=mean_dims)]).tolist()
            due: list[int] = []
            for r, m in enumerate(members):
                if not m.live:
                    continue
                m.samples, m.updates, m.loss_value = samples, updates, loss_values[r]
                mean_q = mean_qs[r]
                c = m.config
                if (
                    not (math.isfinite(m.loss_value) and math.isfinite(mean_q))
                    or max(abs(m.loss_value), abs(mean_q)) > c.diverge_at
                ):
                    m.status = f"diverged at sample {samples}"
                    m.rows.append(
                        {
                            "samples": samples,
                            "updates": updates,
                            "loss": f"{m.loss_value:.6g}",
                            "train_bellman_residual": "",
                            "test_bellman_residual": "",
                            "train_mean_q": f"{mean_q:.6g}",
                            "test_mean_q": "",
                            "seconds": f"{time.perf_counter() - started:.1f}",
                            "status": m.status,
                        }
                    )
                    assert m.board is not None
                    m.board.row(m.rows[-1])
                    results[r] = _finish(m, online, target, opt, r, ds, dataset_path)  # its slice trains on, unused
                    continue
                if c.polyak > 0:
                    target.soft_update(online, r, c.polyak)
                elif updates % c.target_update == 0:
                    due.append(r)
            if due:
                target.copy_from(online, due)
            for r, m in enumerate(members):
                if not m.live:
                    continue
                if samples >= m.next_eval:
                    m.rows.append(_metrics_row(m, online, r, ds, started))
                    assert m.board is not None
                    m.board.row(m.rows[-1])
                    m.next_eval += m.config.eval_every
                if samples >= m.next_checkpoint:
                    _checkpoint(m, online, target, opt, r)
                    m.next_checkpoint += m.config.checkpoint_interval
        bar.close()
        for r, m in enumerate(members):
            if m.live:
                results[r] = _finish(m, online, target, opt, r, ds, dataset_path)
        return [results[r] for r in range(len(members))]
    except BaseException:
        for m in members:
            if m.checkpoint_state is None and not (m.root / "checkpoint").exists():
                _remove_unstarted(m.root, m.fresh)
        raise
