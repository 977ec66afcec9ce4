"""A trained policy deployed in the simulated world over new dialogs of new persons, paired with the
recorded behaviour: what it would be worth on a robot, before it goes on one (``simulate deploy``).

The policy acts on its own choice (no exploration), through the action model of its model folder,
hearing the user's microphone; the recorded behaviour (the world's own agent) meets the very same
dialogs in the same call, so the gain is paired and its interval narrow. The world is the one the
run's dataset was simulated from (its config), with the persons of another seed: persons no
experiment met. Counted beside the value: the policy's laughs (onsets) per minute and the share of
them that fell inside one of the user's opportunities. With ``ceilings`` the privileged ceilings of the
run's fold (:mod:`backchannel.evaluate._ceiling`) meet the same dialogs too: how far a policy could get.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backchannel.actions import ActionModel
from backchannel.config import FeatureConfig
from backchannel.dataset import Dataset
from backchannel.errors import BackchannelError, CheckpointError, ParameterError
from backchannel.evaluate._ceiling import Ceiling, fit_ceilings
from backchannel.evaluate._results import Evaluation
from backchannel.evaluate._truth import dataset_features, simulated_origin
from backchannel.learn import Choice, NetworkPolicy, QNetwork, load_policy
from backchannel.sim import CallablePolicy, Estimate, SimConfig, deployed_values_many

__all__ = ["CeilingGain", "Deployment", "deploy"]


@dataclass(frozen=True)
class Deployment:
    """What a policy was worth deployed, against the recorded behaviour on the same dialogs."""

    run: str
    policy: str
    threshold: float
    """the score threshold it acted at (the agent's ``--threshold``)"""
    dialogs: int
    seed: int
    minutes: float
    """minutes per dialog"""
    value: float
    value_low: float
    value_high: float
    behaviour_value: float
    gain: float
    gain_low: float
    gain_high: float
    laughs_per_minute: float
    onsets_in_opportunity: float
    """the share of its onsets that fell inside an opportunity of the user (nan without onsets)"""
    ceilings: dict[str, CeilingGain] = dataclasses.field(default_factory=dict)
    """the fold's ceilings over the same dialogs, by name (empty unless asked for)"""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def text(self) -> str:
        share = "no onsets" if math.isnan(self.onsets_in_opportunity) else f"{self.onsets_in_opportunity:.0%}"
        return "\n".join(
            [
                f"{self.run} / {self.policy} (threshold {self.threshold:.6g}) deployed over {self.dialogs} new "
                f"dialogs of {self.minutes:g} min (seed {self.seed}), paired with the recorded behaviour:",
                f"  value      {self.value:.2f} [{self.value_low:.2f}, {self.value_high:.2f}]",
                f"  behaviour  {self.behaviour_value:.2f}",
                f"  gain       {self.gain:+.2f} [{self.gain_low:+.2f}, {self.gain_high:+.2f}] (95 % interval)",
                f"  laughs     {self.laughs_per_minute:.2f} a minute, {share} of them inside an opportunity",
                *(
                    f"  {name:<15}{c.value:.2f}, gain {c.gain:+.2f} [{c.gain_low:+.2f}, {c.gain_high:+.2f}] "
                    f"(held-out AUC {c.auc:.3f})"
                    for name, c in self.ceilings.items()
                ),
            ]
        )


@dataclass(frozen=True)
class CeilingGain:
    """A ceiling deployed over the same dialogs: its value and its paired gain over the behaviour."""

    value: float
    gain: float
    gain_low: float
    gain_high: float
    auc: float
    """its held-out AUC of the hidden opportunity labels (the fold's test rows)"""


class _Counted:
    """A policy that counts the agent's onsets, and those inside one of the user's opportunities."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy if hasattr(policy, "world_codes") else CallablePolicy(policy)  # a laugh policy: P(laugh)
        self.needs_observation = self.policy.needs_observation
        self.world_codes = self.policy.world_codes

    def reset(self, n: int) -> None:
        self.policy.reset(n)
        self.was_acting = np.zeros(n, bool)
        self.onsets = np.zeros(n, np.int64)
        self.hits = np.zeros(n, np.int64)

    def __call__(self, view: Any) -> np.ndarray:
        acting = np.asarray(view.agent_doing, np.int64) > 0
        started = acting & ~self.was_acting
        self.was_acting = acting
        self.onsets += started
        self.hits += started & view.hidden.opportunity[np.arange(len(acting)), view.user]
        return np.asarray(self.policy(view))


def _threshold(run: Path, policy: str, threshold: float | None, evaluation: Evaluation | None) -> float:
    """The score threshold of ``policy``: given, 0.5 for greedy, or a rate policy's from its evaluation."""
    if threshold is not None:
        if not 0 < threshold < 1:
            raise ParameterError(f"--threshold {threshold}: expected a score in (0, 1)")
        return threshold
    if policy == "greedy":
        return 0.5
    if evaluation is None:
        raise ParameterError(
            f"--policy {policy}: its threshold is set by an evaluation; give --eval EVAL or --threshold"
        )
    found = evaluation.runs.get(run.name)
    p = None if found is None else found.policies.get(policy)
    if p is None or p.threshold is None or not math.isfinite(p.threshold):
        known = ", ".join(found.policies) if found else ", ".join(evaluation.runs)
        raise ParameterError(f"--policy {policy}: not a policy of {run.name} in that evaluation (it has {known})")
    if p.choice is not None:  # several kinds: the evaluation's threshold is on the advantage
        return 1.0 / (1.0 + math.exp(-float(p.choice["threshold"])))
    return float(p.threshold)


def _sim_policy(run: Path, net: QNetwork, meta: dict[str, Any], policy: str, threshold: float) -> Any:
    """The run's network acting on its own choice through its model folder's action model (``meta``: model.json)."""
    spec = meta.get("agent") or {}
    raw = spec.get("kind_model") or spec.get("action_model")  # one action_model since the one gate; kind_model before
    if raw is None:
        raise CheckpointError(f"{run / 'model' / 'model.json'}: no action model in its agent spec; retrain the run")
    model = ActionModel.from_dict(raw)
    if net.config.actions != model.k + 1:
        raise CheckpointError(f"{run / 'model' / 'model.json'}: {net.config.actions} outputs, {model.k} kinds + none")
    only = model.names.index(policy[len("only-") :]) if policy.removeprefix("only-") in model.names[1:] else 0
    choice = Choice(policy, "greedy" if threshold == 0.5 else "rate", threshold, only)
    return NetworkPolicy(net, model, choice=choice, deterministic=True)


def _world(meta: dict[str, Any]) -> tuple[SimConfig, FeatureConfig | None]:
    """The world the run's dataset was simulated from (else the default world), and the features the run
    was trained on (its ears: the microphone hears with them)."""
    try:
        ds = Dataset(meta["dataset"]) if meta.get("dataset") else None
    except BackchannelError:  # the dataset moved or is gone: the default world, the default ears
        return SimConfig(), None
    if ds is None:
        return SimConfig(), None
    features = dataset_features(ds)
    try:
        return simulated_origin(ds).config, features
    except BackchannelError:
        return SimConfig(), features


def deploy(
    run: str | os.PathLike[str],
    *,
    policy: str = "greedy",
    threshold: float | None = None,
    evaluation: Evaluation | None = None,
    dialogs: int = 40,
    seed: int = 1000,
    minutes: float | None = None,
    ceilings: bool = False,
    progress: bool = False,
) -> Deployment:
    """Deploy ``run``'s ``policy`` (``greedy``, or a rate policy with its ``evaluation`` or ``threshold``);
    with ``ceilings``, the run's fold's ceilings beside it (fitted on its dataset's training dialogs)."""
    root = Path(run)
    if dialogs < 2:
        raise ParameterError(f"--dialogs {dialogs}: expected at least 2 (an interval needs two dialogs)")
    if minutes is not None and not minutes > 0:
        raise ParameterError(f"--minutes {minutes}: expected a positive number of minutes")
    t = _threshold(root, policy, threshold, evaluation)
    net = load_policy(root)  # a missing or broken model folder: its one-line error before model.json is read
    meta: dict[str, Any] = json.loads((root / "model" / "model.json").read_text())
    counted = _Counted(_sim_policy(root, net, meta, policy, t))
    world, features = _world(meta)
    if minutes is not None:
        world = dataclasses.replace(world, minutes=minutes)
    fitted = _ceilings(root, meta, net.config.actions > 2) if ceilings else ()
    values = deployed_values_many(
        [None, counted, *(c.sim_policy() for c in fitted)],
        config=world,
        dialogs=dialogs,
        seed=seed,
        progress=progress,
        features=features,
    )
    mine, gain = Estimate.of(values[1]), Estimate.of(values[1] - values[0])
    beside = {}
    for c, v in zip(fitted, values[2:], strict=True):
        g = Estimate.of(v - values[0])
        beside[c.name] = CeilingGain(float(v.mean()), g.mean, g.low, g.high, c.auc)
    onsets = int(counted.onsets.sum())
    return Deployment(
        root.name,
        policy,
        t,
        dialogs,
        seed,
        world.minutes,
        mine.mean,
        mine.low,
        mine.high,
        float(values[0].mean()),
        gain.mean,
        gain.low,
        gain.high,
        onsets / (dialogs * world.minutes),
        counted.hits.sum() / onsets if onsets else float("nan"),
        beside,
    )


def _ceilings(run: Path, meta: dict[str, Any], kinds: bool) -> tuple[Ceiling, ...]:
    """The ceilings of the run's fold, acting through its action model (``meta``: model.json)."""
    where = run / "model" / "model.json"
    try:
        ds = Dataset(meta["dataset"])
        origin = simulated_origin(ds)
    except (KeyError, BackchannelError) as exc:
        raise ParameterError(f"--ceilings: {where}: the run's simulated dataset is needed ({exc})") from None
    model = ActionModel.from_dict(meta["agent"]["kind_model" if kinds else "action_model"])
    return fit_ceilings(ds, int(meta["fold"]), origin, model)
