"""Evaluation without a human: behaviour policy, target policies, off-policy estimators, FQE, ground truth.

``evaluate_runs`` (``backchannel evaluate``) ties them together for trained runs on one fold, for
every action set (the paper's laugh is the one-kind case).
"""

from backchannel.evaluate._behavior import (
    BehaviorConfig,
    BehaviorModel,
    Calibration,
    FoldBehavior,
    behavior_for_fold,
    calibration,
    exact_neighbours,
    fit_behavior,
    plot_calibration,
    recall_at_k,
    smoothed_probability,
)
from backchannel.evaluate._deploy import Deployment, deploy
from backchannel.evaluate._evaluate import (
    EvaluateConfig,
    evaluate_runs,
    load_results,
    paired_resolved_concordance,
    resolved_concordance,
    spearman,
    spearman_ceiling,
    truth_table,
    write_results,
)
from backchannel.evaluate._figures import plot_ope_protocols, plot_ope_sweep
from backchannel.evaluate._fqe import FQEConfig, fit_fqe_many
from backchannel.evaluate._onset import OnsetConfig, OnsetHazard, fit_onset_hazard, fit_onset_model
from backchannel.evaluate._ope import (
    DOUBLY_ROBUST,
    ESTIMATORS,
    OPEConfig,
    OPEData,
    OPEResult,
    behavior_value,
    per_decision_dr,
    per_decision_is,
    step_wis,
    trajectory_wis,
    weighted_dr,
)
from backchannel.evaluate._results import BehaviorResult, Evaluation, PolicyResult, RunResult, Selection, TruthResult
from backchannel.evaluate._selection import recommendation, regret_text, run_selections, select_policy

__all__ = [
    "Deployment",
    "DOUBLY_ROBUST",
    "ESTIMATORS",
    "BehaviorConfig",
    "BehaviorModel",
    "BehaviorResult",
    "Evaluation",
    "PolicyResult",
    "RunResult",
    "Selection",
    "TruthResult",
    "Calibration",
    "EvaluateConfig",
    "FQEConfig",
    "FoldBehavior",
    "OPEConfig",
    "OnsetConfig",
    "OnsetHazard",
    "OPEData",
    "OPEResult",
    "behavior_for_fold",
    "behavior_value",
    "calibration",
    "deploy",
    "evaluate_runs",
    "exact_neighbours",
    "fit_behavior",
    "fit_fqe_many",
    "fit_onset_hazard",
    "fit_onset_model",
    "load_results",
    "paired_resolved_concordance",
    "per_decision_dr",
    "per_decision_is",
    "plot_ope_protocols",
    "plot_ope_sweep",
    "plot_calibration",
    "recall_at_k",
    "recommendation",
    "regret_text",
    "run_selections",
    "select_policy",
    "resolved_concordance",
    "smoothed_probability",
    "spearman",
    "spearman_ceiling",
    "step_wis",
    "trajectory_wis",
    "truth_table",
    "weighted_dr",
    "write_results",
]
