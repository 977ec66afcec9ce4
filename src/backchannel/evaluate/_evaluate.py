"""``backchannel evaluate``: trained runs on one fold's test split, estimated and (simulated corpus) checked.

Reads top to bottom: the behaviour policy (k nearest neighbours over the training states, cached in
EVAL) -> per run, the laugh scores of the test steps -> the target policies (greedy, the laugh-rate
sweep) -> every estimator over the windows -> optionally the ground truth of the same policies on
the same windows, and of the greedy policies deployed over whole new dialogs -> ``EVAL/results.json``,
``results.csv``, ``steps.csv.gz`` (every step's pi, pi_b, action, reward and trajectory, so anyone
can recompute each estimate) and the figures.
"""

from __future__ import annotations

import csv
import dataclasses
import gzip
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import publish
from backchannel.dataset import Dataset
from backchannel.errors import CheckpointError, ParameterError
from backchannel.evaluate._behavior import BehaviorConfig, calibration, fit_behavior, plot_calibration
from backchannel.evaluate._fqe import FQEConfig, fit_fqe
from backchannel.evaluate._ope import ESTIMATORS, OPEConfig, OPEData
from backchannel.evaluate._targets import DEFAULT_FRACTIONS, TargetPolicy, laugh_scores, q_values, target_policies
from backchannel.learn import load_policy

__all__ = ["EvaluateConfig", "evaluate_runs", "spearman"]


@dataclass(frozen=True)
class EvaluateConfig:
    """What ``evaluate`` computes; the defaults are the paper's evaluation plus the further estimators."""

    ope: OPEConfig = field(default_factory=OPEConfig)
    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)
    fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    """the laugh-rate sweep"""
    confidence: float = 0.95
    """probability of the chosen action (the paper's 0.95)"""
    estimators: tuple[str, ...] = ("step_wis", "trajectory_wis", "per_decision_is", "weighted_dr")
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


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    publish(tmp)
    os.replace(tmp, path)


def _behavior(
    ds: Dataset, fold: int, config: BehaviorConfig, out: Path, log: Callable[[str], None]
) -> tuple[np.ndarray, dict[str, Any]]:
    """pi_b(laugh | s) at the test rows (cached in EVAL keyed by dataset, fold and config) and its calibration."""
    key = hashlib.sha1(
        json.dumps(
            [str(ds.path.resolve()), ds.manifest.get("identity", len(ds)), fold, dataclasses.asdict(config)]
        ).encode()
    ).hexdigest()[:16]
    cache = out / f"behavior-fold{fold}-{key}.npz"
    test = ds.split(fold, "test")
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in test])
    if cache.exists():
        with np.load(cache) as data:
            p = data["laugh"]
        log(f"behavior policy: cached {cache.name}")
    else:
        train = ds.split(fold, "train")
        train_rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train])
        mean, std = ds.normalization(fold)
        log(f"behavior policy: {config.k} nearest neighbours over {len(train_rows):,} training states")
        # rows= reads the memory map in chunks instead of copying the training split first
        actions = np.asarray(ds.actions[train_rows])
        model = fit_behavior(ds.states, actions, mean=mean, std=std, config=config, rows=train_rows)
        p = np.asarray(model.laugh_probability(ds.states, rows=rows), np.float64)
        fd, tmp = tempfile.mkstemp(prefix=".behavior.", suffix=".npz", dir=out)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, laugh=p)
        publish(tmp)
        os.replace(tmp, cache)
    cal = calibration(p, np.asarray(ds.actions[rows]))
    plot_calibration(cal, out / "calibration.png")
    return p, cal.to_dict()


def evaluate_runs(
    runs: Sequence[str | os.PathLike[str]],
    dataset_path: str | os.PathLike[str],
    fold: int,
    out: str | os.PathLike[str],
    config: EvaluateConfig | None = None,
    *,
    truth: bool = False,
    log: Callable[[str], None] = lambda message: None,
) -> dict[str, Any]:
    """Evaluate ``runs`` on fold ``fold``'s test split of the dataset; write EVAL; return results.json's content."""
    c = config or EvaluateConfig()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    ds = Dataset(dataset_path)
    test = ds.split(fold, "test")
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in test])
    lengths = np.array([t.length for t in test])
    actions = np.asarray(ds.actions[rows], np.int64)
    rewards = np.asarray(ds.rewards[rows], np.float64)
    behavior_laugh, cal = _behavior(ds, fold, c.behavior, root, log)
    base = OPEData(rewards, actions, behavior_laugh, behavior_laugh, lengths)

    origin = points = None
    if truth:
        from backchannel.evaluate._truth import simulated_origin, true_window_values, truth_points

        origin = simulated_origin(ds)
        points = truth_points(
            test, origin, per_trajectory=c.truth_per_trajectory, horizon=c.ope.horizon, seed=c.ope.seed
        )
        log(f"ground truth: {len(points.step)} windows x {c.truth_rollouts} rollouts per policy")

    behavior = ESTIMATORS["behavior_value"](base, c.ope).to_dict()
    results: dict[str, Any] = {
        "dataset": str(dataset_path),
        "fold": fold,
        "test_steps": int(len(rows)),
        "test_trajectories": len(test),
        "data_laugh_fraction": float(actions.mean()),
        "config": c.to_dict(),
        "behavior": {"calibration": cal, "value": behavior},
        "runs": {},
    }
    wanted: list[tuple[str, str, tuple[Any, TargetPolicy]]] = []  # (run, policy name, (net, policy))
    columns: dict[str, np.ndarray] = {}
    for run in runs:
        name = Path(run).name
        if name in results["runs"]:
            raise ParameterError(f"two runs are named {name!r}; give each RUN a distinct folder name")
        log(f"{name}: scoring {len(rows):,} test steps")
        net = load_policy(run)
        scores = laugh_scores(q_values(net, ds, test))
        entry: dict[str, Any] = {"path": str(run), "model": net.config.kind, "policies": {}}
        for policy in target_policies(scores, fractions=c.fractions, confidence=c.confidence):
            pi = policy.laugh_probability(scores)
            data = dataclasses.replace(base, target_laugh=pi)
            estimates: dict[str, Any] = {}
            want_dr = c.dr_policies == "all" or policy.kind == "greedy"
            for estimator in c.estimators:
                if estimator in ("weighted_dr", "per_decision_dr"):
                    if not want_dr:
                        continue
                    if data.q_hat is None:
                        log(f"{name} {policy.name}: fitted-Q evaluation")
                        data = dataclasses.replace(data, q_hat=fit_fqe(ds, test, pi, c.fqe))
                estimates[estimator] = ESTIMATORS[estimator](data, c.ope).to_dict()
            record: dict[str, Any] = {
                "kind": policy.kind,
                "fraction": float(np.mean(policy.chooses_laugh(scores))),
                "threshold": policy.threshold,
                "estimates": estimates,
            }
            if truth and (policy.kind == "greedy" or policy.fraction in c.truth_fractions):
                wanted.append((name, policy.name, (net, policy)))
            entry["policies"][policy.name] = record
            columns[f"{name}:{policy.name}"] = pi
        results["runs"][name] = entry
    if truth:
        assert origin is not None and points is not None
        log(f"ground truth: {len(wanted)} policies and the batch data, replayed together")
        v = true_window_values(
            [None] + [w[2] for w in wanted],
            test,
            points,
            origin,
            rollouts=c.truth_rollouts,
            horizon=c.ope.horizon,
            gamma=c.ope.gamma,
            progress=c.progress,
        )

        def summary(values: np.ndarray, unit: str = "windows") -> dict[str, float]:
            sem = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else float("nan")
            return {"value": float(values.mean()), "sem": sem, unit: len(values)}

        results["behavior"]["truth"] = summary(v[0])
        for (run_name, policy_name, _), values in zip(wanted, v[1:], strict=True):
            results["runs"][run_name]["policies"][policy_name]["truth"] = summary(values)
        results["truth_table"] = truth_table(results)
        if c.deployed_dialogs > 0:
            from backchannel.evaluate._truth import true_deployed_values

            greedy = [w for w in wanted if w[1] == "greedy"]
            log(
                f"ground truth deployed: {len(greedy)} greedy policies and the batch data over "
                f"{2 * c.deployed_dialogs} new dialogs per test session"
            )
            for key, deterministic in (("deployed", False), ("deployed_acting", True)):
                # every policy meets the same dialogs both times; the behaviour (None) is the same too
                d = true_deployed_values(
                    [None] + [w[2] for w in greedy],
                    test,
                    origin,
                    dialogs=c.deployed_dialogs,
                    horizon=c.ope.horizon,
                    gamma=c.ope.gamma,
                    deterministic=deterministic,
                    progress=c.progress,
                )
                if not deterministic:
                    results["behavior"]["deployed"] = summary(d[0], "dialogs")
                for (run_name, policy_name, _), values in zip(greedy, d[1:], strict=True):
                    results["runs"][run_name]["policies"][policy_name][key] = summary(values, "dialogs")
            results["deployed_table"] = truth_table(results, "deployed")
    _atomic_write(root / "results.json", json.dumps(results, indent=1, sort_keys=True, default=float) + "\n")
    _write_results_csv(root / "results.csv", results)
    _write_steps(root / "steps.csv.gz", test, rows, actions, rewards, behavior_laugh, columns)
    from backchannel.evaluate._figures import plot_ope_sweep

    plot_ope_sweep(results, root / "ope.png")
    return results


def truth_table(results: dict[str, Any], truth: str = "truth") -> dict[str, Any]:
    """Per estimator: bias, RMSE and rank correlation of estimates against the truth over all policies.

    ``truth`` names the true value: ``truth`` (the same windows, replayed) or ``deployed`` (whole
    new dialogs)."""
    pairs: dict[str, list[tuple[float, float]]] = {}
    for entry in results["runs"].values():
        for record in entry["policies"].values():
            if truth not in record:
                continue
            for estimator, estimate in record["estimates"].items():
                pairs.setdefault(estimator, []).append((estimate["value"], record[truth]["value"]))
    table = {}
    for estimator, values in pairs.items():
        est, tru = np.array(values).T
        finite = np.isfinite(est)
        err = est[finite] - tru[finite]
        with np.errstate(over="ignore"):  # importance sampling without normalisation can be astronomically off
            rmse = float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")
        table[estimator] = {
            "policies": int(len(est)),
            "bias": float(err.mean()) if len(err) else float("nan"),
            "rmse": rmse,
            "spearman": spearman(est[finite], tru[finite]),
        }
    return table


def _write_results_csv(path: Path, results: dict[str, Any]) -> None:
    header = ["run", "policy", "kind", "laugh_fraction", "estimator", "value", "ci_low", "ci_high", "ess_min"]
    header += ["truth", "truth_sem", "deployed", "deployed_sem", "deployed_acting", "deployed_acting_sem"]
    lines = []
    for run, entry in results["runs"].items():
        for name, record in entry["policies"].items():
            t, d, g = record.get("truth", {}), record.get("deployed", {}), record.get("deployed_acting", {})
            for estimator, e in record["estimates"].items():
                lines.append(
                    [run, name, record["kind"], record["fraction"], estimator, e["value"], e["ci_low"], e["ci_high"]]
                    + [e["ess_min"], t.get("value", ""), t.get("sem", ""), d.get("value", ""), d.get("sem", "")]
                    + [g.get("value", ""), g.get("sem", "")]
                )
    b = results["behavior"]
    t, d = b.get("truth", {}), b.get("deployed", {})
    lines.append(
        ["batch data", "behavior", "data", results["data_laugh_fraction"], "behavior_value", b["value"]["value"]]
        + [b["value"]["ci_low"], b["value"]["ci_high"], ""]
        + [t.get("value", ""), t.get("sem", ""), d.get("value", ""), d.get("sem", ""), "", ""]
    )
    fd, tmp = tempfile.mkstemp(prefix=".results.", suffix=".csv", dir=path.parent)
    with os.fdopen(fd, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(lines)
    publish(tmp)
    os.replace(tmp, path)


def _write_steps(
    path: Path,
    test: Sequence[Any],
    rows: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    behavior: np.ndarray,
    columns: dict[str, np.ndarray],
) -> None:
    """Every test step: trajectory, row, action, reward, pi_b(laugh) and each policy's pi(laugh)."""
    trajectory = np.concatenate([np.full(t.length, t.index) for t in test])
    step = np.concatenate([np.arange(t.length) for t in test])

    def field(values: np.ndarray, fmt: str) -> np.ndarray:
        """(n, width) bytes of the formatted values, padded with trailing spaces (int() and float() ignore them)."""
        distinct, found = np.unique(values, return_inverse=True)
        inverse: np.ndarray | None = found
        if len(distinct) <= 64:  # the target policies take two values: format each distinct one once
            strings = np.array([fmt % v for v in distinct])
        else:
            strings, inverse = np.char.mod(fmt, values), None
        width = max(1, int(np.char.str_len(strings).max()))
        raw = strings.astype(f"S{width}").view(np.uint8).reshape(len(strings), width).copy()
        raw[raw == 0] = ord(" ")
        return raw if inverse is None else raw[inverse]

    fd, tmp = tempfile.mkstemp(prefix=".steps.", suffix=".csv.gz", dir=path.parent)
    os.close(fd)
    comma = np.full((1, 1), ord(","), np.uint8)
    newline = np.full((1, 1), ord("\n"), np.uint8)
    with gzip.open(tmp, "wb", compresslevel=3) as f:
        f.write(
            (",".join(["trajectory", "step", "row", "action", "reward", "behavior_laugh", *columns]) + "\n").encode()
        )
        for lo in range(0, len(rows), 100_000):
            hi = min(len(rows), lo + 100_000)
            parts = [
                field(trajectory[lo:hi], "%d"),
                field(step[lo:hi], "%d"),
                field(rows[lo:hi], "%d"),
                field(actions[lo:hi], "%d"),
                field(rewards[lo:hi], "%.7g"),
                field(behavior[lo:hi], "%.7g"),
                *(field(v[lo:hi], "%.4g") for v in columns.values()),
            ]
            pieces: list[np.ndarray] = []
            for part in parts:
                pieces += [part, np.repeat(comma, hi - lo, axis=0)]
            pieces[-1] = np.repeat(newline, hi - lo, axis=0)
            f.write(np.concatenate(pieces, axis=1).tobytes())
    publish(tmp)
    os.replace(tmp, path)


def load_results(path: str | os.PathLike[str]) -> dict[str, Any]:
    """An EVAL folder's results.json."""
    file = Path(path) / "results.json"
    if not file.is_file():
        raise CheckpointError(f"{file}: not found; not an evaluation folder")
    data: dict[str, Any] = json.loads(file.read_text())
    return data
