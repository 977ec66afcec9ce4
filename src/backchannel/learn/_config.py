"""One training run's settings: the model, the learner, the fold and the budget."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import Any, Literal

from backchannel._records import read_toml, to_toml
from backchannel.errors import ParameterError, field_error_if
from backchannel.learn._losses import LearnerConfig

__all__ = ["TrainConfig"]


@dataclass(frozen=True)
class TrainConfig:
    """One training run: the model, the learner, the fold and the budget."""

    model: Literal["linear", "mlp", "fc-lstm", "lstm2", "supervised", "history", "leaky"] = "mlp"
    """a Q-network, or the supervised baseline (the MLP with softmax and cross-entropy), or the history or
    leaky network the onestep learner fits (those two and that learner go together)"""
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    fold: int = 0
    """the dataset's fold: trains on its training split, its test split gives the test metrics"""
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
    """samples between checkpoints (unset: a fifth of the run, at least ``eval_every``: ``checkpoint_interval``)"""
    seed: int = 0
    """seed of the network's initialisation and of the batches drawn"""
    diverge_at: float = 1e5
    """|loss| or |mean Q| beyond this (or not finite) means divergence"""
    transitions: Literal["step", "decision"] = "step"
    """step: the paper's tuples, one per 25 ms; decision: the semi-MDP of the bout model (a bout's reward
    and discount accumulate over its length; feed-forward networks, trained alone: docs/kinds.md)"""

    def __post_init__(self) -> None:
        if self.model not in ("linear", "mlp", "fc-lstm", "lstm2", "supervised", "history", "leaky"):
            raise ParameterError(
                f"TrainConfig.model={self.model!r} must be linear|mlp|fc-lstm|lstm2|supervised|history|leaky"
            )
        if (self.model in ("history", "leaky")) != (self.learner.kind == "onestep"):
            raise ParameterError(
                f"TrainConfig: model={self.model!r} with learner {self.learner.kind!r}: the onestep learner "
                "fits the history or leaky model and nothing else fits them (--model history|leaky --learner onestep)"
            )
        for name in ("samples", "batch", "sequences", "seq_len", "target_update", "eval_every", "eval_rows"):
            field_error_if(getattr(self, name) < 1, self, name, "must be >= 1")
        field_error_if(self.checkpoint_interval < 1, self, "checkpoint_every", "must be >= 1")
        field_error_if(not 0 <= self.burn_in < self.seq_len, self, "burn_in", "must be in [0, seq_len)")
        field_error_if(not 0 <= self.polyak <= 1, self, "polyak", "must be in [0, 1]")
        field_error_if(not (math.isfinite(self.lr) and self.lr > 0), self, "lr", "must be a finite number > 0")
        if not (math.isfinite(self.laugh_weight) and self.laugh_weight > 0):
            raise ParameterError(f"TrainConfig.laugh_weight={self.laugh_weight!r} must be a finite number > 0")
        field_error_if(self.fold < 0, self, "fold", "must be >= 0")
        field_error_if(self.transitions not in ("step", "decision"), self, "transitions", "must be step|decision")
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

    def to_toml(self) -> str:
        """As TOML (its [learner] a table; ``checkpoint_every`` left out when None): ``train --config`` reads it."""
        return to_toml(self)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> TrainConfig:
        return read_toml(cls, path)
