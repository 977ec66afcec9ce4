"""``backchannel evaluate``: trained runs on one fold's test split, estimated and (simulated corpus) checked.

Reads top to bottom: the behaviour policy (k nearest neighbours over the training states, cached in
EVAL) -> per run, the laugh scores of the test steps -> the target policies (greedy, the laugh-rate
sweep) -> every estimator over the windows -> optionally the ground truth of the same policies on
the same windows, and of the greedy policies deployed over whole new dialogs -> ``EVAL/results.json``,
``results.csv``, ``steps.csv.gz`` (every step's pi, pi_b, action, reward and trajectory, so anyone
can recompute each estimate) and the figures.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import gzip
import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from backchannel._io import atomic_binary, atomic_text, atomic_write_text
from backchannel._records import read_toml, to_toml
from backchannel.actions import ActionModel, ActionModelConfig, gate_trace
from backchannel.dataset import Dataset
from backchannel.errors import BackchannelError, CheckpointError, ParameterError
from backchannel.evaluate._behavior import BehaviorConfig, calibration, fit_behavior, plot_calibration
from backchannel.evaluate._fqe import FQEConfig, fit_fqe_many
from backchannel.evaluate._onset import OnsetConfig, fit_onset_hazard, onset_features
from backchannel.evaluate._ope import DOUBLY_ROBUST, ESTIMATORS, OPEConfig, OPEData, OPEResult, estimate_many
from backchannel.evaluate._results import Evaluation, TruthResult
from backchannel.evaluate._selection import with_selection
from backchannel.evaluate._targets import (
    DEFAULT_FRACTIONS,
    GatedPolicy,
    NetworkPolicy,
    ReferenceOnset,
    laugh_scores,
    q_values,
    target_policies,
)
from backchannel.learn import load_policy

if TYPE_CHECKING:
    from backchannel.evaluate._truth import TruthJob

__all__ = [
    "EvaluateConfig",
    "evaluate_runs",
    "load_results",
    "truth_table",
    "write_results",
    "resolved_concordance",
    "spearman",
    "spearman_ceiling",
]


@dataclass(frozen=True)
class EvaluateConfig:
    """What ``evaluate`` computes; the defaults are the paper's evaluation plus the further estimators."""

    ope: OPEConfig = field(default_factory=OPEConfig)
    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)
    fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    """the laugh-rate sweep"""
    confidence: float = 0.95
    """probability of the chosen action (the paper's 0.95)"""
    estimators: tuple[str, ...] = (
        "causal_wis",
        "causal_wdr",
        "step_wis",
        "trajectory_wis",
        "per_decision_is",
        "weighted_dr",
    )
    headline: str = "causal_wis"
    """the estimator the report leads with (results.json ``headline_estimator``)"""
    action_model: ActionModelConfig = field(default_factory=ActionModelConfig)
    """how the target policies act: ``bout`` (onsets, human lengths; the default) or ``step`` (the paper's)"""
    behavior_source: str = "bout"
    """pi_b: ``bout`` (an onset hazard at ready steps, the laughs' continuation), ``knn`` (the paper's
    per-step kNN), or ``oracle`` (the simulator's true propensity; simulated corpus only)"""
    onset: OnsetConfig = field(default_factory=OnsetConfig)
    """``bout``: the onset hazard's model (default: chosen by held-out log-loss; ``knn``: neighbours)"""
    references: bool = True
    """also evaluate reference policies: never laughing, random bouts at the data's rate, and (simulated
    corpus) the oracle that sees the user's opportunities"""
    compare_oracle: bool = True
    """simulated corpus, bout model: also the headline estimate with the simulator's true pi_b, so that the
    error of estimating pi_b and the error of the estimator can be told apart"""
    threads: int = 1
    """PyTorch threads (one: several OpenMP pools on 2 cores are many times slower)"""
    allow_other_fold: bool = False
    """evaluate a run on a fold or dataset other than the one it was trained on (its training data would be
    scored as test data); marked in results.json"""
    truth_workers: int = 2
    """processes for the ground truth: 1 replays it in this process after the estimates; more replays it
    (windows, then deployed) in a process of its own while this one fits the behaviour policy and FQE and
    runs the estimators (the same values either way)"""
    fqe: FQEConfig = field(default_factory=FQEConfig)
    dr_policies: str = "greedy"
    """which policies get an FQE model for the doubly robust estimator: greedy | all"""
    truth_per_trajectory: int = 6
    """ground truth: window starts replayed per test trajectory"""
    truth_rollouts: int = 2
    truth_fractions: tuple[float, ...] = (0.015, 0.05, 0.2)
    """ground truth for the greedy policy and these rate policies of every run (each costs a replay)"""
    deployed_dialogs: int = 4
    """ground truth deployed: new dialogs per test session and role for each greedy policy (0: none),
    both as evaluated (``deployed``: 0.95 on the choice) and acting on its choice alone (``deployed_acting``)"""

    progress: bool = True
    """progress bars over the ground truth's replays"""

    def __post_init__(self) -> None:
        if self.behavior_source not in ("bout", "knn", "oracle"):
            raise ParameterError(f"EvaluateConfig.behavior_source={self.behavior_source!r} must be bout|knn|oracle")
        if self.headline not in self.estimators:
            raise ParameterError(f"EvaluateConfig.headline={self.headline!r} is not among the estimators")
        if self.deployed_dialogs < 0:
            raise ParameterError(f"EvaluateConfig.deployed_dialogs={self.deployed_dialogs!r} must be >= 0")
        unknown = [e for e in self.estimators if e not in ESTIMATORS]
        if unknown:
            raise ParameterError(f"unknown estimator(s) {unknown}; known: {', '.join(ESTIMATORS)}")
        if self.dr_policies not in ("greedy", "all"):
            raise ParameterError(f"EvaluateConfig.dr_policies={self.dr_policies!r} must be greedy|all")
        missing = [f for f in self.truth_fractions if f not in self.fractions]
        if missing:
            raise ParameterError(f"truth_fractions {missing} are not in the sweep {self.fractions}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        """What it computes (not how it runs) as TOML: ``backchannel evaluate --config`` reads it back."""
        return to_toml(self, leave_out=_HOW)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str]) -> EvaluateConfig:
        return read_toml(cls, path)


_HOW = ("threads", "truth_workers", "progress")
"""how an evaluation runs, not what it computes: left out of results.json (and evaluate.toml), which is
then the same bytes however many processes made it"""


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties); nan with fewer than 3 pairs."""
    a, b = np.asarray(x, float), np.asarray(y, float)
    if len(a) < 3:
        return float("nan")

    def rank(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        for value in np.unique(v):  # ties share their mean rank
            tied = v == value
            r[tied] = r[tied].mean()
        return r

    ra, rb = rank(a), rank(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def _behavior(
    ds: Dataset,
    fold: int,
    config: BehaviorConfig,
    out: Path,
    log: Callable[[str], None],
    *,
    onsets_at: float | None = None,
    onset: OnsetConfig | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """pi_b(laugh | s) at the test rows (cached in EVAL keyed by dataset, fold and config) and its calibration.

    ``onsets_at`` (the bout model's gap in steps) fits the onset hazard instead, on the training rows where
    the agent was ready (not laughing, the gap passed) with an onset as the label: by ``onset`` (a
    classifier chosen by held-out log-loss, ``_onset``) or, with ``onset.model == "knn"``, the neighbours.
    """
    identity = [ds.manifest.config_hash, ds.manifest.corpus_fingerprint, len(ds)]
    onset = onset or OnsetConfig()
    classifier = onsets_at is not None and onset.model != "knn"
    spec: list[Any] = [str(ds.path.resolve()), identity, fold, dataclasses.asdict(config), onsets_at]
    if classifier:
        spec = [str(ds.path.resolve()), identity, fold, onset.to_dict(), onsets_at]
    key = hashlib.sha1(json.dumps(spec).encode()).hexdigest()[:16]
    cache = out / f"behavior-fold{fold}-{key}.npz"
    test = ds.split(fold, "test")
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in test])
    report: dict[str, Any] = {}
    if cache.exists():
        with np.load(cache) as data:
            p = data["laugh"]
            if "report" in data.files:
                report = json.loads(str(data["report"]))
        log(f"behavior policy: cached {cache.name}")
    elif classifier:
        assert onsets_at is not None
        p, report = _onset_hazard(ds, fold, onset, onsets_at, log)
        _save_behavior(cache, p, report)
    else:
        train = ds.split(fold, "train")
        train_rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train])
        mean, std = ds.normalization(fold)
        actions = np.asarray(ds.actions[train_rows])
        if onsets_at is not None:
            _, elapsed, silent = gate_trace(actions, np.array([t.length for t in train]))
            ready = (elapsed == 0) & (silent >= onsets_at)
            train_rows, actions = train_rows[ready], actions[ready]
        what = "onsets at ready" if onsets_at is not None else "training"
        log(f"behavior policy: {config.k} nearest neighbours over {len(train_rows):,} {what} states")
        # rows= reads the memory map in chunks instead of copying the training split first
        model = fit_behavior(ds.states, actions, mean=mean, std=std, config=config, rows=train_rows)
        p = np.asarray(model.laugh_probability(ds.states, rows=rows), np.float64)
        report = {"kind": "knn"} if onsets_at is not None else {}
        _save_behavior(cache, p, report)
    if onsets_at is not None:
        return p, report
    cal = calibration(p, np.asarray(ds.actions[rows]))
    plot_calibration(cal, out / "calibration.png")
    return p, cal.to_dict()


def _save_behavior(cache: Path, p: np.ndarray, report: dict[str, Any]) -> None:
    with atomic_binary(cache) as f:
        np.savez(f, laugh=p, report=np.array(json.dumps(report)))


def _onset_hazard(
    ds: Dataset, fold: int, config: OnsetConfig, gap: float, log: Callable[[str], None]
) -> tuple[np.ndarray, dict[str, Any]]:
    """The onset hazard (``_onset``) fitted on the training split's ready steps, at every test row."""
    train, test = ds.split(fold, "train"), ds.split(fold, "test")
    mean, std = ds.normalization(fold)

    def ready_rows(trajectories: Sequence[Any]) -> tuple[np.ndarray, ...]:
        """Rows, logged actions, steps since the last laugh, ready steps, trajectory index."""
        rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in trajectories])
        actions = np.asarray(ds.actions[rows])
        _, elapsed, silent = gate_trace(actions, np.array([t.length for t in trajectories]))
        which = np.repeat(np.arange(len(trajectories)), [t.length for t in trajectories])
        return rows, actions, silent, (elapsed == 0) & (silent >= gap), which

    rows, actions, silent, ready, which = ready_rows(train)
    held = which[ready] >= len(train) - max(1, round(config.validation_share * len(train)))
    onsets = int(actions[ready].sum())
    log(f"behavior policy: onset hazard over {int(ready.sum()):,} ready training steps ({onsets} onsets)")
    features = onset_features(ds.states, silent[ready], mean, std, rows=rows[ready])
    hazard = fit_onset_hazard(features, actions[ready], held, config, log=log)
    del features
    test_rows, _, test_silent, _, _ = ready_rows(test)
    p = hazard.predict(onset_features(ds.states, test_silent, mean, std, rows=test_rows))
    log(f"behavior policy: onset hazard {hazard.kind} (lowest held-out log-loss)")
    return np.clip(p, 1e-9, 1 - 1e-9), hazard.report()


def _foreign(run: str | os.PathLike[str], ds: Dataset, fold: int) -> str:
    """Why ``run`` was not trained on this dataset's fold ``fold`` ('' when it was, or when it cannot tell)."""
    path = Path(run) / "model" / "model.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return ""  # load_policy names the problem
    if isinstance(meta.get("fold"), int) and meta["fold"] != fold:
        return f"trained on fold {meta['fold']}, evaluated on fold {fold} (its training data would be test data)"
    identity = meta.get("dataset_identity")
    if isinstance(identity, dict):
        for key, value in identity.items():
            if value is not None and ds.manifest.identity.get(key) not in (None, value):
                return f"trained on another dataset ({key} {value}, this one {ds.manifest.identity.get(key)})"
    return ""


def _laughing(model: ActionModel, choose: np.ndarray, lengths: np.ndarray, bout: bool) -> float:
    """The share of steps a policy would laugh, acting with its choices through the gate (bout), or chosen (step)."""
    if not bout:
        return float(np.mean(choose))
    return float(np.mean(model.realised_laughing(model.target_onset(choose), lengths)))


def spearman_ceiling(split_half: float) -> float:
    """The Spearman a perfect estimator would expect against this truth: the root of its reliability.

    The split-half correlation r is that of two half truths; the whole truth's reliability follows by
    Spearman-Brown, 2r / (1 + r), and an error-free value correlates with a noisy measure of itself
    by the square root of the measure's reliability (0 when r <= 0).
    """
    if not np.isfinite(split_half):
        return float("nan")
    if split_half <= 0:
        return 0.0
    return float(np.sqrt(2 * split_half / (1 + split_half)))


def _split_half(values: np.ndarray) -> float:
    """Spearman between the policies' true values from the first and the second half of the rollouts."""
    if values.shape[-1] < 2:
        return float("nan")
    half = values.shape[-1] // 2
    return spearman(values[..., :half].mean(axis=(1, 2)), values[..., half:].mean(axis=(1, 2)))


def evaluate_runs(
    runs: Sequence[str | os.PathLike[str]],
    dataset_path: str | os.PathLike[str],
    fold: int,
    out: str | os.PathLike[str],
    config: EvaluateConfig | None = None,
    *,
    truth: bool = False,
    extra: Mapping[str, Any] | None = None,
    log: Callable[[str], None] = lambda message: None,
) -> Evaluation:
    """Evaluate ``runs`` on fold ``fold``'s test split of the dataset; write EVAL; return what results.json holds.

    ``extra`` names further simulator policies whose truth is replayed on the same windows beside the
    evaluated ones (``Evaluation.extra_truth``; no estimates). With ``truth`` and ``truth_workers > 1``
    the replays run in a spawned process, so a script that calls this needs the usual
    ``if __name__ == "__main__":`` guard (the CLI has it).
    """
    c = config or EvaluateConfig()
    if Dataset(dataset_path).kinds.multi:  # transitional: the K-kind twin until it folds in here
        from backchannel.evaluate._kinds import KindEvalConfig, evaluate_kinds

        kinds = KindEvalConfig(
            ope=c.ope,
            estimators=tuple(e for e in c.estimators if e in KindEvalConfig().estimators or e in DOUBLY_ROBUST),
            headline=c.headline,
            shares=c.fractions,
            action_model=c.action_model,
            truth_per_trajectory=c.truth_per_trajectory,
            truth_rollouts=c.truth_rollouts,
            fqe=c.fqe,
            dr_policies=c.dr_policies,
        )
        return evaluate_kinds(runs, dataset_path, fold, out, kinds, truth=truth, extra=dict(extra or {}), log=log)
    if extra:
        raise ParameterError("evaluate_runs: extra truth policies are replayed for datasets of several kinds only")
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(max(1, c.threads))
    try:
        with contextlib.ExitStack() as cleanup:  # a truth replaying beside is stopped if the evaluation fails
            return _evaluate(runs, dataset_path, fold, out, c, truth=truth, log=log, cleanup=cleanup)
    finally:
        torch.set_num_threads(before)


def _evaluate(
    runs: Sequence[str | os.PathLike[str]],
    dataset_path: str | os.PathLike[str],
    fold: int,
    out: str | os.PathLike[str],
    c: EvaluateConfig,
    *,
    truth: bool,
    log: Callable[[str], None],
    cleanup: contextlib.ExitStack,
) -> Evaluation:
    root = Path(out)
    ds = Dataset(dataset_path)
    test = ds.split(fold, "test")
    train = ds.split(fold, "train")
    # every run checked before any work or any folder: its own fold and dataset, unless allowed
    foreign_of = {str(run): _foreign(run, ds, fold) for run in runs}
    for where, foreign in foreign_of.items():
        if foreign and not c.allow_other_fold:
            raise ParameterError(
                f"{Path(where) / 'model' / 'model.json'}: {foreign}; pass --allow-other-fold to evaluate it"
            )
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "evaluate.toml", c.to_toml())
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in test])
    lengths = np.array([t.length for t in test])
    actions = np.asarray(ds.actions[rows], np.int64)
    rewards = np.asarray(ds.rewards[rows], np.float64)
    causal = [e for e in c.estimators if e.startswith("causal")]
    events = ds.connection_events(rows).astype(np.float64) if (causal or ds.events is not None) else None
    step_s = test[0].step_s if test else 0.025

    # the action model: the agent speakers' laugh lengths and onset rate in the training split
    train_rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train]) if train else rows
    train_lengths = np.array([t.length for t in train]) if train else lengths
    model = ActionModel.fit(np.asarray(ds.actions[train_rows]), train_lengths, config=c.action_model, step_s=step_s)
    bout = c.action_model.kind == "bout"
    _, elapsed, silent = gate_trace(actions, lengths)
    ready = (elapsed == 0) & (silent >= model.gap)

    origin = None
    if truth or c.behavior_source == "oracle" or c.references:
        from backchannel.evaluate._truth import simulated_origin

        try:
            origin = simulated_origin(ds)
        except BackchannelError:
            if truth or c.behavior_source == "oracle":
                raise
    opc = dataclasses.replace(c.ope, window=ds.reward_config.window_steps(step_s), window_s=ds.reward_config.window_s)

    points = None
    if truth:
        from backchannel.evaluate._truth import truth_points

        assert origin is not None
        points = truth_points(test, origin, per_trajectory=c.truth_per_trajectory, horizon=opc.horizon, seed=opc.seed)
        log(f"ground truth: {len(points.step)} windows x {c.truth_rollouts} rollouts per policy")

    results: dict[str, Any] = {
        "dataset": str(dataset_path),
        "fold": fold,
        "test_steps": int(len(rows)),
        "test_trajectories": len(test),
        "actions": list(ds.action_names),
        "data_action_share": {name: float(np.mean(actions == code)) for code, name in enumerate(ds.action_names)},
        "headline_estimator": c.headline,
        "action_model": model.to_dict(),
        "config": {k: v for k, v in c.to_dict().items() if k not in _HOW},
        "runs": {},
    }
    wanted: list[tuple[str, str, Callable[[bool], Any]]] = []  # (run, policy name, make its sim policy)
    identities: list[Any] = []  # what each wanted policy's truth depends on (the truth cache's key)
    columns: dict[str, np.ndarray] = {}

    # 1. every run's policies (what the truth replays needs: it starts before the estimators' work)
    pending: list[tuple[dict[str, Any], np.ndarray, bool]] = []  # (record, pi, with FQE): estimated below
    dr_estimators = [e for e in c.estimators if e in DOUBLY_ROBUST]
    for run in runs:
        name = Path(run).name
        if name in results["runs"]:
            raise ParameterError(f"two runs are named {name!r}; give each RUN a distinct folder name")
        foreign = foreign_of[str(run)]
        log(f"{name}: scoring {len(rows):,} test steps")
        net = load_policy(run)
        scores = laugh_scores(q_values(net, ds, test))
        entry: dict[str, Any] = {"path": str(run), "model": net.config.kind, "policies": {}}
        if foreign:
            entry["other_fold"] = foreign
        confidence = 1 - c.action_model.explore
        for policy in target_policies(scores, fractions=c.fractions, confidence=confidence, model=model, ready=ready):
            choose = policy.chooses_laugh(scores)
            pi = model.target_laugh(choose, actions, lengths)
            want_dr = c.dr_policies == "all" or policy.kind == "greedy"
            record: dict[str, Any] = {
                "kind": policy.kind,
                "fraction": _laughing(model, choose, lengths, bout),
                "chosen_fraction": float(np.mean(choose)),
                "requested_fraction": policy.fraction,
                "onsets_per_ready_step": float(np.mean(choose[ready])) if ready.any() else float("nan"),
                "threshold": policy.threshold,
            }
            pending.append((record, pi, want_dr and bool(dr_estimators)))
            if truth and (policy.kind == "greedy" or policy.fraction in c.truth_fractions):
                identities.append([name, policy.name, _model_digest(run), float(policy.threshold)])
                wanted.append(
                    (
                        name,
                        policy.name,
                        lambda det, net=net, policy=policy: NetworkPolicy(  # type: ignore[misc]
                            net, policy, deterministic=det, model=model
                        ),
                    )
                )
            entry["policies"][policy.name] = record
            columns[f"{name}:{policy.name}"] = pi
        results["runs"][name] = entry
    references: list[tuple[dict[str, Any], np.ndarray]] = []  # (record, pi): estimated below, without FQE
    if c.references and bout:
        refs: dict[str, tuple[np.ndarray, Callable[[Any], np.ndarray]]] = {
            "never": (np.zeros(len(rows)), ReferenceOnset(model, "never")),
            "random-bouts": (np.full(len(rows), np.nan), ReferenceOnset(model, "random")),
        }
        if origin is not None:
            from backchannel.evaluate._truth import opportunity_open

            refs["oracle"] = (opportunity_open(test, origin).astype(np.float64), ReferenceOnset(model, "oracle"))
        entry = {"path": None, "model": "reference", "policies": {}}
        for ref, (choice, onset_fn) in refs.items():
            if ref == "random-bouts":
                pi = model.laugh_probability(np.full(len(rows), model.base_onset), elapsed, silent)
            else:
                pi = model.target_laugh(choice, actions, lengths)
            onset = np.full(len(rows), model.base_onset) if ref == "random-bouts" else model.target_onset(choice)
            record = {
                "kind": "reference",
                "fraction": float(np.mean(model.realised_laughing(onset, lengths))),
                "threshold": float("nan"),
            }
            entry["policies"][ref] = record
            references.append((record, pi))
            columns[f"reference:{ref}"] = pi
            if truth:
                identities.append(["reference", ref])
                wanted.append(("reference", ref, lambda det, fn=onset_fn: GatedPolicy(model, fn)))  # type: ignore[misc]
        results["runs"]["reference"] = entry

    # 2. the ground truth: cached, or replayed beside the estimators' work (in a process of its own when
    # truth_workers > 1; the values are the same wherever they are computed)
    truth_job: TruthJob | None = None
    cached_v: np.ndarray | None = None
    truth_names = ["behavior"] + [f"{w[0]}:{w[1]}" for w in wanted]
    truth_key = ""
    greedy = [w for w in wanted if w[1] == "greedy"]
    if truth:
        assert origin is not None and points is not None
        truth_key = _truth_key(ds, origin, points, identities, model, c, opc)
        cached_v = _cached_truth(root / "truth_windows.npz", truth_key, truth_names)
        if cached_v is not None:
            log(f"ground truth: {len(wanted)} policies, cached in truth_windows.npz (same policies, windows and world)")
        else:
            log(f"ground truth: {len(wanted)} policies and the batch data, replayed together")
        if c.deployed_dialogs > 0:
            log(
                f"ground truth deployed: {len(greedy)} greedy policies and the batch data over "
                f"{2 * c.deployed_dialogs} new dialogs per test session"
            )
        from backchannel.evaluate._truth import TruthJob, dataset_features

        truth_job = TruthJob(
            None if cached_v is not None else [None] + [w[2](False) for w in wanted],
            [[None] + [w[2](det) for w in greedy] for det in (False, True)] if c.deployed_dialogs > 0 else [],
            test,
            points,
            origin,
            rollouts=c.truth_rollouts,
            dialogs=c.deployed_dialogs,
            horizon=opc.horizon,
            gamma=opc.gamma,
            reward=ds.reward_config,
            features=dataset_features(ds),
            progress=c.progress,
            background=c.truth_workers > 1,
        )
        cleanup.callback(truth_job.close)

    # 3. the behaviour policy
    onset_calibration: dict[str, Any] | None = None
    onset_model: dict[str, Any] | None = None
    if c.behavior_source == "oracle":
        from backchannel.evaluate._truth import oracle_behavior

        assert origin is not None
        log("behavior policy: the simulator's true propensity (oracle)")
        behavior_laugh = np.clip(oracle_behavior(test, actions, origin), 1e-9, 1 - 1e-9)
        fitted = calibration(behavior_laugh, actions)
        plot_calibration(fitted, root / "calibration.png")
        cal = fitted.to_dict()
    elif c.behavior_source == "bout":
        hazard, onset_model = _behavior(ds, fold, c.behavior, root, log, onsets_at=model.gap, onset=c.onset)
        onset_calibration = calibration(hazard[ready], actions[ready]).to_dict()  # where the weights come from
        # inside a laugh the data's own length hazard; elsewhere (the gap too) the onset hazard
        cont = model.continuation[np.minimum(elapsed, model.max_steps)]
        behavior_laugh = np.clip(np.where(elapsed > 0, cont, hazard), 1e-9, 1 - 1e-9)
        fitted = calibration(behavior_laugh, actions)
        plot_calibration(fitted, root / "calibration.png")
        cal = fitted.to_dict()
    else:
        behavior_laugh, cal = _behavior(ds, fold, c.behavior, root, log)
    base = OPEData.binary(rewards, actions, behavior_laugh, behavior_laugh, lengths, events=events)
    oracle_base = None
    if c.compare_oracle and bout and origin is not None and c.behavior_source != "oracle" and events is not None:
        from backchannel.evaluate._truth import oracle_behavior

        true_pb = np.clip(oracle_behavior(test, actions, origin), 1e-9, 1 - 1e-9)
        oracle_base = OPEData.binary(rewards, actions, true_pb, true_pb, lengths, events=events)
    behavior = ESTIMATORS["behavior_value"](base, opc).to_dict()
    results["behavior"] = {
        "source": c.behavior_source,
        "calibration": cal,
        "onset_calibration": onset_calibration,
        "onset_model": onset_model,
        "value": behavior,
    }

    # 4. the estimates of every policy
    def estimate(pi: np.ndarray, q_hat: np.ndarray | None) -> dict[str, Any]:
        data = base.with_target(np.stack([1 - pi, pi], axis=1), q_hat)
        names = [
            e
            for e in c.estimators
            if not (e in dr_estimators and q_hat is None) and not (e.startswith("causal") and data.events is None)
        ]
        estimates: dict[str, Any] = {k: v.to_dict() for k, v in estimate_many(data, opc, names).items()}
        if oracle_base is not None and c.headline in ESTIMATORS and not c.headline.endswith("_dr"):
            with_truth = oracle_base.with_target(np.stack([1 - pi, pi], axis=1))
            estimates[f"{c.headline}@oracle_pi_b"] = ESTIMATORS[c.headline](with_truth, opc).to_dict()
        return estimates

    # the doubly robust estimators' models: every policy's fitted-Q evaluation at once, stacked
    with_fqe = [i for i, (_, _, dr) in enumerate(pending) if dr]
    q_hats: dict[int, np.ndarray] = {}
    if with_fqe:
        log(f"fitted-Q evaluation of {len(with_fqe)} policies, stacked")
        laugh = np.stack([pending[i][1] for i in with_fqe]).astype(np.float32)
        q_fitted = fit_fqe_many(ds, test, np.stack([1 - laugh, laugh], axis=2), c.fqe)
        q_hats = dict(zip(with_fqe, q_fitted, strict=True))
    for i, (record, pi, _) in enumerate(pending):
        record["estimates"] = estimate(pi, q_hats.get(i))
    del q_hats
    for record, pi in references:
        record["estimates"] = estimate(pi, None)

    # 5. the truth's summaries
    if truth:
        assert truth_job is not None and points is not None
        replayed, deployed = truth_job.result()
        if replayed is None:
            assert cached_v is not None
            v = cached_v
        else:
            v = replayed
            _save_truth(root / "truth_windows.npz", v, truth_names, points, truth_key)

        # The behaviour's value over *every* window is known (the data's mean window return), and each
        # policy's rollouts share the behaviour replay's windows and fresh random numbers: so a policy's
        # truth over every window is that value plus its mean paired gain over the replayed windows, whose
        # noise is far below that of the replayed values themselves (the windows' and rollouts' own noise
        # is common to all rows and cancels).
        everywhere = behavior["value"]
        replayed_behavior = v[0].mean(axis=-1)

        def summary(values: np.ndarray, unit: str = "windows") -> dict[str, float]:
            per = values.mean(axis=-1) if values.ndim > 1 else values
            sem = float(per.std(ddof=1) / np.sqrt(len(per))) if len(per) > 1 else float("nan")
            out = {"value": float(per.mean()), "sem": sem, unit: len(per)}
            if unit == "windows":
                gain = per - replayed_behavior
                out["sampled_windows_value"] = out["value"]
                out["sampled_windows_sem"] = sem
                out["gain"] = float(gain.mean())
                out["value"] = float(everywhere + gain.mean())
                out["sem"] = float(gain.std(ddof=1) / np.sqrt(len(gain))) if len(gain) > 1 else float("nan")
            return out

        results["behavior"]["truth"] = summary(v[0])
        for (run_name, policy_name, _), values in zip(wanted, v[1:], strict=True):
            results["runs"][run_name]["policies"][policy_name]["truth"] = summary(values)
        means = v.mean(axis=(1, 2))
        sems = np.array([summary(x)["sem"] for x in v[1:]]) if len(v) > 1 else np.array([np.nan])
        results["truth_quality"] = {
            "windows": int(v.shape[1]),
            "rollouts": int(v.shape[2]),
            "policies": int(v.shape[0]),
            "spread": float(means.std(ddof=1)) if len(means) > 1 else float("nan"),
            "median_sem": float(np.median(sems)),
            "sem_over_spread": float(np.median(sems) / means.std(ddof=1)) if len(means) > 1 else float("nan"),
            "split_half_spearman": _split_half(v),
            "spearman_ceiling": spearman_ceiling(_split_half(v)),
        }
        for key, d in zip(("deployed", "deployed_acting"), deployed, strict=False):
            # every policy met the same dialogs both times; the behaviour (None) is the same too
            if key == "deployed":
                results["behavior"]["deployed"] = summary(d[0], "dialogs")
            for (run_name, policy_name, _), values in zip(greedy, d[1:], strict=True):
                results["runs"][run_name]["policies"][policy_name][key] = summary(values, "dialogs")
    evaluation = Evaluation.from_dict(results)
    if truth:
        evaluation = dataclasses.replace(evaluation, truth_table=truth_table(evaluation))
    evaluation = with_selection(evaluation)
    _write_results_csv(root / "results.csv", evaluation)
    counted = events if events is not None else np.full(len(rows), np.nan)
    _write_steps(root / "steps.csv.gz", test, rows, actions, rewards, counted, behavior_laugh, columns)
    from backchannel.evaluate._figures import plot_ope_sweep

    plot_ope_sweep(evaluation, root / "ope.png", estimator=c.headline)
    # last: an evaluation with its results.json is finished (reproduce skips it), every other file written
    write_results(root, evaluation)
    return evaluation


# Bump when the simulator's truth changes what it computes for the same policies and windows.
TRUTH_VERSION = 1


def _model_digest(run: str | os.PathLike[str]) -> str:
    """A content hash of a run's model folder (weights and model.json): the policy a truth replays."""
    h = hashlib.sha1()
    folder = Path(run) / "model"
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        if path.is_file():
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _truth_key(
    ds: Dataset, origin: Any, points: Any, identities: list[Any], model: ActionModel, c: Any, opc: OPEConfig
) -> str:
    """What a window truth depends on: the world, the windows, the policies, the action model, the reward.

    The behaviour policy estimate and the estimators are not in it: re-evaluating a fold with another
    ``--behavior`` or estimator reuses the truth instead of replaying the world again.
    """
    h = hashlib.sha1()
    h.update(points.row.tobytes())
    h.update(points.trajectory.tobytes())
    spec = [
        TRUTH_VERSION,
        ds.manifest.config_hash,
        ds.manifest.corpus_fingerprint,
        origin.config.to_dict(),
        origin.seed,
        identities,
        model.to_dict(),
        dataclasses.asdict(ds.reward_config),
        c.truth_rollouts,
        opc.horizon,
        opc.gamma,
    ]
    h.update(json.dumps(spec, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _cached_truth(path: Path, key: str, names: list[str]) -> np.ndarray | None:
    """The saved window truth when it was computed for exactly this key (else None: replay)."""
    try:
        with np.load(path) as data:
            if "key" not in data.files or str(data["key"]) != key or list(data["names"]) != names:
                return None
            return np.asarray(data["values"])
    except (OSError, ValueError, KeyError):
        return None


def _save_truth(path: Path, values: np.ndarray, names: list[str], points: Any, key: str = "") -> None:
    """Every window's and rollout's true value, with the windows' places, so the truth can be re-analysed."""
    with atomic_binary(path) as f:
        np.savez(
            f,
            values=values,
            names=np.array(names),
            trajectory=points.trajectory,
            row=points.row,
            step=points.step,
            key=np.array(key),
        )


def truth_table(evaluation: Evaluation, truth: str = "truth") -> dict[str, Any]:
    """Per estimator: bias, RMSE and rank correlation of estimates against the truth over all policies.

    ``truth`` names the true value: ``truth`` (the same windows, replayed) or ``deployed`` (whole
    new dialogs). Also what ranking can be asked of it: the pairs the truth resolves and the share
    ordered right (:func:`resolved_concordance`); the estimator's median bootstrap standard error over
    the supported policies divided by the spread (standard deviation) of the true values
    (``se_over_spread``: what the estimator's own interval claims) and its RMSE against the truth over
    that spread (``rmse_over_spread``: what it achieves); and ``data_needed``, the factor of more test
    data at which the RMSE would fall to a quarter of the spread (the ratio at which the truth itself is
    asked to rank), if the error shrinks as one over the square root of the data, as a consistent
    estimator's does."""
    pairs: dict[str, list[tuple[float, float, bool, float, float]]] = {}
    for _, policy in evaluation.policies():
        true = getattr(policy, truth)
        if true is None:
            continue
        for estimator, estimate in policy.estimates.items():
            pairs.setdefault(estimator, []).append(
                (estimate.value, true.value, estimate.supported, true.sem, _bootstrap_se(estimate))
            )
    table = {}
    for estimator, values in pairs.items():
        est, tru, ok, sem, est_se = (np.array(x) for x in zip(*values, strict=True))
        ok = ok.astype(bool)
        resolved, concordant = resolved_concordance(est, tru, sem)
        spread = float(np.std(tru, ddof=1)) if len(tru) > 1 else float("nan")
        finite_se = est_se[ok & np.isfinite(est_se)]
        se_over_spread = float(np.median(finite_se) / spread) if len(finite_se) and spread > 0 else float("nan")
        finite = np.isfinite(est)
        err = est[finite] - tru[finite]
        with np.errstate(over="ignore"):  # importance sampling without normalisation can be astronomically off
            rmse = float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")
        keep = finite & ok
        table[estimator] = {
            "policies": int(len(est)),
            "bias": float(err.mean()) if len(err) else float("nan"),
            "relative_bias": float(err.mean() / np.mean(tru[finite])) if len(err) else float("nan"),
            "rmse": rmse,
            "spearman": spearman(est[finite], tru[finite]),
            "supported": int(keep.sum()),
            "spearman_supported": spearman(est[keep], tru[keep]),
            "resolved_pairs": resolved,
            "resolved_concordance": concordant,
            "se_over_spread": se_over_spread,
            "rmse_over_spread": rmse / spread if spread > 0 else float("nan"),
            "data_needed": float(max(1.0, (rmse / spread / 0.25) ** 2)) if spread > 0 else float("nan"),
        }
    return table


def _bootstrap_se(estimate: OPEResult) -> float:
    """The standard error implied by an estimate's percentile bootstrap interval (nan without one)."""
    from statistics import NormalDist

    low, high = estimate.ci_low, estimate.ci_high
    if not (np.isfinite(low) and np.isfinite(high)):
        return float("nan")
    z = NormalDist().inv_cdf(0.5 + float(estimate.confidence) / 2)
    return float((high - low) / (2 * z))


def resolved_concordance(estimates: np.ndarray, truths: np.ndarray, sems: np.ndarray) -> tuple[int, float]:
    r"""The pairs of policies the truth tells apart, and the share of them the estimates order the same way.

    A pair is resolved when its true values differ by more than twice the standard error of their
    difference, :math:`|v_i - v_j| > 2 \sqrt{se_i^2 + se_j^2}`. Spearman over all policies also scores
    the order of policies whose true values are within the truth's own noise (the split-half Spearman
    of ``truth_quality`` is its ceiling); this score does not. Ties in the estimates count half.
    """
    est, tru, se = (np.asarray(x, np.float64) for x in (estimates, truths, sems))
    keep = np.isfinite(est) & np.isfinite(tru) & np.isfinite(se)
    est, tru, se = est[keep], tru[keep], se[keep]
    i, j = np.triu_indices(len(tru), k=1)
    apart = np.abs(tru[i] - tru[j]) > 2 * np.sqrt(se[i] ** 2 + se[j] ** 2)
    if not apart.any():
        return 0, float("nan")
    sign = np.sign(tru[i] - tru[j])[apart] * np.sign(est[i] - est[j])[apart]
    return int(apart.sum()), float(np.mean(np.where(sign == 0, 0.5, sign > 0)))


def _blank(x: float) -> float | None:
    return None if np.isnan(x) else x


def _write_results_csv(path: Path, evaluation: Evaluation) -> None:
    header = ["run", "policy", "kind", "laugh_fraction", "estimator", "value", "ci_low", "ci_high", "ess_min"]
    header += ["truth", "truth_sem", "deployed", "deployed_sem", "deployed_acting", "deployed_acting_sem"]

    def truth_cells(*truths: TruthResult | None) -> list[Any]:
        return [x for t in truths for x in (("", "") if t is None else (t.value, t.sem))]

    def interval(e: OPEResult) -> list[Any]:
        return [_blank(e.ci_low), _blank(e.ci_high)]

    lines = []
    for run, p in evaluation.policies():
        for estimator, e in p.estimates.items():
            lines.append(
                [run.name, p.name, p.kind, p.fraction, estimator, e.value, *interval(e), _blank(e.ess_min)]
                + truth_cells(p.truth, p.deployed, p.deployed_acting)
            )
    b = evaluation.behavior
    lines.append(
        ["batch data", "behavior", "data", evaluation.data_action_fraction, "behavior_value", b.value.value]
        + [*interval(b.value), ""]
        + truth_cells(b.truth, b.deployed)
        + ["", ""]
    )
    with atomic_text(path) as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(lines)


def _write_steps(
    path: Path,
    test: Sequence[Any],
    rows: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    events: np.ndarray,
    behavior: np.ndarray,
    columns: dict[str, np.ndarray],
) -> None:
    """Every test step: trajectory, row, action, reward, counted CEs, pi_b(laugh) and each policy's pi(laugh)."""
    trajectory = np.concatenate([np.full(t.length, t.index) for t in test])
    step = np.concatenate([np.arange(t.length) for t in test])

    def field(values: np.ndarray, fmt: str) -> np.ndarray:
        """(n, width) bytes of the formatted values, padded with trailing spaces (int() and float() ignore them)."""
        distinct, found = np.unique(values, return_inverse=True)
        inverse: np.ndarray | None = found
        # a policy's pi(laugh) takes few values (onset choices, the lengths' continuation hazard), and
        # formatting is the cost (a few microseconds a value): each distinct value is formatted once
        if len(distinct) <= max(64, len(values) // 8):
            strings = np.array([fmt % v for v in distinct])
        else:
            strings, inverse = np.char.mod(fmt, values), None
        width = max(1, int(np.char.str_len(strings).max()))
        raw = strings.astype(f"S{width}").view(np.uint8).reshape(len(strings), width).copy()
        raw[raw == 0] = ord(" ")
        return raw if inverse is None else raw[inverse]

    comma = np.full((1, 1), ord(","), np.uint8)
    newline = np.full((1, 1), ord("\n"), np.uint8)
    # no file name and no time in the gzip header: the same steps give the same bytes (a resumed or
    # repeated evaluation is byte-identical; gzip.open(path) would store the temporary's name and the clock)
    with atomic_binary(path) as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, compresslevel=3, mtime=0) as f:
        f.write(
            (
                ",".join(["trajectory", "step", "row", "action", "reward", "events", "behavior_laugh", *columns]) + "\n"
            ).encode()
        )
        for lo in range(0, len(rows), 100_000):
            hi = min(len(rows), lo + 100_000)
            parts = [
                field(trajectory[lo:hi], "%d"),
                field(step[lo:hi], "%d"),
                field(rows[lo:hi], "%d"),
                field(actions[lo:hi], "%d"),
                field(rewards[lo:hi], "%.7g"),
                field(events[lo:hi], "%g"),
                field(behavior[lo:hi], "%.7g"),
                *(field(v[lo:hi], "%.7g") for v in columns.values()),
            ]
            pieces: list[np.ndarray] = []
            for part in parts:
                pieces += [part, np.repeat(comma, hi - lo, axis=0)]
            pieces[-1] = np.repeat(newline, hi - lo, axis=0)
            f.write(np.concatenate(pieces, axis=1).tobytes())


def write_results(folder: str | os.PathLike[str], evaluation: Evaluation) -> Path:
    """``folder/results.json``, written atomically: an evaluation with it is finished."""
    text = json.dumps(evaluation.to_dict(), indent=1, sort_keys=True, default=float) + "\n"
    return atomic_write_text(Path(folder) / "results.json", text)


def load_results(path: str | os.PathLike[str]) -> Evaluation:
    """An EVAL folder's results.json (or, from an older evaluation of several kinds, kinds_results.json)."""
    folder = Path(path)
    for name in ("results.json", "kinds_results.json"):
        file = folder / name
        if file.is_file():
            try:
                return Evaluation.from_dict(json.loads(file.read_text()))
            except (ValueError, KeyError, TypeError) as e:
                raise CheckpointError(f"{file}: not an evaluation's results ({type(e).__name__}: {e})") from None
    raise CheckpointError(f"{folder / 'results.json'}: not found; not an evaluation folder")
