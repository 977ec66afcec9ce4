"""Evaluating policies of several backchannel kinds: the K-kind behaviour propensity, target policies,
the same estimators, and (simulated corpus) the truth of the same policies on the same windows.

The laugh pipeline (:mod:`backchannel.evaluate._evaluate`) is untouched; this is its K-action twin for a
dataset built with ``[kinds] actions = [...]``. It reads top to bottom:

1. the action model of the training split (:class:`backchannel.actions.ActionModel`: each kind's lengths and
   onset rate) and the gate's state at every logged test row;
2. the behaviour's onset propensity at ready rows, a softmax over none and the kinds, chosen by held-out
   log-loss between the data's constant rates and a multinomial logistic regression on the states (the
   laugh pipeline's finding: nearest neighbours predict onsets worse than a constant); inside a bout the
   kind's own length hazard, so pi_b(a_t | h_t) of every logged action is known;
3. per run, Q (N, K + 1) at every test row, and the target policies (:func:`kind_policies`): greedy over
   the allowed kinds, the same choice acting at a share of the ready steps, and each kind alone;
4. every estimator on pi(a_t | h_t) / pi_b(a_t | h_t), the doubly robust ones (when asked for) with a
   fitted-Q evaluation of the chosen policies over the K + 1 actions;
5. optionally the ground truth: each policy replayed on the same windows of the simulated world
   (:func:`backchannel.evaluate.true_window_values`), with the never and random-bouts references.

``EVAL/kinds_results.json`` holds everything, with the per-kind rates of every policy.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backchannel._standardize import standardize
from backchannel.actions import ActionModel, ActionsConfig, gate_trace
from backchannel.dataset import Dataset
from backchannel.errors import ParameterError
from backchannel.evaluate._evaluate import (
    _split_half,
    resolved_concordance,
    spearman,
    spearman_ceiling,
    write_results,
)
from backchannel.evaluate._fqe import FQEConfig, fit_fqe_many
from backchannel.evaluate._ope import DOUBLY_ROBUST, ESTIMATORS, OPEConfig, OPEData, estimate_many
from backchannel.evaluate._results import Evaluation
from backchannel.evaluate._selection import with_selection
from backchannel.evaluate._targets import q_values
from backchannel.learn import load_policy
from backchannel.learn._policy import KindChoice, KindNetworkPolicy

__all__ = ["KindEvalConfig", "evaluate_kinds", "fit_kind_model", "fit_kind_onsets", "kind_policies"]


@dataclass(frozen=True)
class KindEvalConfig:
    """What the K-kind evaluation computes."""

    ope: OPEConfig = field(default_factory=OPEConfig)
    estimators: tuple[str, ...] = ("causal_wis", "trajectory_wis", "step_wis", "behavior_value")
    """the estimators; the doubly robust ones (``causal_wdr``, ``weighted_dr``, ``per_decision_dr``) fit
    a Q-function of each policy chosen by ``dr_policies`` (see ``fqe``)"""
    headline: str = "causal_wis"
    shares: tuple[float, ...] = (0.02, 0.05, 0.1, 0.3)
    """rate policies: the greedy candidate kind chosen at this share of the ready steps"""
    per_kind: bool = True
    """add each kind alone (greedy over that kind only): does the choice of kind matter?"""
    action_model: ActionsConfig = field(default_factory=ActionsConfig)
    onset: str = "auto"
    """behaviour onset propensity: constant, logistic, or auto (held-out log-loss)"""
    truth_per_trajectory: int = 8
    truth_rollouts: int = 2
    seed: int = 0
    fqe: FQEConfig = field(default_factory=FQEConfig)
    """the doubly robust estimators' fitted-Q evaluation of the target policies"""
    dr_policies: str = "greedy"
    """which policies get an FQE model for the doubly robust estimators: greedy | all"""

    def __post_init__(self) -> None:
        if self.onset not in ("auto", "constant", "logistic"):
            raise ParameterError(f"KindEvalConfig.onset={self.onset!r} must be auto|constant|logistic")
        unknown = [e for e in (*self.estimators, self.headline) if e not in ESTIMATORS]
        if unknown:
            raise ParameterError(f"KindEvalConfig: unknown estimator(s) {unknown}; known: {', '.join(ESTIMATORS)}")
        if any(not 0 < s <= 1 for s in self.shares):
            raise ParameterError(f"KindEvalConfig.shares={self.shares!r} must lie in (0, 1]")
        if self.dr_policies not in ("greedy", "all"):
            raise ParameterError(f"KindEvalConfig.dr_policies={self.dr_policies!r} must be greedy|all")


def _rows(trajectories: Sequence[Any]) -> np.ndarray:
    return np.concatenate([np.arange(t.offset, t.offset + t.length) for t in trajectories])


def _features(ds: Dataset, rows: np.ndarray, speaking: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    x = standardize(ds.states, mean, std, rows=rows)
    return np.concatenate([x, speaking[:, None].astype(np.float32)], axis=1)


def fit_kind_model(ds: Dataset, fold: int, config: ActionsConfig | None = None) -> ActionModel:
    """The action model of fold ``fold``'s training split (the test split when there is none, as for
    laughs): each kind's lengths and onset rate."""
    train = ds.split(fold, "train") or ds.split(fold, "test")
    rows = _rows(train)
    return ActionModel.fit(
        np.asarray(ds.actions[rows]),
        np.array([t.length for t in train]),
        ds.agent_speaking(rows),
        config=(config or ActionsConfig()).with_kinds(ds.kinds),
        step_s=train[0].step_s,
    )


def _fit_softmax(x: np.ndarray, y: np.ndarray, k: int, weight: np.ndarray, *, l2: float = 1e-3) -> Any:
    """Multinomial logistic regression (K + 1 classes) by L-BFGS; returns a predict(x) -> (N, K + 1)."""
    torch.manual_seed(0)
    xt = torch.from_numpy(np.ascontiguousarray(x, np.float32))
    yt = torch.from_numpy(np.asarray(y, np.int64))
    wt = torch.from_numpy(np.asarray(weight, np.float32))
    layer = torch.nn.Linear(x.shape[1], k + 1)
    with torch.no_grad():
        prior = np.bincount(y, weights=weight, minlength=k + 1) + 0.5
        layer.bias.copy_(torch.from_numpy(np.log(prior / prior.sum()).astype(np.float32)))
        layer.weight.zero_()
    opt = torch.optim.LBFGS(layer.parameters(), max_iter=200, line_search_fn="strong_wolfe")

    def closure() -> Any:
        opt.zero_grad()
        loss = (torch.nn.functional.cross_entropy(layer(xt), yt, reduction="none") * wt).sum() / wt.sum()
        loss = loss + l2 * (layer.weight**2).sum()
        loss.backward()  # type: ignore[no-untyped-call]
        return loss

    opt.step(closure)  # type: ignore[no-untyped-call]

    @torch.no_grad()
    def predict(features: np.ndarray) -> np.ndarray:
        z = layer(torch.from_numpy(np.ascontiguousarray(features, np.float32)))
        return np.asarray(torch.softmax(z.double(), dim=1).numpy())

    return predict


def _log_loss(p: np.ndarray, y: np.ndarray) -> float:
    return float(-np.mean(np.log(np.clip(p[np.arange(len(y)), y], 1e-12, 1.0))))


def fit_kind_onsets(
    ds: Dataset, fold: int, model: ActionModel, *, method: str = "auto", sample: int = 200_000, seed: int = 0
) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], dict[str, Any]]:
    """The behaviour's onset propensity at free rows: predict(rows, speaking) -> (N, K) P(start kind k).

    Fitted on the training split's free rows (no bout under way, the shortest gap passed), every onset
    kept and the other rows sampled and weighted back; ``auto`` chooses between the data's constant rates
    and the logistic regression by log-loss on the last fifth of the training trajectories.
    """
    train = ds.split(fold, "train")
    mean, std = ds.normalization(fold)
    k = model.k
    rng = np.random.default_rng(seed)

    def free_rows(trajectories: Sequence[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = _rows(trajectories)
        codes = np.asarray(ds.actions[rows], np.int64)
        current, _, silent = gate_trace(codes, np.array([t.length for t in trajectories]))
        speaking = ds.agent_speaking(rows)
        ready = model.ready(current, silent, speaking).any(axis=1)
        keep = np.flatnonzero(ready)
        return rows[keep], codes[keep], speaking[keep]

    cut = max(1, int(round(0.8 * len(train))))
    fit_part, held = (train[:cut], train[cut:]) if len(train) > 1 else (train, train)
    rows, y, talk = free_rows(fit_part)
    onset = np.flatnonzero(y > 0)
    quiet = np.flatnonzero(y == 0)
    take = rng.choice(quiet, size=min(len(quiet), sample), replace=False) if len(quiet) else quiet
    pick = np.sort(np.concatenate([onset, take]))
    weight = np.where(y[pick] > 0, 1.0, len(quiet) / max(len(take), 1))
    h_rows, h_y, h_talk = free_rows(held)
    constant = np.bincount(y, minlength=k + 1).astype(np.float64) + 0.5
    constant /= constant.sum()
    report: dict[str, Any] = {"free_rows": int(len(y)), "onsets": int(len(onset)), "heldout_rows": int(len(h_y))}
    report["constant_log_loss"] = _log_loss(np.broadcast_to(constant, (len(h_y), k + 1)), h_y)
    chosen = "constant"
    predict = None
    if method in ("auto", "logistic") and len(onset) >= 5:
        predict = _fit_softmax(_features(ds, rows[pick], talk[pick], mean, std), y[pick], k, weight)
        report["logistic_log_loss"] = _log_loss(predict(_features(ds, h_rows, h_talk, mean, std)), h_y)
        if method == "logistic" or report["logistic_log_loss"] < report["constant_log_loss"]:
            chosen = "logistic"
    report["chosen"] = chosen

    def onsets(rows: np.ndarray, speaking: np.ndarray) -> np.ndarray:
        if chosen == "constant" or predict is None:
            return np.broadcast_to(constant[1:], (len(rows), k)).copy()
        out = np.empty((len(rows), k))
        for lo in range(0, len(rows), 65_536):
            part = slice(lo, lo + 65_536)
            out[part] = predict(_features(ds, rows[part], speaking[part], mean, std))[:, 1:]
        return out

    return onsets, report


def kind_policies(
    q: np.ndarray, allowed: np.ndarray, *, shares: Sequence[float], per_kind: bool, names: Sequence[str]
) -> list[KindChoice]:
    """Greedy, the rate policies (thresholds on these rows' best advantages: a ``share`` of the rows
    where some kind is allowed choose to act) and, with ``per_kind``, each kind alone (greedy)."""
    policies = [KindChoice("greedy")]
    _, adv = KindChoice("any").advantage(q, allowed)
    pool = np.sort(adv[np.isfinite(adv)])[::-1]
    for s in shares:
        if len(pool) == 0:
            break
        threshold = float(pool[max(0, min(len(pool) - 1, int(round(s * len(pool))) - 1))])
        policies.append(KindChoice(f"rate-{s:g}", "rate", threshold))
    if per_kind:
        for code, name in enumerate(names[1:], start=1):
            policies.append(KindChoice(f"only-{name}", only=code))
    return policies


@dataclass(frozen=True)
class _Chooser:
    """A policy's choice at logged rows given the allowed kinds: ``(rows, allowed) -> codes``."""

    policy: KindChoice
    q: np.ndarray

    def __call__(self, rows: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        return self.policy.choice(self.q[rows], allowed)


def evaluate_kinds(
    runs: Sequence[str | os.PathLike[str]],
    dataset_path: str | os.PathLike[str],
    fold: int,
    out: str | os.PathLike[str],
    config: KindEvalConfig | None = None,
    *,
    truth: bool = False,
    extra: dict[str, Any] | None = None,
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> Evaluation:
    """Evaluate K-kind runs on fold ``fold``'s test split; write ``OUT/results.json``; return what it holds.

    ``extra`` names further simulator policies (laugh-only ones, oracles) whose truth is replayed on the
    same windows beside the evaluated ones (``results["extra_truth"]``; no estimates: they need not be
    policies of the logged state's K actions). ``progress`` shows the truth's replay as bars.
    """
    from backchannel.sim import Never, RandomBouts

    c = config or KindEvalConfig()
    root = Path(out)
    ds = Dataset(dataset_path)
    if not ds.kinds.multi:
        raise ParameterError(f"{ds.path}: a laugh dataset; evaluate it with `backchannel evaluate`")
    test = ds.split(fold, "test")
    rows = _rows(test)
    lengths = np.array([t.length for t in test])
    codes = np.asarray(ds.actions[rows], np.int64)
    speaking = ds.agent_speaking(rows)
    rewards = np.asarray(ds.rewards[rows], np.float64)
    events = ds.connection_events(rows).astype(np.float64)
    step_s = test[0].step_s
    model = fit_kind_model(ds, fold, c.action_model)
    names = ds.action_names
    current, elapsed, silent = gate_trace(codes, lengths)
    allowed = model.ready(current, silent, speaking)
    opc = dataclasses.replace(c.ope, window=ds.reward_config.window_steps(step_s), window_s=ds.reward_config.window_s)
    root.mkdir(parents=True, exist_ok=True)

    log(f"behaviour onsets of {model.k} kinds")
    onset_of, onset_report = fit_kind_onsets(ds, fold, model, method=c.onset, seed=c.seed)
    pb = model.probabilities(onset_of(rows, speaking), current, elapsed, silent, speaking)
    behavior_a = np.clip(pb[np.arange(len(rows)), codes], 1e-9, 1 - 1e-9)
    base = OPEData(rewards, behavior_a, behavior_a, lengths, actions=codes, events=events)
    behavior = ESTIMATORS["behavior_value"](base, opc).to_dict()
    results: dict[str, Any] = {
        "dataset": str(dataset_path),
        "fold": fold,
        "actions": list(names),
        "test_steps": int(len(rows)),
        "data_action_share": {n: float(np.mean(codes == i)) for i, n in enumerate(names)},
        "headline_estimator": c.headline,
        "action_model": model.to_dict(),
        "behavior": {"onset_model": onset_report, "value": behavior},
        "runs": {},
    }

    def estimate(pi: np.ndarray, q_hat: np.ndarray | None) -> dict[str, Any]:
        names = [e for e in c.estimators if q_hat is not None or e not in DOUBLY_ROBUST]
        return {k: v.to_dict() for k, v in estimate_many(base.with_target(pi, q_hat), opc, names).items()}

    wanted: list[tuple[str, str, Any]] = []
    pending: list[tuple[dict[str, Any], np.ndarray, bool]] = []  # (record, pi, with FQE): estimated below
    with_dr = any(e in DOUBLY_ROBUST for e in c.estimators)
    for run in runs:
        name = Path(run).name
        net = load_policy(run)
        if net.config.actions != model.k + 1:
            raise ParameterError(f"{run}: the network has {net.config.actions} actions, the dataset {model.k + 1}")
        log(f"{name}: Q over {len(rows):,} test steps")
        q = q_values(net, ds, test)
        entry: dict[str, Any] = {"path": str(run), "model": net.config.kind, "policies": {}}
        for policy in kind_policies(q, allowed, shares=c.shares, per_kind=c.per_kind, names=names):
            choice = policy.choice(q, allowed)
            pi = model.probabilities(model.target_onset(choice), current, elapsed, silent, speaking)
            share = model.shares_of(model.realised_actions(_Chooser(policy, q), lengths, speaking))
            record: dict[str, Any] = {
                "choice": policy.to_dict(),
                "realised_share": {n: float(v) for n, v in zip(names, share, strict=True)},
            }
            pending.append((record, pi, with_dr and (c.dr_policies == "all" or policy.name == "greedy")))
            entry["policies"][policy.name] = record
            wanted.append((name, policy.name, KindNetworkPolicy(net, model, choice=policy)))
        results["runs"][name] = entry
    refs: dict[str, Any] = {"random-bouts": RandomBouts(model=model, fraction=None), "never": Never(model)}
    entry = {"path": None, "model": "reference", "policies": {}}
    pi_random = model.probabilities(np.broadcast_to(model.h0, (len(rows), model.k)), current, elapsed, silent, speaking)
    never = np.zeros((len(rows), model.k))
    pi_never = model.probabilities(never, current, elapsed, silent, speaking)
    for ref, pi in (("random-bouts", pi_random), ("never", pi_never)):
        entry["policies"][ref] = {}
        pending.append((entry["policies"][ref], pi, False))
        wanted.append(("reference", ref, refs[ref]))
    results["runs"]["reference"] = entry
    fitted = [i for i, (_, _, dr) in enumerate(pending) if dr]
    q_hats: dict[int, np.ndarray] = {}
    if fitted:
        log(f"fitted-Q evaluation of {len(fitted)} policies, stacked")
        q_fitted = fit_fqe_many(ds, test, np.stack([pending[i][1] for i in fitted]), c.fqe)
        q_hats = dict(zip(fitted, q_fitted, strict=True))
    for i, (record, pi, _) in enumerate(pending):
        record["estimates"] = estimate(pi, q_hats.get(i))
    del q_hats

    if truth:
        from backchannel.evaluate._truth import simulated_origin, true_window_values, truth_points

        origin = simulated_origin(ds)
        if not origin.config.multi:
            raise ParameterError(f"{origin.corpus}: simulated without kinds; its truth cannot replay {names[1:]}")
        points = truth_points(test, origin, per_trajectory=c.truth_per_trajectory, horizon=opc.horizon, seed=opc.seed)
        others = list((extra or {}).items())
        count = len(wanted) + len(others) + 1
        log(f"ground truth: {len(points.step)} windows x {c.truth_rollouts} rollouts x {count} policies")
        v_all = true_window_values(
            [None] + [w[2] for w in wanted] + [p for _, p in others],
            test,
            points,
            origin,
            rollouts=c.truth_rollouts,
            horizon=opc.horizon,
            gamma=opc.gamma,
            reward=ds.reward_config,
            progress=progress,
        )
        np.savez_compressed(
            root / "kinds_truth_windows.npz", values=v_all, step=points.step, trajectory=points.trajectory
        )
        v = v_all[: len(wanted) + 1]
        replayed = v[0].mean(axis=-1)
        everywhere = behavior["value"]
        results["extra_truth"] = {}
        for (name, _), values in zip(others, v_all[len(wanted) + 1 :], strict=True):
            gain = values.mean(axis=-1) - replayed
            results["extra_truth"][name] = {
                "value": float(everywhere + gain.mean()),
                "sem": float(gain.std(ddof=1) / np.sqrt(len(gain))),
            }
        truths, estimates, sems, supported = [], [], [], []
        for (run_name, policy_name, _), values in zip(wanted, v[1:], strict=True):
            gain = values.mean(axis=-1) - replayed
            record = results["runs"][run_name]["policies"][policy_name]
            record["truth"] = {
                "value": float(everywhere + gain.mean()),
                "sem": float(gain.std(ddof=1) / np.sqrt(len(gain))),
                "sampled_windows_value": float(values.mean()),
            }
            truths.append(record["truth"]["value"])
            sems.append(record["truth"]["sem"])
            estimates.append(record["estimates"][c.headline]["value"])
            supported.append(bool(record["estimates"][c.headline].get("supported", True)))
        t, e, s = np.array(truths), np.array(estimates), np.array(sems)
        ok = np.array(supported, bool)
        pairs, right = resolved_concordance(e, t, s)
        results["truth_quality"] = {
            "windows": int(v.shape[1]),
            "rollouts": int(v.shape[2]),
            "spread": float(t.std(ddof=1)),
            "median_sem": float(np.median(s)),
            "split_half_spearman": _split_half(v),
            "spearman_ceiling": spearman_ceiling(_split_half(v)),
        }
        results["headline_vs_truth"] = {
            "spearman": spearman(e.tolist(), t.tolist()),
            # flagged estimates are listed, not ranked (as in the laugh pipeline)
            "spearman_supported": spearman(e[ok].tolist(), t[ok].tolist()),
            "supported_policies": int(ok.sum()),
            "bias_percent": float(100 * np.mean(e - t) / np.mean(t)),
            "rmse": float(np.sqrt(np.mean((e - t) ** 2))),
            "resolved_pairs": pairs,
            "resolved_ordered_right": right,
        }
        results["behavior"]["truth"] = {"value": float(everywhere), "sampled_windows_value": float(v[0].mean())}
    evaluation = with_selection(Evaluation.from_dict(results))
    write_results(root, evaluation)
    return evaluation
