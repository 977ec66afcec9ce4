"""The paper's experiment as data: its runs, its size, and the settings and commands of each stage.

``reproduce`` runs what this module describes and ``render_report`` prints the commands it gives, so
a report's "Recompute" lines are the very settings its numbers were made with.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

from backchannel._records import read_toml, to_toml
from backchannel.actions import ActionsConfig
from backchannel.evaluate import EvaluateConfig, FQEConfig, OPEConfig
from backchannel.learn import LearnerConfig, TrainConfig

__all__ = ["MODELS", "ReproduceConfig", "RunSpec", "train_command"]


@dataclass(frozen=True)
class RunSpec:
    """One trained model of the experiment."""

    name: str
    model: str
    learner: str
    seq_len: int = 80
    section: str = "paper"
    """paper: the paper's models; conservative: the learners the paper did not have"""

    @property
    def recurrent(self) -> bool:
        return self.model in ("fc-lstm", "lstm2")

    def target_update(self, target_sync_samples: int) -> int:
        """Updates between target syncs for a sync every ``target_sync_samples`` training samples."""
        per_update = 32 * self.seq_len if self.recurrent else 256
        return max(1, target_sync_samples // per_update)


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
    def quick(cls, corpus: str = "sim") -> ReproduceConfig:
        """A small corpus and short runs: every stage and every figure in a few minutes (a corpus of one's
        own keeps its size: only the folds and the runs are shortened)."""
        if corpus != "sim":
            return cls(folds=(0, 1), samples=200_000, eval_every=20_000)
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

    def command(self, corpus: str, out: str) -> str:
        """The ``backchannel reproduce`` line of this experiment (``--config`` for a size of one's own)."""
        if self == ReproduceConfig.quick(corpus):
            size = " --quick"
        elif self == ReproduceConfig.full():
            size = ""
        else:
            size = f" --config {out}/work/reproduce.toml"
        return f"backchannel reproduce --corpus {corpus}{size} --out {out}"

    def to_toml(self) -> str:
        return to_toml(self)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> ReproduceConfig:
        return read_toml(cls, path)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def train_config(self, spec: RunSpec, fold: int) -> TrainConfig:
        """How ``spec`` is trained on ``fold``."""
        return TrainConfig(
            model=spec.model,  # type: ignore[arg-type]
            learner=LearnerConfig(kind=spec.learner),  # type: ignore[arg-type]
            fold=fold,
            samples=self.samples,
            seq_len=spec.seq_len,
            lr=self.lr,
            target_update=spec.target_update(self.target_sync_samples),
            eval_every=self.eval_every,
            seed=self.seed,
        )

    def evaluation(self) -> EvaluateConfig:
        """A fold's evaluation: every estimator and the references (and the truth, where a fold has it)."""
        return EvaluateConfig(
            ope=OPEConfig(),
            truth_per_trajectory=self.truth_per_trajectory,
            truth_fractions=self.truth_fractions,
            deployed_dialogs=self.deployed_dialogs,
            fqe=FQEConfig(updates=self.fqe_updates),
        )

    def paper_protocol(self) -> EvaluateConfig:
        """The paper's evaluation: per-step 0.95 / 0.05 policies, per-step kNN, step-wise WIS; no truth."""
        return EvaluateConfig(
            ope=OPEConfig(),
            estimators=("step_wis", "trajectory_wis"),
            headline="step_wis",
            action_model=ActionsConfig(model="step"),
            behavior_source="knn",
            references=False,
            compare_oracle=False,
            deployed_dialogs=0,
        )


def train_command(config: TrainConfig, dataset: str, out: str) -> str:
    """The ``backchannel train`` line that trains ``config`` (its other settings are the command's defaults)."""
    c, default = config, TrainConfig()
    line = f"backchannel train {dataset} --model {c.model} --learner {c.learner.kind} --fold {c.fold}"
    line += f" --samples {c.samples} --lr {c.lr:g} --target-update {c.target_update} --eval-every {c.eval_every}"
    if c.recurrent:
        line += f" --seq-len {c.seq_len}"
    if c.seed != default.seed:
        line += f" --seed {c.seed}"
    return f"{line} --out {out}"
