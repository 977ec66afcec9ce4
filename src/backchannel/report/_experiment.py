"""The experiments as data: the paper's (laughs) and the one of several kinds, their runs, sizes, stages.

``ReproduceConfig.plan`` gives each chosen experiment as an :class:`Experiment` (a world, the datasets
built from its corpus, the runs trained on each, their evaluations); ``reproduce`` runs its stages once
per experiment and ``render_report`` prints the commands it gives, so a report's "Recompute" lines are
the very settings its numbers were made with.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

from backchannel._records import read_toml, to_toml
from backchannel.actions import ACTION_KINDS, ActionsConfig
from backchannel.dataset import DatasetConfig
from backchannel.errors import ParameterError
from backchannel.evaluate import EvaluateConfig, FQEConfig, OPEConfig
from backchannel.learn import LearnerConfig, TrainConfig
from backchannel.sim import SimConfig

__all__ = [
    "KIND_MODELS",
    "MODELS",
    "Experiment",
    "KindsExperiment",
    "ReproduceConfig",
    "RunSpec",
    "Stage",
    "train_command",
]


@dataclass(frozen=True)
class RunSpec:
    """One trained model of the experiment."""

    name: str
    model: str
    learner: str
    seq_len: int = 80
    section: str = "paper"
    """paper: the paper's models; conservative: the learners the paper did not have; kinds: several kinds"""
    transitions: str = "step"
    """step, or decision: the decision transitions of bouts (the semi-MDP; feed-forward networks)"""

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
    RunSpec("onestep", "history", "onestep", section="conservative"),
    RunSpec("onestep-leaky", "leaky", "onestep", section="conservative"),
)

KIND_MODELS = (
    RunSpec("supervised", "supervised", "dqn", section="kinds"),
    RunSpec("double-dqn", "mlp", "double-dqn", section="kinds"),
    RunSpec("cql", "mlp", "cql", section="kinds"),
    RunSpec("supervised-decision", "supervised", "dqn", section="kinds", transitions="decision"),
    RunSpec("double-dqn-decision", "mlp", "double-dqn", section="kinds", transitions="decision"),
    RunSpec("onestep", "history", "onestep", section="kinds"),
)


@dataclass(frozen=True)
class KindsExperiment:
    """The size of the experiment of several kinds: the simulated world of five kinds (docs/kinds.md),
    a dataset of the five and one of laughs alone from its corpus, the same learners on both."""

    dialogs: int = 60
    minutes: float = 3.0
    folds: tuple[int, ...] = (0, 1, 2, 3, 4)
    samples: int = 1_000_000
    models: tuple[RunSpec, ...] = KIND_MODELS
    truth_per_trajectory: int = 8
    deployed_dialogs: int = 20
    """new dialogs of new persons over which the selected policy and the best laugh-only one are deployed"""


@dataclass(frozen=True)
class Stage:
    """One evaluation of every fold of an experiment: ``folder``/foldK of the runs trained on ``dataset``."""

    folder: str
    dataset: str
    config: EvaluateConfig
    truth_folds: tuple[int, ...] = ()
    baseline: str = ""
    """the stage (its folder) whose laugh-only policies are replayed beside these, with the oracles"""


@dataclass(frozen=True)
class Experiment:
    """One experiment as ``reproduce`` runs it, in ``REPORT/work/<folder>``: a world (None: a corpus of
    one's own), the datasets built from its corpus, the runs trained on each, their evaluations."""

    name: str
    folder: str
    world: SimConfig | None
    datasets: tuple[tuple[str, DatasetConfig], ...]
    models: tuple[RunSpec, ...]
    folds: tuple[int, ...]
    samples: int
    eval_every: int
    stages: tuple[Stage, ...]
    deployed_dialogs: int = 0
    """several kinds: the selected policy and the best laugh-only one deployed over this many new dialogs"""
    lr: float = 3e-4
    target_sync_samples: int = 25_600
    seed: int = 0
    eval_rows: int = TrainConfig.eval_rows

    @staticmethod
    def runs(dataset: str) -> str:
        """The folder of the runs trained on ``dataset``: ``runs``, or ``runs-laugh`` for ``dataset-laugh``."""
        return "runs" + dataset.removeprefix("dataset")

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
            eval_rows=self.eval_rows,
            transitions=spec.transitions,  # type: ignore[arg-type]
            seed=self.seed,
        )


EXPERIMENTS: dict[str, tuple[str, ...]] = {"paper": ("paper",), "kinds": ("kinds",), "all": ("paper", "kinds")}
"""``reproduce --experiment``'s choices, as ``ReproduceConfig.experiments``"""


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
    eval_rows: int = TrainConfig.eval_rows
    """rows of each split behind a learning curve's point (a recurrent network's: whole dialogs, spread evenly)"""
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
    selected_dialogs: int = 20
    """ground truth deployed: new dialogs per test session and role for each fold's recommended policy"""
    fqe_updates: int = 3000
    """fitted-Q evaluation of each greedy policy, for the doubly robust estimator"""
    models: tuple[RunSpec, ...] = MODELS
    seed: int = 0
    experiments: tuple[str, ...] = ("paper",)
    """paper (laughs, the paper's models) and/or kinds (five kinds beside laughs alone: ``kinds``)"""
    kinds: KindsExperiment = KindsExperiment()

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
            eval_rows=20_000,
            truth_per_trajectory=8,
            truth_fractions=(0.05, 0.2),
            truth_folds=(0,),
            deployed_dialogs=1,
            selected_dialogs=0,
            fqe_updates=800,
            kinds=KindsExperiment(
                dialogs=20, minutes=1.5, folds=(0, 1), samples=100_000, truth_per_trajectory=4, deployed_dialogs=8
            ),
        )

    def command(self, corpus: str, out: str) -> str:
        """The ``backchannel reproduce`` line of this experiment (``--config`` for a size of one's own)."""
        sized = dataclasses.replace(self, experiments=("paper",))
        if sized == ReproduceConfig.quick(corpus):
            size = " --quick"
        elif sized == ReproduceConfig.full():
            size = ""
        else:
            return f"backchannel reproduce --corpus {corpus} --config {out}/work/reproduce.toml --out {out}"
        chosen = next(name for name, named in EXPERIMENTS.items() if set(named) == set(self.experiments))
        option = "" if chosen == "paper" else f" --experiment {chosen}"
        return f"backchannel reproduce --corpus {corpus}{size}{option} --out {out}"

    def to_toml(self) -> str:
        return to_toml(self)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> ReproduceConfig:
        return read_toml(cls, path)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def plan(self, corpus: str = "sim") -> tuple[Experiment, ...]:
        """The chosen experiments, in order (the one of several kinds runs on the simulated world only)."""
        if "kinds" in self.experiments and corpus != "sim":
            raise ParameterError(
                f"--experiment kinds: runs on the built-in simulated world only (--corpus sim), not {corpus}"
            )
        unknown = sorted(set(self.experiments) - {"paper", "kinds"})
        if unknown:
            raise ParameterError(f"ReproduceConfig.experiments: unknown {unknown}; known: paper, kinds")
        common: dict[str, Any] = {
            "lr": self.lr,
            "target_sync_samples": self.target_sync_samples,
            "seed": self.seed,
            "eval_rows": self.eval_rows,
        }
        found = []
        if "paper" in self.experiments:
            protocol = Stage("eval-paper", "dataset", self.paper_protocol())
            stage = Stage("eval", "dataset", self.evaluation(), self.truth_folds if corpus == "sim" else ())
            world = SimConfig(dialogs=self.dialogs, minutes=self.minutes) if corpus == "sim" else None
            stages = (stage, protocol)
            paper = Experiment(
                "paper",
                "",
                world,
                (("dataset", DatasetConfig()),),
                self.models,
                self.folds,
                self.samples,
                self.eval_every,
                stages,
                **common,
            )
            found.append(paper)
        if "kinds" in self.experiments:
            k = self.kinds
            many = DatasetConfig(kinds=ActionsConfig(actions=ACTION_KINDS))
            laughs = Stage("eval-laugh", "dataset-laugh", self.kinds_evaluation(truth=False))
            stage = Stage("eval", "dataset", self.kinds_evaluation(truth=True), k.folds, baseline="eval-laugh")
            world = SimConfig(kinds=ACTION_KINDS, dialogs=k.dialogs, minutes=k.minutes)
            datasets = (("dataset", many), ("dataset-laugh", DatasetConfig()))
            found.append(
                Experiment(
                    "kinds",
                    "kinds",
                    world,
                    datasets,
                    k.models,
                    k.folds,
                    k.samples,
                    k.samples,
                    (laughs, stage),
                    k.deployed_dialogs,
                    **common,
                )
            )
        return tuple(found)

    def kinds_evaluation(self, *, truth: bool) -> EvaluateConfig:
        """Several kinds: the shares swept and replayed, no doubly robust estimator; laughs alone (no
        truth): the candidates, estimated only."""
        shares = (0.02, 0.05, 0.1, 0.3)
        return EvaluateConfig(
            fractions=shares,
            estimators=("causal_wis", "per_decision_is", "trajectory_wis", "step_wis", "behavior_value"),
            references=truth,
            compare_oracle=False,
            truth_per_trajectory=self.kinds.truth_per_trajectory,
            truth_fractions=shares if truth else (),
            deployed_dialogs=0,
        )

    def evaluation(self) -> EvaluateConfig:
        """A fold's evaluation: every estimator and the references (and the truth, where a fold has it)."""
        return EvaluateConfig(
            ope=OPEConfig(),
            truth_per_trajectory=self.truth_per_trajectory,
            truth_fractions=self.truth_fractions,
            deployed_dialogs=self.deployed_dialogs,
            selected_dialogs=self.selected_dialogs,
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
    if c.eval_rows != default.eval_rows:
        line += f" --eval-rows {c.eval_rows}"
    if c.seed != default.seed:
        line += f" --seed {c.seed}"
    return f"{line} --out {out}"
