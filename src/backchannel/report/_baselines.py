"""Beside the policies of several kinds: the laugh-only ones and the oracles, in the same world.

The laugh-only candidates are each laugh run's greedy policy and its best rate policy by the headline
estimate of their own evaluation (on the dataset of laughs alone, built from the same corpus). Replayed on
the windows of the evaluation of several kinds (``evaluate_runs(extra=...)``), the truth compares them
with the policies of several kinds. Then per fold the selected policy of several kinds, the best laugh-only
one (by that truth) and the oracle are deployed over the same new dialogs, each paired with the recorded
behaviour.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from backchannel.actions import ActionModel
from backchannel.dataset import Dataset
from backchannel.evaluate import Deployment, Evaluation
from backchannel.learn import Choice, NetworkPolicy, load_policy
from backchannel.sim import Estimate, Oracle, SimConfig, deployed_values_many

__all__ = ["LAUGHS", "ORACLE", "baselines", "best_laugh_only", "deploy_picks"]

LAUGHS = "laughs only: "
ORACLE = "oracle: 5 kinds"


def _candidates(laughs: Evaluation, *, deterministic: bool = False) -> dict[str, NetworkPolicy]:
    """Each laugh run's greedy and best rate policy (by its headline estimate), as the simulator runs them."""
    model = ActionModel.from_dict(dict(laughs.action_model))
    found = {}
    for run in laughs.runs.values():
        best = None if run.is_reference else laughs.best_rate(run.name)
        for p in run.policies.values():
            if not run.is_reference and (p.kind == "greedy" or p is best):
                choice = _choice(p.name, p.kind, p.threshold, model)
                net = load_policy(run.path or run.name)
                found[f"{LAUGHS}{run.name} {p.name}"] = NetworkPolicy(
                    net, model, choice=choice, deterministic=deterministic
                )
    return found


def _choice(name: str, kind: str, threshold: float | None, model: ActionModel) -> Choice:
    """The evaluated policy ``name`` of ``kind`` (greedy, rate, only) at its score ``threshold``."""
    only = model.names.index(name.removeprefix("only-")) if kind == "only" else 0
    return Choice(name, "rate" if kind == "rate" else "greedy", 0.5 if threshold is None else threshold, only)


def _action_model(ds: Dataset, fold: int) -> ActionModel:
    """The action model of several kinds of the fold's training split (each kind's lengths and onset rate)."""
    train = ds.split(fold, "train")
    rows = Dataset.rows(train)
    lengths = np.array([t.length for t in train])
    return ActionModel.fit(
        np.asarray(ds.actions[rows]), lengths, ds.agent_speaking(rows), config=ds.kinds, step_s=train[0].step_s
    )


def baselines(laughs: Evaluation, dataset: Path, fold: int) -> dict[str, Any]:
    """The laugh-only candidates and the oracles (of five kinds, of laughs only, timing right with the wrong
    kind) whose truth is replayed beside the policies of several kinds."""
    kinds, laugh = _action_model(Dataset(dataset), fold), ActionModel.from_dict(dict(laughs.action_model))
    onset = 4 * kinds.config.onset_rate
    return {
        **_candidates(laughs),
        ORACLE: Oracle(model=kinds, onset=onset),
        "oracle: laughs only": Oracle(model=laugh, onset=onset),
        "oracle timing, wrong kind": Oracle(model=kinds, onset=onset, wrong=True),
    }


def best_laugh_only(kinds: Evaluation) -> str | None:
    """The laugh-only candidate of the highest true value on the windows of ``kinds``."""
    laughs = {k: t.value for k, t in (kinds.extra_truth or {}).items() if k.startswith(LAUGHS)}
    return max(laughs, key=laughs.__getitem__) if laughs else None


def deploy_picks(
    kinds: Evaluation, laughs: Evaluation, world: SimConfig, *, dialogs: int, seed: int, progress: bool = False
) -> dict[str, Deployment]:
    """The ``selected`` policy of several kinds, the best ``laughs only`` one and the ``oracle``, each acting
    on its own choice over the same ``dialogs`` new dialogs, paired with the recorded behaviour."""
    model = ActionModel.from_dict(dict(kinds.action_model))
    policies: dict[str, tuple[str, Any]] = {}  # role: (name, policy)
    if kinds.selected is not None:
        s = kinds.selected
        picked = kinds.runs[s.run].policies[s.policy]
        choice = _choice(s.policy, picked.kind, picked.threshold, model)
        net = load_policy(s.path or s.run)
        policies["selected"] = (f"{s.run} {s.policy}", NetworkPolicy(net, model, choice=choice, deterministic=True))
    best = best_laugh_only(kinds)
    if best is not None:
        policies["laughs only"] = (best, _candidates(laughs, deterministic=True)[best])
    policies["oracle"] = (ORACLE, Oracle(model=model, onset=4 * model.config.onset_rate))
    ds = Dataset(kinds.dataset)
    values = deployed_values_many(
        [None, *(p for _, p in policies.values())],
        config=world,
        dialogs=dialogs,
        seed=seed,
        reward=ds.reward_config,
        progress=progress,
    )
    found, nan = {}, math.nan
    for (role, (name, _)), v in zip(policies.items(), values[1:], strict=True):
        mine, gain = Estimate.of(v), Estimate.of(v - values[0])
        found[role] = Deployment(
            name, "", nan, dialogs, seed, world.minutes, mine.mean, mine.low, mine.high,
            float(values[0].mean()), gain.mean, gain.low, gain.high, nan, nan,
        )  # fmt: skip
    return found
