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
import functools
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from backchannel._io import atomic_write_text, remove_temporaries
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import CheckpointError, ParameterError
from backchannel.learn._learner import Update, adam_tensors, load_adam, network, q_values
from backchannel.learn._losses import StackedLosses
from backchannel.learn._networks import QNetwork
from backchannel.learn._run import (
    Board,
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
from backchannel.learn._samplers import Batch, DecisionSampler, SequenceSampler, TupleSampler, gather_tuples
from backchannel.learn._train import TrainConfig, agent_spec, train, training_data

__all__ = ["StackedLearner", "StackedQNetwork", "run_name", "stack_groups", "train_many"]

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

    def split(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """A flat tensor of one run's (its weights, or a moment of them) as views in :class:`QNetwork`'s shapes."""
        return [self._view(flat, i) for i in range(len(self.names))]

    @torch.no_grad()
    def load_run(self, run: int, weights: dict[str, torch.Tensor]) -> None:
        """Run ``run``'s weights and normalisation become ``weights`` (:meth:`state_dict`'s names, all of them)."""
        if set(weights) != {"mean", "std", *self.names}:
            raise KeyError(
                f"expected the weights {', '.join(['mean', 'std', *self.names])}, found {', '.join(weights)}"
            )
        for name, into in [("mean", self.mean[run]), ("std", self.std[run])] + [
            (name, self.parameter(run, i)) for i, name in enumerate(self.names)
        ]:
            if weights[name].shape != into.shape:  # copy_ would broadcast
                raise ValueError(f"{name}: expected the shape {tuple(into.shape)}, found {tuple(weights[name].shape)}")
            into.copy_(weights[name])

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
    """the run's network alone: built and seeded as :func:`train` builds it, then its weights for metrics"""
    target: QNetwork
    rng: np.random.Generator
    sampler: TupleSampler | SequenceSampler
    per_update: int
    train_split: list[Trajectory]
    test_split: list[Trajectory]
    torch_rng: torch.Tensor
    checkpoint_state: dict[str, Any] | None
    samples: int = 0
    updates: int = 0
    status: str = "running"
    rows: list[dict[str, Any]] = field(default_factory=list)
    step: Update = Update(float("nan"), float("nan"))
    fresh: bool = True
    live: bool = True
    board: Board | None = None
    next_eval: int = 0
    next_checkpoint: int = 0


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


def _member(ds: Dataset, root: Path, config: TrainConfig, resume: bool, dev: torch.device) -> _Member:
    """A run set up as :func:`train` sets it up: seeded, its networks and sampler, its resumed position."""
    checkpoint_state = resumable(root, config) if resume else None
    if resume:
        remove_temporaries(root)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    train_split, test_split, sampler, per_update = training_data(ds, config)
    assert not isinstance(sampler, DecisionSampler)  # a stack takes step transitions only (_family)
    net = network(config, int(ds.states.shape[1]), ds.n_actions)
    mean, std = ds.normalization(config.fold)
    net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
    target = copy.deepcopy(net)
    net.to(dev)
    target.to(dev)
    m = _Member(
        root, config, net, target, rng, sampler, per_update, train_split, test_split, torch.get_rng_state(), None
    )
    m.checkpoint_state = checkpoint_state
    if checkpoint_state is not None:
        rng.bit_generator.state = checkpoint_state["numpy_rng"]
        m.samples, m.updates = checkpoint_state["samples"], checkpoint_state["updates"]
        m.rows = read_metrics(root / "metrics.csv", m.samples)
        m.status = checkpoint_state["status"]
    m.fresh = not root.exists()
    return m


class StackedLearner:
    """The learners of R runs as one: :class:`~backchannel.learn._learner.Learner`'s stacked form.

    The same methods, each for every run or for run ``r``: :meth:`update` (the Q-values of
    :func:`~backchannel.learn._learner.q_values` through :class:`StackedQNetwork`, the loss of
    :class:`~backchannel.learn._losses.StackedLosses`, whose docstring says why it is a vectorised form
    of its own, and one fused Adam step), :meth:`sync_target`, :meth:`state_dict` and
    :meth:`load_state_dict` (a checkpoint's tensors, the very ones :class:`Learner` gives and takes).
    """

    def __init__(
        self,
        configs: Sequence[TrainConfig],
        nets: Sequence[QNetwork],
        targets: Sequence[QNetwork],
        torch_rngs: Sequence[torch.Tensor],
        device: torch.device,
    ) -> None:
        first = configs[0]
        self.configs = list(configs)
        self.recurrent = first.recurrent
        self.family: Literal["q", "supervised"] = "supervised" if first.model == "supervised" else "q"
        self.online = StackedQNetwork(nets, requires_grad=True)
        self.target = StackedQNetwork(targets, requires_grad=False)
        self.opt = torch.optim.Adam(self.online.flats, lr=first.lr, fused=True)
        self.torch_rngs = list(torch_rngs)
        self.losses = StackedLosses(
            self.family,
            [c.learner for c in configs],
            [c.laugh_weight for c in configs],
            2 if self.recurrent else 1,
            device,
        )
        self.online_next = self.family == "q" and any(c.learner.kind != "dqn" for c in configs)

    def update(self, batch: Batch) -> list[Update]:
        """One gradient step of every run on its slice of ``batch`` (raw states, normalised here in place)."""
        z = self.online.normalize_(batch.states)  # the target's normalisation is the same buffers
        weights = self.online.weights()  # stacked once for the two passes of the online network
        q, q_next_online, q_next_target = q_values(
            lambda x: self.online.forward(x, weights),
            self.target.forward,
            z,
            recurrent=self.recurrent,
            online_next=self.online_next,
            supervised=self.family == "supervised",
        )
        loss = self.losses(q, q_next_online, q_next_target, batch.actions, batch.rewards, batch.mask)
        self.opt.zero_grad()
        loss.sum().backward()  # type: ignore[no-untyped-call]
        self.opt.step()
        mean_dims = (1, 2, 3) if self.recurrent else (1, 2)
        loss_values, mean_qs = torch.stack([loss.detach(), q.detach().mean(dim=mean_dims)]).tolist()
        return [Update(value, mean_q) for value, mean_q in zip(loss_values, mean_qs, strict=True)]

    def sync_target(self, updates: int, runs: Sequence[int]) -> None:
        """:meth:`Learner.sync_target` for each of ``runs`` after update number ``updates``."""
        due = []
        for r in runs:
            config = self.configs[r]
            if config.polyak > 0:
                self.target.soft_update(self.online, r, config.polyak)
            elif updates % config.target_update == 0:
                due.append(r)
        if due:
            self.target.copy_from(self.online, due)

    @property
    def lr(self) -> float:
        return float(self.opt.param_groups[0]["lr"])

    def network(self, r: int, net: QNetwork) -> QNetwork:
        """``net`` (run r's network alone) holding run r's weights now."""
        net.load_state_dict(self.online.state_dict(r))
        return net

    def state_dict(self, r: int) -> dict[str, torch.Tensor]:
        """Run r's checkpoint tensors, those :meth:`Learner.state_dict` gives for it trained alone."""
        tensors = {f"online.{k}": v for k, v in self.online.state_dict(r).items()}
        tensors |= {f"target.{k}": v for k, v in self.target.state_dict(r).items()}
        tensors |= adam_tensors(self.opt, [self.online.flats[r]], self.online.split)
        tensors["torch_rng"] = self.torch_rngs[r]
        return tensors

    def load_state_dict(self, r: int, tensors: dict[str, torch.Tensor], lr: float) -> None:
        """Take back run r's :meth:`state_dict` (or :meth:`Learner.state_dict`'s of the run alone)."""
        self.online.load_run(r, {k[7:]: v for k, v in tensors.items() if k.startswith("online.")})
        self.target.load_run(r, {k[7:]: v for k, v in tensors.items() if k.startswith("target.")})
        load_adam(self.opt, [self.online.flats[r]], self.online.split, tensors)
        self.torch_rngs[r] = tensors["torch_rng"].cpu()
        self.opt.param_groups[0]["lr"] = lr


class _Batches:
    """One buffer for every run's batch, each sampler writing its slice: (R, 2, B, D) s then s',
    recurrent time-major (R, L + 1, B, D), so that each step of the recurrence reads contiguous rows."""

    def __init__(self, ds: Dataset, members: list[_Member]) -> None:
        first = members[0].config
        self.ds, self.members, self.recurrent = ds, members, first.recurrent
        shape = (first.seq_len + 1, first.sequences) if first.recurrent else (2, first.batch)
        self.buffer = torch.empty((len(members), *shape, int(ds.states.shape[1])), dtype=torch.float32)
        # samplers write (B, L + 1)
        self.slices = self.buffer.numpy().transpose(0, 2, 1, 3) if first.recurrent else self.buffer.numpy()
        self.mask = torch.ones(
            (len(members), first.sequences, first.seq_len) if first.recurrent else (len(members), first.batch),
            dtype=torch.bool,
        )
        if first.recurrent:
            self.mask[:, :, : first.burn_in] = False

    def draw(self, dev: torch.device) -> Batch:
        """Every run's next batch (a run that stopped draws on, unused: the others' batches stay theirs)."""
        if self.recurrent:
            drawn = [m.sampler.sample_into(m.rng, self.slices[r]) for r, m in enumerate(self.members)]  # type: ignore[union-attr]
            actions, rewards = np.stack([a for a, _ in drawn]), np.stack([w for _, w in drawn])
        else:
            rows = np.stack([m.sampler.draw(m.rng) for m in self.members])  # type: ignore[union-attr]
            actions, rewards = gather_tuples(self.ds, rows, self.slices)
        return Batch(self.buffer, torch.from_numpy(actions), torch.from_numpy(rewards), self.mask).to(dev)


def _checkpoint(m: _Member, learner: StackedLearner, r: int) -> None:
    """Run r's checkpoint, the same files as :func:`train` writes."""
    position = (m.samples, m.updates, m.status)
    save_checkpoint(m.root, m.config, position, learner.lr, m.rng, m.rows, learner.state_dict(r))


def _finish(m: _Member, learner: StackedLearner, r: int, ds: Dataset, dataset_path: Any) -> dict[str, Any]:
    """Run r's last checkpoint, model and status, as :func:`train` ends."""
    if m.status == "running":
        m.status = "finished"
    _checkpoint(m, learner, r)
    extra = model_extra(m.config, dataset_path, ds, m.status, m.samples, agent_spec(ds, m.train_split))
    result = finish_run(m.root, learner.network(r, m.net), extra, m.samples, m.updates, m.status)
    if m.board is not None:
        m.board.close()
    m.live = False
    return result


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
    dev = set_up_torch(device, threads)
    ds = Dataset(dataset_path)
    members = [_member(ds, root, config, resume, dev) for root, config, resume in runs]
    learner = StackedLearner(
        [m.config for m in members],
        [m.net for m in members],
        [m.target for m in members],
        [m.torch_rng for m in members],
        dev,
    )
    for r, m in enumerate(members):
        if m.checkpoint_state is not None:
            lr = m.checkpoint_state["optimizer"]["lr"]
            load_checkpoint(m.root, dev, functools.partial(learner.load_state_dict, r, lr=lr))
    first = members[0]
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

        samples, updates, total = first.samples, first.updates, first.config.samples
        bar = tqdm(
            total=total * len(members),
            initial=samples * len(members),
            unit="sample",
            unit_scale=True,
            disable=not progress,
        )
        results: dict[int, dict[str, Any]] = {}
        batches = _Batches(ds, members)

        # the loop: one update of every run
        while any(m.live for m in members) and samples < total:
            steps = learner.update(batches.draw(dev))
            updates += 1
            samples += first.per_update
            bar.update(first.per_update * len(members))
            live = []
            for r, m in enumerate(members):
                if not m.live:
                    continue
                m.samples, m.updates, m.step = samples, updates, steps[r]
                if m.step.diverged(m.config.diverge_at):
                    m.status = f"diverged at sample {samples}"
                    m.rows.append(diverged_row(samples, updates, m.step, m.status, started))
                    assert m.board is not None
                    m.board.row(m.rows[-1])
                    results[r] = _finish(m, learner, r, ds, dataset_path)  # its slice trains on, unused
                else:
                    live.append(r)
            learner.sync_target(updates, live)
            for r in live:
                m = members[r]
                if samples >= m.next_eval:
                    net = learner.network(r, m.net)
                    c = m.config
                    m.rows.append(
                        metrics_row(net, ds, m.train_split, m.test_split, c, samples, updates, m.step.loss, started)
                    )
                    assert m.board is not None
                    m.board.row(m.rows[-1])
                    m.next_eval += c.eval_every
                if samples >= m.next_checkpoint:
                    _checkpoint(m, learner, r)
                    m.next_checkpoint += m.config.checkpoint_interval
        bar.close()
        for r, m in enumerate(members):
            if m.live:
                results[r] = _finish(m, learner, r, ds, dataset_path)
        return [results[r] for r in range(len(members))]
    except BaseException:
        for m in members:
            if m.checkpoint_state is None and not (m.root / "checkpoint").exists():
                remove_unstarted(m.root, m.fresh)
        raise
