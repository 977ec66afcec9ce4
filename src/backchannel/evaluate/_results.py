"""What an evaluation found, as frozen records: the one schema of ``results.json`` for every action set.

``Evaluation`` holds the runs, each run its policies, each policy its estimates (``OPEResult``) and,
on a simulated corpus, its true values (``TruthResult``); the behaviour policy's value beside them.
``to_dict`` writes ``results.json``; ``from_dict`` reads it back (``to_dict(from_dict(d)) == d``), and
also reads the two older files: a laugh ``results.json`` without ``actions`` and the several-kinds
``kinds_results.json``. Every consumer (the CLI's table, the figures, the report) reads these records,
never string keys.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from backchannel.evaluate._ope import OPEResult

__all__ = [
    "BehaviorResult",
    "Evaluation",
    "PolicyResult",
    "RunResult",
    "Selection",
    "TruthResult",
    "estimate_from_dict",
]

_NAN_WHEN_NONE = {f.name for f in fields(OPEResult) if f.type in (float, "float")}


def estimate_from_dict(data: Mapping[str, Any]) -> OPEResult:
    """An estimate read back from JSON (``None`` where ``OPEResult.to_dict`` wrote nan)."""
    known = {f.name for f in fields(OPEResult)}
    values: dict[str, Any] = {k: (math.nan if v is None and k in _NAN_WHEN_NONE else v) for k, v in data.items()}
    return OPEResult(**{k: v for k, v in values.items() if k in known})


def _percent(x: float) -> str:
    return "" if math.isnan(x) else f"{100 * x:.1f} %"


def _value(truth: TruthResult | None) -> str:
    return "" if truth is None else f"{truth.value:.2f}"


def _interval(e: OPEResult) -> str:
    if math.isnan(e.ci_low) or math.isnan(e.ci_high):
        return f"{e.value:.2f}"
    return f"{e.value:.2f} [{e.ci_low:.2f}, {e.ci_high:.2f}]"


def _number(value: Any) -> float:
    return math.nan if value is None else float(value)


def _present(record: object, keys: tuple[str, ...]) -> dict[str, Any]:
    """The fields ``keys`` of ``record`` that are not None (what ``to_dict`` writes of its optional fields)."""
    return {k: getattr(record, k) for k in keys if getattr(record, k) is not None}


def _truths(record: object, keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: v.to_dict() for k, v in _present(record, keys).items()}


def _read_truths(data: Mapping[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: TruthResult.from_dict(data[k]) if k in data else None for k in keys}


_TRUTH_EXTRAS = ("gain", "sampled_windows_value", "sampled_windows_sem", "gain_sem")
_POLICY_NUMBERS = ("chosen_fraction", "requested_fraction", "onsets_per_ready_step", "onsets_per_minute", "threshold")
_POLICY_TRUTHS = ("truth", "deployed", "deployed_acting")
_BEHAVIOR_FITS = ("source", "calibration", "onset_calibration", "onset_model")
_EVALUATION_EXTRAS = ("test_trajectories", "config", "truth_quality", "truth_table", "headline_vs_truth")


@dataclass(frozen=True)
class TruthResult:
    """A policy's true value in the simulated world: on the evaluation's windows or deployed over new dialogs.

    On windows, ``value`` is the behaviour's value over every window plus the policy's mean paired gain
    over the replayed ones (``gain``; ``sampled_windows_value`` is the plain mean of the replays).
    """

    value: float
    sem: float = math.nan
    count: int | None = None
    """windows or dialogs behind the value"""
    unit: str = "windows"
    """``windows`` (the evaluation's windows, replayed) or ``dialogs`` (deployed over new dialogs)"""
    gain: float | None = None
    """the mean paired gain over the recorded behaviour (windows: ``sem`` is its standard error)"""
    sampled_windows_value: float | None = None
    sampled_windows_sem: float | None = None
    gain_sem: float | None = None
    """dialogs: the standard error of ``gain``, paired with the behaviour deployed over the same dialogs"""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"value": self.value, "sem": self.sem}
        if self.count is not None:
            out[self.unit] = self.count
        return out | _present(self, _TRUTH_EXTRAS)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TruthResult:
        unit = "dialogs" if "dialogs" in data else "windows"
        return cls(
            value=_number(data["value"]),
            sem=_number(data.get("sem")),
            count=data.get(unit),
            unit=unit,
            **{k: data.get(k) for k in _TRUTH_EXTRAS},
        )


@dataclass(frozen=True)
class PolicyResult:
    """One target policy of a run: how often it acts, every estimate of its value, and its truth."""

    name: str
    kind: str
    """``greedy``, ``rate`` (a share of the steps), ``share`` or ``only`` (several kinds), or ``reference``"""
    estimates: Mapping[str, OPEResult]
    fraction: float = math.nan
    """the share of the test steps at which it acts (laughs, or does any backchannel), as it would act"""
    chosen_fraction: float | None = None
    requested_fraction: float | None = None
    onsets_per_ready_step: float | None = None
    onsets_per_minute: float | None = None
    """the bouts it starts a minute on the test split, acting through the gate (with one kind: laughs a minute)"""
    threshold: float | None = None
    realised_share: Mapping[str, float] | None = None
    """several kinds: the share of the steps each kind takes"""
    choice: Mapping[str, Any] | None = None
    """several kinds: how the policy chooses among the kinds"""
    truth: TruthResult | None = None
    deployed: TruthResult | None = None
    deployed_acting: TruthResult | None = None

    def supported(self, estimator: str) -> bool:
        return estimator in self.estimates and self.estimates[estimator].supported

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "fraction": self.fraction}
        out["estimates"] = {k: v.to_dict() for k, v in self.estimates.items()}
        out |= _present(self, _POLICY_NUMBERS)
        out |= {k: dict(v) for k, v in _present(self, ("realised_share", "choice")).items()}
        return out | _truths(self, _POLICY_TRUTHS)

    @classmethod
    def from_dict(cls, name: str, data: Mapping[str, Any]) -> PolicyResult:
        choice = data.get("choice")
        kind = data.get("kind") or (str(choice["kind"]) if choice and "kind" in choice else "reference")
        share = data.get("realised_share")
        fraction = data.get("fraction")
        if fraction is None and share:
            fraction = sum(v for k, v in share.items() if k != "none")
        return cls(
            name=name,
            kind=kind,
            estimates={k: estimate_from_dict(v) for k, v in data["estimates"].items()},
            fraction=_number(fraction),
            realised_share=share,
            choice=choice,
            **{k: data.get(k) for k in _POLICY_NUMBERS},
            **_read_truths(data, _POLICY_TRUTHS),
        )


@dataclass(frozen=True)
class RunResult:
    """One trained run (or ``reference``: the policies beside the learned ones) and its target policies."""

    name: str
    model: str
    """the network (``mlp``, ``fc-lstm``, …) or ``reference``"""
    policies: Mapping[str, PolicyResult]
    path: str | None = None
    other_fold: str | None = None
    """why the run's own fold or dataset differs from the evaluated one (``--allow-other-fold``)"""

    @property
    def is_reference(self) -> bool:
        return self.model == "reference"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "path": self.path,
            "model": self.model,
            "policies": {k: p.to_dict() for k, p in self.policies.items()},
        }
        if self.other_fold is not None:
            out["other_fold"] = self.other_fold
        return out

    @classmethod
    def from_dict(cls, name: str, data: Mapping[str, Any]) -> RunResult:
        return cls(
            name=name,
            model=str(data["model"]),
            policies={k: PolicyResult.from_dict(k, v) for k, v in data["policies"].items()},
            path=data.get("path"),
            other_fold=data.get("other_fold"),
        )


@dataclass(frozen=True)
class BehaviorResult:
    """The recorded behaviour: how its propensity was had, and its value (estimated and true)."""

    value: OPEResult
    source: str | None = None
    """``bout`` (a fitted onset hazard), ``knn`` (the paper's) or ``oracle`` (the simulator's propensity)"""
    calibration: Mapping[str, Any] | None = None
    onset_calibration: Mapping[str, Any] | None = None
    onset_model: Mapping[str, Any] | None = None
    truth: TruthResult | None = None
    deployed: TruthResult | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"value": self.value.to_dict()}
        if self.source is not None:
            out |= {"source": self.source, "calibration": self.calibration}
            out |= {"onset_calibration": self.onset_calibration}
        if self.source is not None or self.onset_model is not None:
            out["onset_model"] = self.onset_model
        return out | _truths(self, ("truth", "deployed"))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BehaviorResult:
        return cls(
            value=estimate_from_dict(data["value"]),
            **{k: data.get(k) for k in _BEHAVIOR_FITS},
            **_read_truths(data, ("truth", "deployed")),
        )


@dataclass(frozen=True)
class Selection:
    """The policy an evaluation recommends, chosen by off-policy evaluation alone (never by the truth).

    ``run`` is the run's folder name and ``policy`` the policy's name (``greedy``, ``rate-0.05``, …);
    ``estimate`` is its headline estimate (``criterion`` says what chose it). Where the simulated world
    refereed the candidates, ``gain`` is the pick's true gain over the recorded behaviour on the same
    windows with its 95 % interval, and ``regret`` the share of the best candidate's true gain that the
    pick leaves (0: it was the best; regret@1, Fu et al. 2021), with its 95 % interval where the truth's
    per-window values were at hand (from the two policies' paired gains on the same windows).
    """

    run: str
    policy: str
    estimator: str
    estimate: OPEResult
    threshold: float = 0.5
    """the live agent's ``--threshold`` (a session's ``policy.threshold``) that acts as this policy does"""
    path: str | None = None
    """the run's folder, as evaluated"""
    criterion: str = "lower end of the headline interval, among supported estimates"
    candidates: int = 0
    """learned policies with a supported estimate"""
    behaviour_estimate: float = math.nan
    gain: float | None = None
    gain_low: float | None = None
    gain_high: float | None = None
    best: str | None = None
    """the candidate of the highest true value (run/policy), where the truth was replayed"""
    best_gain: float | None = None
    regret: float | None = None
    regret_low: float | None = None
    regret_high: float | None = None
    deployed_gain: float | None = None
    """the pick acting on its own choice over whole new dialogs (as the agent acts), paired with the
    recorded behaviour over the same dialogs, with its 95 % interval"""
    deployed_gain_low: float | None = None
    deployed_gain_high: float | None = None
    deployed_dialogs: int | None = None
    onsets_per_minute: float | None = None
    """the bouts it starts a minute on the test split (with one kind: laughs a minute)"""

    def to_dict(self) -> dict[str, Any]:
        keys = ("run", "policy", "estimator", "threshold", "path", "criterion", "candidates")
        out = {k: getattr(self, k) for k in keys}
        out |= {"estimate": self.estimate.to_dict(), "behaviour_estimate": self.behaviour_estimate}
        deployed = ("deployed_gain", "deployed_gain_low", "deployed_gain_high", "deployed_dialogs")
        for key in (
            "gain",
            "gain_low",
            "gain_high",
            "best",
            "best_gain",
            "regret",
            "regret_low",
            "regret_high",
            *deployed,
            "onsets_per_minute",
        ):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Selection:
        values = {k: v for k, v in data.items() if k != "estimate"}
        values["behaviour_estimate"] = _number(values.get("behaviour_estimate"))
        return cls(estimate=estimate_from_dict(data["estimate"]), **values)


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of trained runs on one fold's test split: ``results.json``."""

    dataset: str
    fold: int
    actions: tuple[str, ...]
    """the action set, ``none`` first (``("none", "laugh")`` for the paper's)"""
    data_action_share: Mapping[str, float]
    """the share of the test steps the recorded behaviour spends in each action"""
    test_steps: int
    headline_estimator: str
    behavior: BehaviorResult
    runs: Mapping[str, RunResult]
    action_model: Mapping[str, Any] = field(default_factory=dict)
    """the fitted action model's ``to_dict`` (the target policies act through it)"""
    test_trajectories: int | None = None
    config: Mapping[str, Any] | None = None
    truth_quality: Mapping[str, Any] | None = None
    truth_table: Mapping[str, Any] | None = None
    """per estimator against the truth on the same windows (:func:`backchannel.evaluate.truth_table`)"""
    headline_vs_truth: Mapping[str, Any] | None = None
    extra_truth: Mapping[str, TruthResult] | None = None
    """the truth of further simulator policies replayed beside, without estimates"""
    selected: Selection | None = None
    """the recommended policy (:func:`backchannel.evaluate.select_policy`); None where no estimate is supported"""

    @property
    def data_action_fraction(self) -> float:
        """The share of the test steps with a backchannel of any kind (for laughs: the laugh steps)."""
        return float(sum(v for k, v in self.data_action_share.items() if k != self.actions[0]))

    @property
    def kinds(self) -> tuple[str, ...]:
        """The backchannel kinds, without ``none``."""
        return self.actions[1:]

    def best_rate(self, run: str, estimator: str | None = None) -> PolicyResult | None:
        """The run's rate policy of the highest estimate among the supported ones (all, if none is)."""
        head = estimator or self.headline_estimator
        rates = [p for p in self.runs[run].policies.values() if p.kind == "rate" and head in p.estimates]
        supported = [p for p in rates if p.supported(head)] or rates
        return max(supported, key=lambda p: p.estimates[head].value, default=None)

    def table(self) -> str:
        """The headline table (Markdown): each run's greedy and best supported rate policy by the headline
        estimator, the reference policies, and the batch data. Too little support is marked, not ranked."""
        head = self.headline_estimator
        acts = "laughs" if self.kinds == ("laugh",) else " / ".join(self.kinds)
        lines = [
            f"| run | policy | {acts} | {head} [95 % CI] | support | true value | deployed | deployed, acting |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for run in self.runs.values():
            chosen = list(run.policies.values())
            if not run.is_reference:
                best = self.best_rate(run.name)
                chosen = [p for p in chosen if p.kind == "greedy" or p is best]
            lines += [self._row(run.name, p) for p in chosen]
        b = self.behavior
        lines.append(
            f"| batch data | recorded | {_percent(self.data_action_fraction)} | {b.value.value:.2f} | | "
            f"{_value(b.truth)} | {_value(b.deployed)} | |"
        )
        return "\n".join(lines)

    def _row(self, run: str, p: PolicyResult) -> str:
        e = p.estimates[self.headline_estimator]
        if p.realised_share is not None and len(self.kinds) > 1:
            acts = " / ".join(_percent(p.realised_share.get(k, math.nan)) for k in self.kinds)
        else:
            acts = _percent(p.fraction)
        support = "ok" if e.supported else f"low (ESS {e.ess_last:.0f})"
        return (
            f"| {run} | {p.name} | {acts} | {_interval(e)} | {support} | {_value(p.truth)} | "
            f"{_value(p.deployed)} | {_value(p.deployed_acting)} |"
        )

    def policies(self, *, references: bool = True) -> Iterator[tuple[RunResult, PolicyResult]]:
        """Every (run, policy) pair, in the file's order."""
        for run in self.runs.values():
            if references or not run.is_reference:
                yield from ((run, p) for p in run.policies.values())

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "dataset": self.dataset,
            "fold": self.fold,
            "actions": list(self.actions),
            "data_action_share": dict(self.data_action_share),
            "test_steps": self.test_steps,
            "headline_estimator": self.headline_estimator,
            "action_model": dict(self.action_model),
            "behavior": self.behavior.to_dict(),
            "runs": {k: r.to_dict() for k, r in self.runs.items()},
        }
        if self.actions == ("none", "laugh"):
            out["data_laugh_fraction"] = self.data_action_fraction  # the paper's figure, kept for old readers
        out |= _present(self, _EVALUATION_EXTRAS)
        if self.extra_truth is not None:
            out["extra_truth"] = {k: v.to_dict() for k, v in self.extra_truth.items()}
        out["selected"] = None if self.selected is None else self.selected.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Evaluation:
        actions = tuple(data.get("actions") or ("none", "laugh"))
        share = data.get("data_action_share")
        if share is None:  # a laugh results.json written before the action set was recorded
            laughs = float(data["data_laugh_fraction"])
            share = {"none": 1.0 - laughs, "laugh": laughs}
        extra = data.get("extra_truth")
        return cls(
            dataset=str(data["dataset"]),
            fold=int(data["fold"]),
            actions=actions,
            data_action_share=share,
            test_steps=int(data["test_steps"]),
            headline_estimator=str(data.get("headline_estimator", "step_wis")),
            behavior=BehaviorResult.from_dict(data["behavior"]),
            runs={k: RunResult.from_dict(k, v) for k, v in data["runs"].items()},
            action_model=data.get("action_model") or data.get("kind_model") or {},
            **{k: data.get(k) for k in _EVALUATION_EXTRAS},
            extra_truth=None if extra is None else {k: TruthResult.from_dict(v) for k, v in extra.items()},
            selected=Selection.from_dict(data["selected"]) if data.get("selected") else None,
        )
