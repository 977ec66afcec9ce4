"""Many runs trained as one: the runs of one architecture as a single stacked model (issue 15), which the
one training loop (``learn/_train.py``) drives as it drives a run's own learner.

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

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch

from backchannel.dataset import Dataset
from backchannel.errors import ParameterError
from backchannel.learn._config import TrainConfig
from backchannel.learn._learner import Update, adam_tensors, load_adam, q_values
from backchannel.learn._losses import StackedLosses
from backchannel.learn._networks import QNetwork
from backchannel.learn._samplers import Batch, DecisionSampler, SequenceSampler, TupleSampler, gather_tuples

__all__ = ["StackedBatches", "StackedLearner", "StackedQNetwork", "run_name", "stack_family", "stack_groups"]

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


def stack_family(config: TrainConfig) -> str | None:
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
    family = stack_family(config)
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
        self.configs, self.nets = list(configs), list(nets)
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

    def network(self, r: int) -> QNetwork:
        """Run r's network alone (the one it was built from) holding run r's weights now."""
        self.nets[r].load_state_dict(self.online.state_dict(r))
        return self.nets[r]

    def state_dict(self, r: int) -> dict[str, torch.Tensor]:
        """Run r's checkpoint tensors, those :meth:`Learner.state_dict` gives for it trained alone."""
        tensors = {f"online.{k}": v for k, v in self.online.state_dict(r).items()}
        tensors |= {f"target.{k}": v for k, v in self.target.state_dict(r).items()}
        tensors |= adam_tensors(self.opt, [self.online.flats[r]], self.online.split)
        tensors["torch_rng"] = self.torch_rngs[r]
        return tensors

    def load_state_dict(self, tensors: dict[str, torch.Tensor], lr: float, run: int) -> None:
        """Take back run ``run``'s :meth:`state_dict` (or :meth:`Learner.state_dict`'s of the run alone)."""
        self.online.load_run(run, {k[7:]: v for k, v in tensors.items() if k.startswith("online.")})
        self.target.load_run(run, {k[7:]: v for k, v in tensors.items() if k.startswith("target.")})
        load_adam(self.opt, [self.online.flats[run]], self.online.split, tensors)
        self.torch_rngs[run] = tensors["torch_rng"].cpu()
        self.opt.param_groups[0]["lr"] = lr


class StackedBatches:
    """One buffer for every run's batch, each run's sampler (with its generator) writing its slice: (R, 2,
    B, D) s then s', recurrent time-major (R, L + 1, B, D), so that each step of the recurrence reads
    contiguous rows."""

    def __init__(
        self,
        ds: Dataset,
        first: TrainConfig,
        streams: Sequence[tuple[TupleSampler | SequenceSampler | DecisionSampler, np.random.Generator]],
    ) -> None:
        self.ds, self.streams, self.recurrent = ds, streams, first.recurrent
        shape = (first.seq_len + 1, first.sequences) if first.recurrent else (2, first.batch)
        self.buffer = torch.empty((len(streams), *shape, int(ds.states.shape[1])), dtype=torch.float32)
        # samplers write (B, L + 1)
        self.slices = self.buffer.numpy().transpose(0, 2, 1, 3) if first.recurrent else self.buffer.numpy()
        self.mask = torch.ones(
            (len(streams), first.sequences, first.seq_len) if first.recurrent else (len(streams), first.batch),
            dtype=torch.bool,
        )
        if first.recurrent:
            self.mask[:, :, : first.burn_in] = False

    def draw(self) -> Batch:
        """Every run's next batch (a run that stopped draws on, unused: the others' batches stay theirs)."""
        if self.recurrent:
            drawn = [sampler.sample_into(rng, self.slices[r]) for r, (sampler, rng) in enumerate(self.streams)]  # type: ignore[union-attr]
            actions, rewards = np.stack([a for a, _ in drawn]), np.stack([w for _, w in drawn])
        else:
            rows = np.stack([sampler.draw(rng) for sampler, rng in self.streams])  # type: ignore[union-attr]
            actions, rewards = gather_tuples(self.ds, rows, self.slices)
        return Batch(self.buffer, torch.from_numpy(actions), torch.from_numpy(rewards), self.mask)
