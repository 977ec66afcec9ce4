"""The report: ``reproduce`` runs the paper's whole experiment; ``render_report`` draws its figures and tables."""

from backchannel.report._render import PAPER, render_report
from backchannel.report._reproduce import MODELS, ReproduceConfig, RunSpec, reproduce

__all__ = ["MODELS", "PAPER", "ReproduceConfig", "RunSpec", "render_report", "reproduce"]
