"""Batch Q-learning: the Q-networks, the learners' losses, and pickle-free checkpoints.

(The samplers, the training loop and ``backchannel train`` are the rest of issue 6.)
"""

from backchannel.learn._checkpoint import load_network, save_network
from backchannel.learn._losses import LEARNERS, LearnerConfig, Losses, q_loss, supervised_loss, td_target
from backchannel.learn._networks import NETWORKS, NetworkConfig, QNetwork, make_network

__all__ = [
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
