"""The report: ``reproduce`` runs the experiments (the paper's, of laughs, and the one of several kinds);
``render_report`` draws their figures and tables."""

from backchannel.report._experiment import EXPERIMENTS, KIND_MODELS, Experiment, KindsExperiment
from backchannel.report._render import PAPER, render_report
from backchannel.report._reproduce import MODELS, ReproduceConfig, RunSpec, reproduce

__all__ = [
    "EXPERIMENTS",
    "KIND_MODELS",
    "MODELS",
    "PAPER",
    "Experiment",
    "KindsExperiment",
    "ReproduceConfig",
    "RunSpec",
    "render_report",
    "reproduce",
]
