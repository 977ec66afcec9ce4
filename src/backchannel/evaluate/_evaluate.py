"""``backchannel evaluate``: trained runs on one fold's test split, estimated and (simulated corpus) checked.

One pipeline for every action set (the paper's laugh is the one-kind case), in stages that hand frozen
records on: the action model of the training split (:class:`backchannel.actions.ActionModel`, the
dataset's kinds) -> the behaviour's propensity pi_b(a | h) at the test rows -> per run, Q at the test
rows and its target policies (:func:`backchannel.learn.target_policies`: greedy, the rate sweep, each
kind alone) and the reference policies -> every estimator -> optionally the ground truth of the same
policies on the same windows, of the greedy ones deployed over whole new dialogs, and of the policy
the selection picks -> ``EVAL/results.json``, ``results.csv``, ``steps.csv.gz`` (every step's pi, pi_b,
action, reward and trajectory, so anyone can recompute each estimate) and the figures.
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
from backchannel.actions import ActionModel, ActionsConfig, gate_trace
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import BackchannelError, CheckpointError, ParameterError, field_error_if
from backchannel.evaluate._behavior import BehaviorConfig, calibration, fit_behavior, plot_calibration
from backchannel.evaluate._fqe import FQEConfig, fit_fqe_many
from backchannel.evaluate._onset import OnsetConfig, fit_onset_model
from backchannel.evaluate._ope import DOUBLY_ROBUST, ESTIMATORS, OPEConfig, OPEData, OPEResult, estimate_many
from backchannel.evaluate._results import BehaviorResult, Evaluation, PolicyResult, RunResult, TruthResult
from backchannel.evaluate._selection import run_selections, select_policy, with_selection
from backchannel.evaluate._targets import Reference, ReferencePolicy
from backchannel.learn import DEFAULT_FRACTIONS, Choice, NetworkPolicy, load_policy, q_values, target_policies

if TYPE_CHECKING:
    from backchannel.evaluate._truth import SimulatedOrigin, TruthJob, TruthPoints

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
    """the rate sweep: each a rate policy that keeps this share of the steps in a bout"""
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
    headline: str = "per_decision_is"
    """the estimator the report leads with (results.json ``headline_estimator``): per-decision IS, the
    unnormalised form of causal WIS, which orders the supported policies best (docs/evaluation.md)"""
    action_model: ActionsConfig = field(default_factory=ActionsConfig)
    """how the target policies act: ``bout`` (onsets, human lengths; the default) or ``step`` (the paper's)"""
    behavior_source: str = "bout"
    """pi_b: ``bout`` (an onset hazard at ready steps, the laughs' continuation), ``knn`` (the paper's
    per-step kNN), or ``oracle`` (the simulator's true propensity; simulated corpus only)"""
    onset: OnsetConfig = field(default_factory=OnsetConfig)
    """``bout``: the onset hazard's model (default: chosen by held-out log-loss; ``knn``: neighbours)"""
    references: bool = True
    """also evaluate reference policies: never acting, random bouts at the data's rates, and (simulated
    corpus) the oracle that sees the user's opportunities"""
    ceilings: bool = True
    """with the truth, on a simulated corpus whose action set has laughs: also the ceilings of what the
    state allows (classifiers of the user's open opportunities trained on the fold's training dialogs with
    the hidden labels, from the state alone and with the states of the last 4 s; privileged, so
    references only), estimated, replayed on the windows and deployed"""
    per_kind: bool = True
    """several kinds: also each kind alone (greedy over that kind only): does the choice of kind matter?"""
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
    """ground truth for the greedy policy and these rate policies of every run (each costs a replay); the
    policy the selection picks is replayed too"""
    deployed_dialogs: int = 4
    """ground truth deployed: new dialogs per test session and role for each greedy policy (0: none),
    both as evaluated (``deployed``: 0.95 on the choice) and acting on its choice alone (``deployed_acting``)"""
    selected_dialogs: int = 0
    """ground truth deployed: new dialogs per test session and role for the recommended policy, acting on its
    choice alone (its ``deployed_acting``, the deployed gain of ``selected``; ``reproduce``: 20); where this is
    no more than ``deployed_dialogs``, it is deployed as the others are"""

    progress: bool = True
    """progress bars over the ground truth's replays"""

    def __post_init__(self) -> None:
        if self.behavior_source not in ("bout", "knn", "oracle"):
            raise ParameterError(f"EvaluateConfig.behavior_source={self.behavior_source!r} must be bout|knn|oracle")
        field_error_if(self.headline not in self.estimators, self, "headline", "is not among the estimators")
        for name in ("deployed_dialogs", "selected_dialogs"):
            field_error_if(getattr(self, name) < 0, self, name, "must be >= 0")
        unknown = [e for e in self.estimators if e not in ESTIMATORS]
        if unknown:
            raise ParameterError(f"unknown estimator(s) {unknown}; known: {', '.join(ESTIMATORS)}")
        field_error_if(self.dr_policies not in ("greedy", "all"), self, "dr_policies", "must be greedy|all")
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
    from scipy.stats import rankdata

    if len(x) < 3:
        return float("nan")
    ra, rb = rankdata(np.asarray(x, float)) - 1, rankdata(np.asarray(y, float)) - 1  # 0-based mean ranks
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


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


@dataclass(frozen=True)
class _Split:
    """The fold's test split as every stage reads it: the logged rows, and the gate's state at each."""

    ds: Dataset
    fold: int
    test: list[Trajectory]
    rows: np.ndarray
    lengths: np.ndarray
    codes: np.ndarray
    rewards: np.ndarray
    events: np.ndarray | None
    speaking: np.ndarray
    current: np.ndarray
    elapsed: np.ndarray
    silent: np.ndarray
    opc: OPEConfig
    """the estimators' config with the dataset's reward window"""
    origin: SimulatedOrigin | None
    """the simulated world of the corpus (None: a recorded corpus)"""

    @property
    def step_s(self) -> float:
        return self.test[0].step_s if self.test else 0.025


def _split(ds: Dataset, fold: int, c: EvaluateConfig, truth: bool) -> _Split:
    test = ds.split(fold, "test")
    rows = Dataset.rows(test)
    lengths = np.array([t.length for t in test])
    codes = np.asarray(ds.actions[rows], np.int64)
    causal = any(e.startswith("causal") for e in c.estimators)
    events = ds.connection_events(rows).astype(np.float64) if (causal or ds.events is not None) else None
    step_s = test[0].step_s if test else 0.025
    opc = dataclasses.replace(c.ope, window=ds.reward_config.window_steps(step_s), window_s=ds.reward_config.window_s)
    origin = None
    if truth or c.behavior_source == "oracle" or c.references:
        from backchannel.evaluate._truth import simulated_origin

        try:
            origin = simulated_origin(ds)
        except BackchannelError:
            if truth or c.behavior_source == "oracle":
                raise
    current, elapsed, silent = gate_trace(codes, lengths)
    rewards = np.asarray(ds.rewards[rows], np.float64)
    speaking = ds.agent_speaking(rows)
    return _Split(
        ds, fold, test, rows, lengths, codes, rewards, events, speaking, current, elapsed, silent, opc, origin
    )


def _action_model(s: _Split, config: ActionsConfig) -> ActionModel:
    """The action model of the training split (the test split when there is none): each kind's lengths and
    onset rate, with the dataset's kinds and logging rules (and its gaps and medians, unless ``config`` sets them)."""
    kinds = s.ds.kinds
    parts: dict[str, Any] = {p: getattr(kinds, p) for p in ("actions", "priority", "while_speaking")}
    parts |= {p: getattr(kinds, p) for p in ("min_gap_s", "median_s") if getattr(config, p) == ()}
    train = s.ds.split(s.fold, "train") or s.test
    rows = Dataset.rows(train)
    return ActionModel.fit(
        np.asarray(s.ds.actions[rows]),
        np.array([t.length for t in train]),
        s.ds.agent_speaking(rows),
        config=dataclasses.replace(config, **parts),
        step_s=s.step_s,
    )


@dataclass(frozen=True)
class _Behaviour:
    """pi_b(a | h_t) (N, K + 1) at the test rows, how it was had, and the OPE rows it makes."""

    probabilities: np.ndarray
    result: BehaviorResult
    base: OPEData
    oracle_base: OPEData | None
    """the same rows with the simulator's true pi_b (``compare_oracle``), else None"""


def _propensity(s: _Split, model: ActionModel, c: EvaluateConfig, root: Path, log: Callable[[str], None]) -> Any:
    """(pi_b of each kind (N, K) at the test rows, the onset calibration, the onset model's report)."""
    if c.behavior_source == "oracle":
        from backchannel.evaluate._truth import oracle_behavior

        if s.origin is None or model.k != 1:
            raise ParameterError("--behavior oracle: the simulator's propensity is known for laughs only")
        log("behavior policy: the simulator's true propensity (oracle)")
        return oracle_behavior(s.test, s.codes, s.origin)[:, None], None, None
    identity = [s.ds.manifest.config_hash, s.ds.manifest.corpus_fingerprint, len(s.ds)]
    knn = c.behavior_source == "knn" or c.onset.model == "knn"
    what = c.behavior.to_dict() if knn else c.onset.to_dict()
    spec = [str(s.ds.path.resolve()), identity, s.fold, c.behavior_source, what, model.to_dict()]
    cache = root / f"behavior-fold{s.fold}-{hashlib.sha1(json.dumps(spec).encode()).hexdigest()[:16]}.npz"
    if cache.exists():
        with np.load(cache) as data:
            onset, report = np.asarray(data["onset"]), json.loads(str(data["report"]))
        log(f"behavior policy: cached {cache.name}")
    elif c.behavior_source == "knn":  # the paper's: pi_b of each kind at every step, over every training state
        train = s.ds.split(s.fold, "train")
        train_rows = Dataset.rows(train)
        mean, std = s.ds.normalization(s.fold)
        log(f"behavior policy: {c.behavior.k} nearest neighbours over {len(train_rows):,} training states")
        codes = np.asarray(s.ds.actions[train_rows])
        neighbours = fit_behavior(s.ds.states, codes, mean=mean, std=std, config=c.behavior, rows=train_rows)
        onset, report = neighbours.action_probabilities(s.ds.states, rows=s.rows, kinds=model.k), {}
    else:
        onset, report = fit_onset_model(s.ds, s.fold, model, c.onset, c.behavior, log=log)
    if not cache.exists():
        with atomic_binary(cache) as f:
            np.savez(f, onset=onset, report=np.array(json.dumps(report)))
    if c.behavior_source == "knn":
        return onset, None, None
    ready = model.ready(s.current, s.silent, s.speaking).any(axis=1)
    onset_calibration = calibration(onset.sum(axis=1)[ready], s.codes[ready] > 0).to_dict()
    # inside a bout the data's own length hazard; elsewhere (the gap too) the onset propensity, of the
    # kinds that may start while the agent does what it does
    cont = model.continuations[s.current, np.minimum(s.elapsed, model.continuations.shape[1] - 1)]
    inside = (s.current[:, None] == np.arange(1, model.k + 1)[None, :]) * cont[:, None]
    allowed = ~s.speaking[:, None] | model.speaking_allowed[None, :]
    return np.where(s.current[:, None] > 0, inside, onset * allowed), onset_calibration, report


def _behaviour(s: _Split, model: ActionModel, c: EvaluateConfig, root: Path, log: Callable[[str], None]) -> _Behaviour:
    kinds, onset_calibration, onset_model = _propensity(s, model, c, root, log)
    kinds = np.clip(kinds, 1e-9, 1 - 1e-9)
    pb = np.concatenate([1.0 - kinds.sum(axis=1, keepdims=True), kinds], axis=1)
    fitted = calibration(kinds.sum(axis=1), s.codes > 0)
    plot_calibration(fitted, root / "calibration.png")
    taken = np.clip(pb[np.arange(len(pb)), s.codes], 1e-9, 1 - 1e-9)
    base = OPEData(s.rewards, taken, taken, s.lengths, actions=s.codes, events=s.events)
    oracle_base = None
    bout = model.config.model == "bout"
    if (
        c.compare_oracle
        and bout
        and s.origin
        and c.behavior_source != "oracle"
        and s.events is not None
        and model.k == 1
    ):
        from backchannel.evaluate._truth import oracle_behavior

        true_pb = np.clip(oracle_behavior(s.test, s.codes, s.origin), 1e-9, 1 - 1e-9)
        true_taken = np.where(s.codes == 1, true_pb, 1.0 - true_pb)
        oracle_base = OPEData(s.rewards, true_taken, true_taken, s.lengths, actions=s.codes, events=s.events)
    result = BehaviorResult(
        value=ESTIMATORS["behavior_value"](base, s.opc),
        source=c.behavior_source,
        calibration=fitted.to_dict(),
        onset_calibration=onset_calibration,
        onset_model=onset_model,
    )
    return _Behaviour(pb, result, base, oracle_base)


@dataclass(frozen=True)
class _Candidate:
    """A policy to estimate and perhaps replay: its record (no estimates yet), pi (N, K + 1) at the test rows."""

    run: str
    record: PolicyResult
    pi: np.ndarray
    fqe: bool
    """the doubly robust estimators get a fitted-Q evaluation of it"""
    sim_policy: Callable[[bool], Any]
    """``deterministic -> SimPolicy``: the policy as the simulator runs it"""
    identity: list[Any]
    """what its truth depends on (the truth cache's key)"""
    replay: bool
    """its truth is replayed on the windows with the others (greedy, ``truth_fractions``, references)"""

    @property
    def label(self) -> str:
        return f"{self.run}:{self.record.name}"


def _acting(model: ActionModel, choice: Choice, q: np.ndarray, s: _Split) -> dict[str, Any]:
    """How often ``choice`` acts: its share of the steps in each action acting through the gate (bout) or chosen
    (step), the share of the steps its choice acts, and of the ready steps."""
    chosen = choice.choose(q)
    if model.config.model == "bout":
        codes = model.realised_actions(lambda rows, allowed: choice.choose(q[rows], allowed), s.lengths, s.speaking)
    else:
        codes = chosen
    share = model.shares_of(codes)
    ready = model.ready(s.current, s.silent, s.speaking).any(axis=1)
    before = np.concatenate([[0], codes[:-1]])
    before[np.cumsum(s.lengths)[:-1]] = 0  # each trajectory starts outside a bout
    minutes = len(codes) * model.step_s / 60.0
    return {
        "onsets_per_minute": float(np.sum((codes > 0) & (codes != before)) / minutes) if minutes else float("nan"),
        "fraction": float(np.sum(share[1:])),
        "realised_share": {name: float(v) for name, v in zip(model.names, share, strict=True)},
        "chosen_fraction": float(np.mean(chosen > 0)),
        "onsets_per_ready_step": float(np.mean(chosen[ready] > 0)) if ready.any() else float("nan"),
    }


def _run_candidates(
    run: str | os.PathLike[str], s: _Split, model: ActionModel, c: EvaluateConfig, foreign: str
) -> tuple[RunResult, list[_Candidate]]:
    """A run's target policies: their records (how often each acts, its threshold) and pi at the test rows."""
    name = Path(run).name
    net = load_policy(run)
    if net.config.actions != model.k + 1:
        raise ParameterError(f"{run}: the network has {net.config.actions} actions, the dataset {model.k + 1}")
    model = _own_gaps(run, model)
    q = q_values(net, s.ds, s.test)
    bout = model.config.model == "bout"
    allowed = model.ready(s.current, s.silent, s.speaking)
    digest = _model_digest(run)
    out = []
    for choice in target_policies(q, allowed, model, fractions=c.fractions, per_kind=c.per_kind):
        pi = model.target_probabilities(choice.choose(q, allowed if bout else None), s.codes, s.lengths, s.speaking)
        kind = "only" if choice.only else choice.kind
        acting = _acting(model, choice, q, s)
        requested = acting["chosen_fraction"] if choice.kind == "greedy" else choice.fraction  # greedy: as chosen
        record = PolicyResult(choice.name, kind, {}, requested_fraction=requested, threshold=choice.threshold, **acting)
        out.append(
            _Candidate(
                name,
                record,
                pi,
                fqe=c.dr_policies == "all" or kind == "greedy",
                sim_policy=lambda det, choice=choice: NetworkPolicy(net, model, choice=choice, deterministic=det),  # type: ignore[misc]
                identity=[name, choice.name, digest, float(choice.threshold)],
                replay=choice.kind == "greedy" or choice.fraction in c.truth_fractions,
            )
        )
    run_result = RunResult(name, net.config.kind, {}, path=str(run), other_fold=foreign or None)
    return run_result, out


def _own_gaps(run: str | os.PathLike[str], model: ActionModel) -> ActionModel:
    """``model`` with the run's own minimum gaps where they are longer (a refractory period its policy keeps,
    in its model folder's action model), so that its targets act here as they do deployed."""
    spec = json.loads((Path(run) / "model" / "model.json").read_text()).get("agent") or {}
    own = ActionModel.from_dict(spec["action_model"]) if "action_model" in spec else None
    if own is None or own.names != model.names or not (own.gaps > model.gaps).any():
        return model
    return model.with_min_gap(tuple(max(own.config.gap_s(k), model.config.gap_s(k)) for k in model.names[1:]))


def _references(s: _Split, model: ActionModel, *, ceilings: bool) -> list[Reference]:
    """Never (exploration alone), random bouts at the data's rates, and on a simulated corpus the oracle
    (its pi at the test rows known where the corpus keeps the openings it sees: laughs' opportunities)
    and, with ``ceilings``, the ceilings."""
    n = len(s.rows)
    onsets: dict[str, np.ndarray | None] = {
        "never": model.target_onset(np.zeros(n, np.int64)),
        "random-bouts": np.broadcast_to(model.h0, (n, model.k)).copy(),
    }
    if s.origin is not None:
        from backchannel.evaluate._truth import opportunity_open

        onsets["oracle"] = (
            model.target_onset(opportunity_open(s.test, s.origin).astype(np.int64)) if model.k == 1 else None
        )
    kinds = {"never": "never", "random-bouts": "random", "oracle": "oracle"}
    return [
        Reference(
            name,
            None if onset is None else model.probabilities(onset, s.current, s.elapsed, s.silent, s.speaking),
            onset,
            lambda deterministic=False, kind=kinds[name]: ReferencePolicy(model, kind),  # type: ignore[misc]
        )
        for name, onset in onsets.items()
    ] + (_ceilings(s, model) if ceilings else [])


def _ceilings(s: _Split, model: ActionModel) -> list[Reference]:
    """The ceilings of what the state allows (:mod:`backchannel.evaluate._ceiling`), as references."""
    if s.origin is None or "laugh" not in model.names:
        return []
    from backchannel.evaluate._ceiling import ceiling_references

    out = []
    for ce in ceiling_references(s.ds, s.fold, s.origin, model, s.test):
        onset = model.target_onset(ce.choice)
        pi = model.probabilities(onset, s.current, s.elapsed, s.silent, s.speaking)
        out.append(Reference(ce.name, pi, onset, lambda deterministic=False, ce=ce: ce.sim_policy(), ce.digest))  # type: ignore[misc]
    return out


def _reference_candidates(references: Sequence[Reference], s: _Split, model: ActionModel) -> list[_Candidate]:
    out = []
    for ref in references:
        if ref.pi is None:
            continue
        fraction = (
            float(np.mean(model.realised(ref.onset, s.lengths) > 0))
            if model.k == 1 and ref.onset is not None
            else float("nan")
        )
        record = PolicyResult(ref.name, "reference", {}, fraction=fraction, threshold=float("nan"))
        identity = ["reference", ref.name] + ([ref.digest] if ref.digest else [])
        out.append(_Candidate("reference", record, ref.pi, False, ref.sim_policy, identity, True))
    return out


def _estimates(
    candidates: Sequence[_Candidate], b: _Behaviour, s: _Split, c: EvaluateConfig, log: Callable[[str], None]
) -> list[dict[str, OPEResult]]:
    """Every estimator of every candidate; the doubly robust ones with a fitted-Q evaluation of each, stacked."""
    dr = [e for e in c.estimators if e in DOUBLY_ROBUST]
    with_fqe = [i for i, x in enumerate(candidates) if x.fqe and dr]
    q_hats: dict[int, np.ndarray] = {}
    if with_fqe:
        log(f"fitted-Q evaluation of {len(with_fqe)} policies, stacked")
        probs = np.stack([candidates[i].pi for i in with_fqe]).astype(np.float32)
        probs[..., 0] = 1 - probs[..., 1:].sum(axis=-1)  # rows summing to 1 in float32
        q_hats = dict(zip(with_fqe, fit_fqe_many(s.ds, s.test, probs, c.fqe), strict=True))
    out = []
    for i, x in enumerate(candidates):
        data = b.base.with_target(x.pi, q_hats.pop(i, None))
        names = [e for e in c.estimators if not (e in dr and data.q_hat is None)]
        names = [e for e in names if not (e.startswith("causal") and data.events is None)]
        estimates = dict(estimate_many(data, s.opc, names))
        if b.oracle_base is not None and not c.headline.endswith("_dr"):
            estimates[f"{c.headline}@oracle_pi_b"] = ESTIMATORS[c.headline](b.oracle_base.with_target(x.pi), s.opc)
        out.append(estimates)
    return out


@dataclass(frozen=True)
class _Replay:
    """What the truth replays: on the windows (the behaviour first), deployed (the behaviour first, as
    evaluated and acting), and the cache of the window truth (no key: not cached)."""

    window: list[_Candidate]
    deployed: list[_Candidate]
    extra: dict[str, Any]
    points: TruthPoints
    key: str
    cached: np.ndarray | None


def _start_truth(s: _Split, replay: _Replay, c: EvaluateConfig, *, background: bool, beside: bool = False) -> TruthJob:
    window = [None] + [x.sim_policy(False) for x in replay.window] + list(replay.extra.values())
    deployed = [[None] + [x.sim_policy(det) for x in replay.deployed] for det in (False, True)]
    return _truth_job(
        s,
        c,
        None if replay.cached is not None else window,
        deployed if c.deployed_dialogs > 0 and replay.deployed else [],
        replay.points,
        dialogs=c.deployed_dialogs,
        background=background,
        beside=beside,
    )


def _truth_job(
    s: _Split,
    c: EvaluateConfig,
    window: list[Any] | None,
    deployed: list[list[Any]],
    points: TruthPoints,
    *,
    dialogs: int,
    background: bool = False,
    beside: bool = False,
) -> TruthJob:
    """The truth of ``window`` (replayed on ``points``) and ``deployed`` (over ``dialogs`` new dialogs per test
    session and role), as the simulator of the split's corpus gives it (``background``, ``beside``: as
    :class:`~backchannel.evaluate._truth.TruthJob` takes them)."""
    from backchannel.evaluate._truth import TruthJob, dataset_features

    assert s.origin is not None
    return TruthJob(
        window,
        deployed,
        s.test,
        points,
        s.origin,
        rollouts=c.truth_rollouts,
        dialogs=dialogs,
        horizon=s.opc.horizon,
        gamma=s.opc.gamma,
        reward=s.ds.reward_config,
        features=dataset_features(s.ds),
        progress=c.progress,
        background=background,
        beside=beside,
    )


def _plan_truth(
    s: _Split,
    model: ActionModel,
    window: list[_Candidate],
    deployed: list[_Candidate],
    extra: Mapping[str, Any],
    c: EvaluateConfig,
    root: Path,
    cache: str,
    log: Callable[[str], None],
) -> _Replay:
    """What to replay, and the window truth when ``root / cache`` holds it for exactly these policies and windows."""
    from backchannel.evaluate._truth import truth_points

    assert s.origin is not None
    if model.k > 1 and not s.origin.config.multi:
        raise ParameterError(f"{s.origin.corpus}: simulated without kinds; its truth cannot replay {model.names[1:]}")
    points = truth_points(
        s.test, s.origin, per_trajectory=c.truth_per_trajectory, horizon=s.opc.horizon, seed=s.opc.seed
    )
    names = ["behavior"] + [x.label for x in window] + list(extra)
    key = "" if extra else _truth_key(s.ds, s.origin, points, [x.identity for x in window], model, c, s.opc)
    cached = _cached_truth(root / cache, key, names) if key else None
    where = f"cached in {cache} (same policies, windows and world)" if cached is not None else "replayed"
    log(f"ground truth: {len(points.step)} windows x {c.truth_rollouts} rollouts x {len(names)} policies, {where}")
    if c.deployed_dialogs > 0 and deployed:
        log(f"ground truth deployed: {len(deployed)} policies, {2 * c.deployed_dialogs} new dialogs per test session")
    return _Replay(window, deployed, dict(extra), points, key, cached)


def _truths(
    job: TruthJob, replay: _Replay, behaviour: float, root: Path, cache: str, window_gains: dict[str, np.ndarray]
) -> tuple[dict[str, dict[str, TruthResult]], np.ndarray]:
    """Each replayed policy's truths by label (``truth``, ``deployed``, ``deployed_acting``), and the window values;
    each policy's gain over the behaviour per window goes into ``window_gains`` (by label).

    The behaviour's value over *every* window is known (the data's mean window return), and each policy's
    rollouts share the behaviour replay's windows and fresh random numbers: so a policy's truth over every
    window is that value plus its mean paired gain over the replayed windows, whose noise is far below that
    of the replayed values themselves (the windows' and rollouts' own noise is common to all and cancels).
    """
    replayed, deployed = job.result()
    v = replay.cached if replayed is None else replayed
    assert v is not None
    if replayed is not None and replay.key:
        names = ["behavior"] + [x.label for x in replay.window]
        _save_truth(root / cache, v, names, replay.points, replay.key)
    behaviour_replay = v[0].mean(axis=-1)

    def summary(values: np.ndarray) -> TruthResult:
        per = values.mean(axis=-1) if values.ndim > 1 else values
        gain = per - behaviour_replay
        mean = float(gain.mean())
        return TruthResult(float(behaviour + mean), _sem(gain), len(per), "windows", mean, float(per.mean()), _sem(per))

    labels = ["behavior"] + [x.label for x in replay.window] + list(replay.extra)
    out: dict[str, dict[str, TruthResult]] = {label: {"truth": summary(x)} for label, x in zip(labels, v, strict=True)}
    window_gains |= {label: x.mean(axis=-1) - behaviour_replay for label, x in zip(labels, v, strict=True)}
    for key, d in zip(("deployed", "deployed_acting"), deployed, strict=False):
        out.setdefault("behavior", {})[key] = _deployed_truth(d[0], None)
        for x, values in zip(replay.deployed, d[1:], strict=True):  # each paired with the behaviour's dialogs
            out.setdefault(x.label, {})[key] = _deployed_truth(values, d[0])
    return out, v[: 1 + len(replay.window)]


def _sem(x: np.ndarray) -> float:
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def _deployed_truth(values: np.ndarray, behaviour_dialogs: np.ndarray | None) -> TruthResult:
    """A policy deployed over new dialogs (one value per dialog, or per dialog and speaker), paired with the
    behaviour's over the same dialogs where given."""
    per = values.mean(axis=-1) if values.ndim > 1 else values
    if behaviour_dialogs is None:
        return TruthResult(float(per.mean()), _sem(per), len(per), "dialogs")
    paired = per - behaviour_dialogs
    return TruthResult(float(per.mean()), _sem(per), len(per), "dialogs", float(paired.mean()), gain_sem=_sem(paired))


def _truth_quality(v: np.ndarray, truths: Sequence[TruthResult]) -> dict[str, Any]:
    means = v.mean(axis=(1, 2))
    sems = np.array([t.sem for t in truths]) if truths else np.array([np.nan])
    spread = float(means.std(ddof=1)) if len(means) > 1 else float("nan")
    return {
        "windows": int(v.shape[1]),
        "rollouts": int(v.shape[2]),
        "policies": int(v.shape[0]),
        "spread": spread,
        "median_sem": float(np.median(sems)),
        "sem_over_spread": float(np.median(sems) / spread) if len(means) > 1 else float("nan"),
        "split_half_spearman": _split_half(v),
        "spearman_ceiling": spearman_ceiling(_split_half(v)),
    }


def _truthed(p: PolicyResult, truths: Mapping[str, TruthResult]) -> PolicyResult:
    keys = ("truth", "deployed", "deployed_acting")
    return dataclasses.replace(p, **{k: truths.get(k, getattr(p, k)) for k in keys})


def _with_truths(evaluation: Evaluation, truths: Mapping[str, Mapping[str, TruthResult]]) -> Evaluation:
    """``evaluation`` with the truths (by ``run:policy`` label) of the policies replayed."""
    runs = {}
    for run in evaluation.runs.values():
        policies = {name: _truthed(p, truths.get(f"{run.name}:{name}", {})) for name, p in run.policies.items()}
        runs[run.name] = dataclasses.replace(run, policies=policies)
    b = truths.get("behavior", {})
    behavior = dataclasses.replace(evaluation.behavior, truth=b.get("truth"), deployed=b.get("deployed"))
    return dataclasses.replace(evaluation, runs=runs, behavior=behavior)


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
    evaluated ones (``Evaluation.extra_truth``; no estimates: they need not act over the dataset's
    actions). With ``truth`` and ``truth_workers > 1`` the replays run in a spawned process, so a script
    that calls this needs the usual ``if __name__ == "__main__":`` guard (the CLI has it).
    """
    import torch

    c = config or EvaluateConfig()
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, c.threads))
    try:
        with contextlib.ExitStack() as cleanup:  # a truth replaying beside is stopped if the evaluation fails
            return _evaluate(runs, dataset_path, fold, Path(out), c, truth, dict(extra or {}), log, cleanup)
    finally:
        torch.set_num_threads(before)


def _checked_runs(runs: Sequence[str | os.PathLike[str]], ds: Dataset, fold: int, c: EvaluateConfig) -> dict[str, str]:
    """Every run checked before any work or any folder: a distinct name, its own fold and dataset (unless allowed)."""
    names = [Path(run).name for run in runs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ParameterError(f"two runs are named {twice[0]!r}; give each RUN a distinct folder name")
    foreign_of = {str(run): _foreign(run, ds, fold) for run in runs}
    for where, foreign in foreign_of.items():
        if foreign and not c.allow_other_fold:
            raise ParameterError(
                f"{Path(where) / 'model' / 'model.json'}: {foreign}; pass --allow-other-fold to evaluate it"
            )
    return foreign_of


def _evaluate(
    runs: Sequence[str | os.PathLike[str]],
    dataset_path: str | os.PathLike[str],
    fold: int,
    root: Path,
    c: EvaluateConfig,
    truth: bool,
    extra: dict[str, Any],
    log: Callable[[str], None],
    cleanup: contextlib.ExitStack,
) -> Evaluation:
    ds = Dataset(dataset_path)
    foreign_of = _checked_runs(runs, ds, fold, c)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(root / "evaluate.toml", c.to_toml())
    s = _split(ds, fold, c, truth)
    model = _action_model(s, c.action_model)
    # 1. every policy (what the truth replays needs: it starts before the estimators' work)
    results, candidates = [], []
    for run in runs:
        log(f"{Path(run).name}: Q over {len(s.rows):,} test steps")
        run_result, mine = _run_candidates(run, s, model, c, foreign_of[str(run)])
        results.append(run_result)
        candidates += mine
    bout = c.references and model.config.model == "bout"
    references = _references(s, model, ceilings=truth and c.ceilings) if bout else []
    if references:
        results.append(RunResult("reference", "reference", {}))
        candidates += _reference_candidates(references, s, model)
    # 2. the ground truth: cached, or replayed beside the estimators' work
    job = replay = None
    if truth:
        extra |= {ref.name: ref.sim_policy(False) for ref in references if ref.pi is None}
        window = [x for x in candidates if x.replay]
        deployed = [x for x in candidates if x.record.kind == "greedy" or x.record.name.startswith("ceiling-")]
        replay = _plan_truth(s, model, window, deployed, extra, c, root, "truth_windows.npz", log)
        job = _start_truth(s, replay, c, background=c.truth_workers > 1)
        cleanup.callback(job.close)
    # 3. the behaviour, 4. the estimates
    b = _behaviour(s, model, c, root, log)
    estimates = _estimates(candidates, b, s, c, log)
    evaluation = dataclasses.replace(
        _assemble(s, model, c, b, results, candidates, estimates), dataset=str(dataset_path)
    )
    # 5. the truth's summaries, and the pick's replay where it was not among them
    window_gains: dict[str, np.ndarray] = {}
    if job is not None and replay is not None:
        evaluation = _refereed(evaluation, job, replay, s, model, candidates, c, root, log, window_gains)
    evaluation = with_selection(evaluation, window_gains)
    _write(root, evaluation, s, b, candidates)
    return evaluation


def _assemble(
    s: _Split,
    model: ActionModel,
    c: EvaluateConfig,
    b: _Behaviour,
    results: Sequence[RunResult],
    candidates: Sequence[_Candidate],
    estimates: Sequence[Mapping[str, OPEResult]],
) -> Evaluation:
    """The evaluation's records: every run with its policies and their estimates (no truth yet)."""
    policies: dict[str, dict[str, PolicyResult]] = {run.name: {} for run in results}
    for x, e in zip(candidates, estimates, strict=True):
        policies[x.run][x.record.name] = dataclasses.replace(x.record, estimates=e)
    return Evaluation(
        dataset=str(s.ds.path),
        fold=s.fold,
        actions=tuple(model.names),
        data_action_share={name: float(np.mean(s.codes == code)) for code, name in enumerate(model.names)},
        test_steps=int(len(s.rows)),
        headline_estimator=c.headline,
        behavior=b.result,
        runs={run.name: dataclasses.replace(run, policies=policies[run.name]) for run in results},
        action_model=model.to_dict(),
        test_trajectories=len(s.test),
        config={k: v for k, v in c.to_dict().items() if k not in _HOW},
    )


def _refereed(
    evaluation: Evaluation,
    job: TruthJob,
    replay: _Replay,
    s: _Split,
    model: ActionModel,
    candidates: Sequence[_Candidate],
    c: EvaluateConfig,
    root: Path,
    log: Callable[[str], None],
    window_gains: dict[str, np.ndarray],
) -> Evaluation:
    """``evaluation`` with the truths, its truth table and quality; the selection's pick replayed (on the
    same windows, and deployed) where it was not among the replayed policies, so that the truth scores it.
    Each replayed policy's gain per window goes into ``window_gains``."""
    truths, v = _truths(job, replay, evaluation.behavior.value.value, root, "truth_windows.npz", window_gains)
    _referee_picks(truths, window_gains, _with_truths(evaluation, truths), s, model, candidates, c, root, log)
    _deploy_selected(truths, evaluation, s, candidates, replay.points, c, log)  # the pick does not need the truth
    evaluation = _with_truths(evaluation, truths)
    extra = {name: truths[name]["truth"] for name in replay.extra}
    window = [truths[x.label]["truth"] for x in replay.window]
    return dataclasses.replace(
        evaluation,
        truth_quality=_truth_quality(v, window),
        truth_table=truth_table(evaluation, window_gains=window_gains),
        extra_truth=extra or None,
    )


def _referee_picks(
    truths: dict[str, dict[str, TruthResult]],
    window_gains: dict[str, np.ndarray],
    evaluation: Evaluation,
    s: _Split,
    model: ActionModel,
    candidates: Sequence[_Candidate],
    c: EvaluateConfig,
    root: Path,
    log: Callable[[str], None],
) -> None:
    """Add to ``truths`` the replays (on the same windows, and deployed) that the picks lack: the evaluation's
    pick (the best of the runs' own) and each run's own (:func:`run_selections`), so that the truth scores every
    recommendation."""
    labels = {f"{p.run}:{p.policy}" for p in run_selections(evaluation).values()}
    window = [x for x in candidates if x.label in labels and "truth" not in truths.get(x.label, {})]
    deployed = [x for x in candidates if x.label in labels and "deployed_acting" not in truths.get(x.label, {})]
    if not window and not (deployed and c.deployed_dialogs > 0):
        return
    log(f"ground truth: {len(labels)} picks by off-policy evaluation, {len(window)} replayed, {len(deployed)} deployed")
    again = _plan_truth(s, model, window, deployed, {}, c, root, "truth_pick.npz", log)
    job = _start_truth(s, again, c, background=False, beside=True)  # nothing else runs meanwhile: two cores
    found, _ = _truths(job, again, evaluation.behavior.value.value, root, "truth_pick.npz", window_gains)
    for label in {x.label for x in window + deployed}:
        mine = truths.setdefault(label, {})
        mine.update({k: t for k, t in found[label].items() if k not in mine})


def _deploy_selected(
    truths: dict[str, dict[str, TruthResult]],
    evaluation: Evaluation,
    s: _Split,
    candidates: Sequence[_Candidate],
    points: TruthPoints,
    c: EvaluateConfig,
    log: Callable[[str], None],
) -> None:
    """The recommended policy deployed again over ``selected_dialogs`` new dialogs per test session and role,
    acting on its own choice, paired with the behaviour over the same dialogs: its ``deployed_acting`` in
    ``truths``. The recommendation is what a user puts on a robot, so its deployed gain gets the dialogs."""
    pick = select_policy(evaluation)
    if pick is None or c.selected_dialogs <= c.deployed_dialogs or s.origin is None:
        return
    label = f"{pick.run}:{pick.policy}"
    x = next(x for x in candidates if x.label == label)
    log(f"ground truth deployed: the recommended {label}, {2 * c.selected_dialogs} new dialogs per test session")
    job = _truth_job(s, c, None, [[None, x.sim_policy(True)]], points, dialogs=c.selected_dialogs)
    (values,) = job.result()[1]
    truths.setdefault(label, {})["deployed_acting"] = _deployed_truth(values[1], values[0])


def _write(root: Path, evaluation: Evaluation, s: _Split, b: _Behaviour, candidates: Sequence[_Candidate]) -> None:
    from backchannel.evaluate._figures import plot_ope_sweep

    _write_results_csv(root / "results.csv", evaluation)
    events = s.events if s.events is not None else np.full(len(s.rows), np.nan)
    acting = "laugh" if evaluation.kinds == ("laugh",) else "act"  # P(any backchannel): for one kind its own
    columns = {x.label: x.pi[:, 1:].sum(axis=1) for x in candidates}
    behaviour = b.probabilities[:, 1:].sum(axis=1)
    _write_steps(root / "steps.csv.gz", s.test, s.rows, s.codes, s.rewards, events, behaviour, columns, acting)
    plot_ope_sweep(evaluation, root / "ope.png", estimator=evaluation.headline_estimator)
    # last: an evaluation with its results.json is finished (reproduce skips it), every other file written
    write_results(root, evaluation)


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


def truth_table(
    evaluation: Evaluation, truth: str = "truth", window_gains: Mapping[str, np.ndarray] | None = None
) -> dict[str, Any]:
    """Per estimator: bias, RMSE and rank correlation of estimates against the truth over all policies.

    ``truth`` names the true value: ``truth`` (the same windows, replayed) or ``deployed`` (whole
    new dialogs). Also what ranking can be asked of it: the pairs the truth resolves and the share
    ordered right (:func:`resolved_concordance`), over every policy and over the supported ones (what
    the selection ranks); the estimator's median bootstrap standard error over the supported policies
    divided by the spread (standard deviation) of the true values
    (``se_over_spread``: what the estimator's own interval claims) and its RMSE against the truth over
    that spread (``rmse_over_spread``: what it achieves); and ``data_needed``, the factor of more test
    data at which the RMSE would fall to a quarter of the spread (the ratio at which the truth itself is
    asked to rank), if the error shrinks as one over the square root of the data, as a consistent
    estimator's does. With ``window_gains`` (each replayed policy's gain per window, by ``run:policy``;
    the window truth only), the supported pairs are also judged by their paired per-window differences
    (:func:`paired_resolved_concordance`: ``resolved_pairs_paired``, ``resolved_concordance_paired``)."""
    pairs: dict[str, list[tuple[float, float, bool, float, float]]] = {}
    paired: dict[str, list[tuple[float, np.ndarray]]] = {}
    for run, policy in evaluation.policies():
        true = getattr(policy, truth)
        if true is None:
            continue
        gains = None if window_gains is None or truth != "truth" else window_gains.get(f"{run.name}:{policy.name}")
        for estimator, estimate in policy.estimates.items():
            pairs.setdefault(estimator, []).append(
                (estimate.value, true.value, estimate.supported, true.sem, _bootstrap_se(estimate))
            )
            if gains is not None and estimate.supported and np.isfinite(estimate.value):
                paired.setdefault(estimator, []).append((estimate.value, gains))
    table = {}
    for estimator, values in pairs.items():
        est, tru, ok, sem, est_se = (np.array(x) for x in zip(*values, strict=True))
        ok = ok.astype(bool)
        resolved, concordant = resolved_concordance(est, tru, sem)
        resolved_supported, concordant_supported = resolved_concordance(est[ok], tru[ok], sem[ok])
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
            "resolved_pairs_supported": resolved_supported,
            "resolved_concordance_supported": concordant_supported,
            "se_over_spread": se_over_spread,
            "rmse_over_spread": rmse / spread if spread > 0 else float("nan"),
            "data_needed": float(max(1.0, (rmse / spread / 0.25) ** 2)) if spread > 0 else float("nan"),
        }
        if estimator in paired:
            values_and_gains = paired[estimator]
            found = paired_resolved_concordance(
                np.array([v for v, _ in values_and_gains]), np.stack([g for _, g in values_and_gains])
            )
            table[estimator] |= {"resolved_pairs_paired": found[0], "resolved_concordance_paired": found[1]}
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
    return _ordered_right(tru[i] - tru[j], est[i] - est[j], apart)


def _ordered_right(true_gap: np.ndarray, estimated_gap: np.ndarray, apart: np.ndarray) -> tuple[int, float]:
    """The pairs resolved (``apart``) and the share of them whose estimates differ in the truth's direction
    (ties half)."""
    if not apart.any():
        return 0, float("nan")
    sign = np.sign(true_gap[apart]) * np.sign(estimated_gap[apart])
    return int(apart.sum()), float(np.mean(np.where(sign == 0, 0.5, sign > 0)))


def paired_resolved_concordance(estimates: np.ndarray, gains: np.ndarray) -> tuple[int, float]:
    r"""As :func:`resolved_concordance`, for truths replayed on the same windows: ``gains`` (policies, windows)
    each policy's true gain per window. A pair is resolved when the mean of its per-window difference
    :math:`d = g_i - g_j` exceeds twice that mean's standard error, :math:`|\bar d| > 2\,s_d / \sqrt n`.
    The windows' own noise is common to both and cancels, so this resolves pairs that the unpaired test
    cannot."""
    est, g = np.asarray(estimates, np.float64), np.asarray(gains, np.float64)
    i, j = np.triu_indices(len(est), k=1)
    if not len(i) or g.shape[1] < 2:
        return 0, float("nan")
    d = g[i] - g[j]
    mean = d.mean(axis=1)
    apart = np.abs(mean) > 2 * d.std(axis=1, ddof=1) / np.sqrt(g.shape[1])
    return _ordered_right(mean, est[i] - est[j], apart)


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
    acting: str = "laugh",
) -> None:
    """Every test step: trajectory, row, action, reward, counted CEs, pi_b(act) and each policy's pi(act), where
    ``act`` is any backchannel (``acting``: its name in the header, ``laugh`` for the paper's one kind)."""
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

    formats = [(trajectory, "%d"), (step, "%d"), (rows, "%d"), (actions, "%d"), (rewards, "%.7g"), (events, "%g")]
    formats += [(values, "%.7g") for values in (behavior, *columns.values())]
    comma = np.full((1, 1), ord(","), np.uint8)
    newline = np.full((1, 1), ord("\n"), np.uint8)
    # no file name and no time in the gzip header: the same steps give the same bytes (a resumed or
    # repeated evaluation is byte-identical; gzip.open(path) would store the temporary's name and the clock)
    with atomic_binary(path) as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, compresslevel=3, mtime=0) as f:
        header = ["trajectory", "step", "row", "action", "reward", "events", f"behavior_{acting}", *columns]
        f.write((",".join(header) + "\n").encode())
        for lo in range(0, len(rows), 100_000):
            hi = min(len(rows), lo + 100_000)
            pieces: list[np.ndarray] = []
            for part in (field(values[lo:hi], fmt) for values, fmt in formats):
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
