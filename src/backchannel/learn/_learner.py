"""The learner of one run (d3rlpy's impl): its networks and Adam, one update, the target sync, its state.

A learner is a stack of one (run 0) for the one training loop (``learn/_train.py``), which drives it and
the stacked learner (``learn/_stacked.py``) alike: :meth:`~Learner.update` gives each run's
:class:`Update`, and the other methods take the run they concern.

:class:`Learner` holds the online network, the target network, BCQ's imitation network when the
learner is BCQ, and one fused Adam over the trained ones. :meth:`Learner.update` is the one loss
computation of a run trained alone (DQN, Double DQN, CQL, BCQ or the supervised baseline, feed-forward
or recurrent); :meth:`~Learner.state_dict` and :meth:`~Learner.load_state_dict` give and take the
tensors of a run's checkpoint (``online.*``, ``target.*``, ``bc.*``, Adam's ``opt.{i}.*`` and
``torch_rng``). The stacked learner (``learn/_stacked.py``) shares :func:`q_values`, :class:`Update`
and the Adam state's layout (:func:`adam_tensors`, :func:`load_adam`), so either can resume the
other's checkpoint.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from backchannel.learn._losses import q_loss, supervised_loss
from backchannel.learn._networks import NetworkConfig, QNetwork
from backchannel.learn._samplers import Batch

if TYPE_CHECKING:  # the loop's config; the learner only reads it
    from backchannel.learn._config import TrainConfig

__all__ = ["Learner", "Update", "adam_tensors", "load_adam", "network", "q_values"]

Forward = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class Update:
    """One update of one run, as the loop logs it and checks it for divergence."""

    loss: float
    mean_q: float
    """the mean of Q(s, .) over the batch, every action"""

    def diverged(self, limit: float) -> bool:
        """Not finite, or beyond ``limit`` in magnitude (``TrainConfig.diverge_at``)."""
        finite = math.isfinite(self.loss) and math.isfinite(self.mean_q)
        return not finite or max(abs(self.loss), abs(self.mean_q)) > limit


def network(config: TrainConfig, inputs: int, actions: int = 2) -> QNetwork:
    """The run's network: ``actions`` outputs, none plus each backchannel kind of the dataset."""
    kind = "mlp" if config.model == "supervised" else config.model
    return QNetwork(NetworkConfig(kind=kind, inputs=inputs, actions=actions))


def q_values(
    online: Forward, target: Forward, states: torch.Tensor, *, recurrent: bool, online_next: bool, supervised: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Q(s, .) with its gradient, and Q(s', .) of the online and of the target network without.

    Feed-forward ``states`` hold s then s' on axis 1 ((B, 2, D), a stack (R, 2, B, D)); recurrent ones
    are windows whose Q-values come out with time second to last ((B, L + 1, A), a stack (R, B, L + 1, A)),
    s' being the next step. ``online_next``: the online net's Q(s') is needed (not by DQN alone); the
    supervised baseline needs Q(s) only.
    """
    if recurrent:  # one pass over the window gives s (with gradient) and s' (without)
        q_all = online(states)
        with torch.no_grad():
            q_next_target = target(states)[..., 1:, :]
        return q_all[..., :-1, :], q_all[..., 1:, :].detach(), q_next_target
    s0, s1 = states[:, 0], states[:, 1]
    q = online(s0)
    if supervised:  # cross-entropy at s only
        return q, q, q
    with torch.no_grad():
        q_next_online = online(s1) if online_next else q
        q_next_target = target(s1)
    return q, q_next_online, q_next_target


def adam_tensors(
    opt: torch.optim.Optimizer, params: Sequence[torch.Tensor], pieces: Callable[[torch.Tensor], list[torch.Tensor]]
) -> dict[str, torch.Tensor]:
    """Adam's state of ``params`` as a checkpoint holds it: ``opt.{i}.step``, ``.exp_avg``, ``.exp_avg_sq``
    for the i-th weight, ``pieces`` cutting each parameter (and its moments) into weights in order."""
    out: dict[str, torch.Tensor] = {}
    i = 0
    for p in params:
        count = len(pieces(p))
        st = opt.state.get(p)
        if st:
            moments = zip(pieces(st["exp_avg"]), pieces(st["exp_avg_sq"]), strict=True)
            for j, (avg, avg_sq) in enumerate(moments, start=i):
                out[f"opt.{j}.step"] = st["step"].clone()  # copies: safetensors refuses tensors sharing memory
                out[f"opt.{j}.exp_avg"], out[f"opt.{j}.exp_avg_sq"] = avg.clone(), avg_sq.clone()
        i += count
    return out


def load_adam(
    opt: torch.optim.Optimizer,
    params: Sequence[torch.Tensor],
    pieces: Callable[[torch.Tensor], list[torch.Tensor]],
    tensors: dict[str, torch.Tensor],
) -> None:
    """Put back the Adam state :func:`adam_tensors` gave (a parameter none of whose weights has one stays fresh)."""
    i = 0
    for p in params:
        count = len(pieces(p))
        if all(f"opt.{j}.exp_avg" in tensors for j in range(i, i + count)):
            opt.state[p] = {
                "step": tensors[f"opt.{i}.step"].float(),
                "exp_avg": _joined(tensors, "exp_avg", i, count, p),
                "exp_avg_sq": _joined(tensors, "exp_avg_sq", i, count, p),
            }
        i += count


def _joined(tensors: dict[str, torch.Tensor], moment: str, first: int, count: int, p: torch.Tensor) -> torch.Tensor:
    if count == 1:
        return tensors[f"opt.{first}.{moment}"]
    return torch.cat([tensors[f"opt.{j}.{moment}"].reshape(-1) for j in range(first, first + count)]).view(p.shape)


def _whole(t: torch.Tensor) -> list[torch.Tensor]:
    return [t]


class Learner:
    """One run's networks and optimiser: :meth:`update` on a batch, :meth:`sync_target`, and their state.

    Built as a run starts (seeded by the caller): the online network normalised by the fold's ``mean``
    and ``std``, the target its copy, then BCQ's imitation network, on ``device``.
    """

    def __init__(
        self, config: TrainConfig, inputs: int, actions: int, mean: np.ndarray, std: np.ndarray, device: torch.device
    ) -> None:
        self.config = config
        self.net = network(config, inputs, actions)
        self.net.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
        self.target = copy.deepcopy(self.net)
        self.bc = network(config, inputs, actions) if config.learner.kind == "bcq" else None
        if self.bc is not None:
            self.bc.set_normalization(torch.from_numpy(mean), torch.from_numpy(std))
        for module in (self.net, self.target, self.bc):
            if module is not None:
                module.to(device)
        self.params = list(self.net.parameters()) + (list(self.bc.parameters()) if self.bc is not None else [])
        # fused Adam: one kernel for all parameters instead of a dozen small ops per tensor
        self.opt = torch.optim.Adam(self.params, lr=config.lr, fused=True)

    def update(self, batch: Batch) -> list[Update]:
        """The run's one gradient step of the configured loss on ``batch``; gradients flow only through Q(s, .)."""
        config, bc = self.config, self.bc
        q, q_next_online, q_next_target = q_values(
            lambda x: self.net(x)[0],
            lambda x: self.target(x)[0],
            batch.states,
            recurrent=config.recurrent,
            online_next=config.learner.kind != "dqn",
            supervised=config.model == "supervised",
        )
        b = bn = None
        if bc is not None:  # the imitation net: recurrent, one pass over the window gives s and s'
            if config.recurrent:
                b_all = bc(batch.states)[0]
                b, bn = b_all[:, :-1], b_all[:, 1:].detach()
            else:
                with torch.no_grad():
                    bn = bc(batch.states[:, 1])[0]
                b = bc(batch.states[:, 0])[0]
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
        self.opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        self.opt.step()
        return [Update(float(loss.detach()), float(q.detach().mean()))]

    @torch.no_grad()
    def sync_target(self, updates: int, runs: Sequence[int] = (0,)) -> None:
        """After update number ``updates``: Polyak averaging at rate ``polyak`` every update, or else the
        hard copy every ``target_update`` updates (none when ``runs`` is empty: the run has stopped)."""
        tau = self.config.polyak
        if not runs:
            return
        if tau > 0:
            for pt, po in zip(self.target.parameters(), self.net.parameters(), strict=True):
                pt.mul_(1 - tau).add_(tau * po)
        elif updates % self.config.target_update == 0:
            self.target.load_state_dict(self.net.state_dict())

    @property
    def lr(self) -> float:
        return float(self.opt.param_groups[0]["lr"])

    def network(self, run: int = 0) -> QNetwork:
        """The run's online network."""
        return self.net

    def state_dict(self, run: int = 0) -> dict[str, torch.Tensor]:
        """The tensors of the run's checkpoint: the networks, Adam's moments and PyTorch's RNG."""
        tensors = {f"online.{k}": v for k, v in self.net.state_dict().items()}
        tensors |= {f"target.{k}": v for k, v in self.target.state_dict().items()}
        if self.bc is not None:
            tensors |= {f"bc.{k}": v for k, v in self.bc.state_dict().items()}
        tensors |= adam_tensors(self.opt, self.params, _whole)
        tensors["torch_rng"] = torch.get_rng_state()
        return tensors

    def load_state_dict(self, tensors: dict[str, torch.Tensor], lr: float, run: int = 0) -> None:
        """Take back :meth:`state_dict`'s tensors (and the learning rate the checkpoint's JSON holds)."""
        self.net.load_state_dict(_under(tensors, "online."))
        self.target.load_state_dict(_under(tensors, "target."))
        if self.bc is not None:
            self.bc.load_state_dict(_under(tensors, "bc."))
        load_adam(self.opt, self.params, _whole, tensors)
        torch.set_rng_state(tensors["torch_rng"].cpu())
        self.opt.param_groups[0]["lr"] = lr


def _under(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
