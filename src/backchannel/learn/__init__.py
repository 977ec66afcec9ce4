"""Batch Q-learning: the Q-networks, the learners' losses, samplers, the training loop (one run, or many
stacked as one), checkpoints."""

from backchannel.learn._checkpoint import load_network, save_network
from backchannel.learn._losses import LEARNERS, LearnerConfig, Losses, q_loss, supervised_loss, td_target
from backchannel.learn._networks import NETWORKS, NetworkConfig, QNetwork, make_network
from backchannel.learn._onestep import auc, logistic
from backchannel.learn._policy import (
    DEFAULT_FRACTIONS,
    Choice,
    NetworkPolicy,
    onset_fraction,
    q_values,
    scores,
    target_policies,
)
from backchannel.learn._samplers import Batch, SequenceSampler, TupleSampler
from backchannel.learn._stacked import StackedQNetwork, run_name, stack_groups
from backchannel.learn._train import (
    METRICS,
    TrainConfig,
    bellman_residual,
    load_policy,
    resolve_device,
    train,
    train_many,
)

__all__ = [
    "auc",
    "logistic",
    "METRICS",
    "DEFAULT_FRACTIONS",
    "Choice",
    "NetworkPolicy",
    "onset_fraction",
    "q_values",
    "scores",
    "target_policies",
    "Batch",
    "SequenceSampler",
    "TrainConfig",
    "TupleSampler",
    "bellman_residual",
    "load_policy",
    "resolve_device",
    "train",
    "train_many",
    "run_name",
    "stack_groups",
    "StackedQNetwork",
    "LEARNERS",
    "NETWORKS",
    "LearnerConfig",
    "Losses",
    "NetworkConfig",
    "QNetwork",
    "load_network",
    "make_network",
    "q_loss",
    "save_network",
    "supervised_loss",
    "td_target",
]
