"""What is in a dataset: tuples, trajectories, each kind's steps and onsets, rewards, the behaviour's own
value, folds; a plot."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_savefig
from backchannel.dataset._store import Dataset
from backchannel.errors import ParameterError

__all__ = ["behavior_return", "dataset_summary", "format_dataset_summary", "kind_shares", "plot_trajectory"]


def behavior_return(rewards: np.ndarray, *, horizon: int = 200, gamma: float = 0.99) -> np.ndarray:
    """Discounted returns over ``horizon`` steps from every start with a full window (the paper's 21.47)."""
    if len(rewards) < horizon:
        return np.zeros(0)
    kernel = gamma ** np.arange(horizon)
    return np.asarray(np.convolve(np.asarray(rewards, np.float64), kernel[::-1], mode="valid"))


def kind_shares(dataset: Dataset) -> list[dict[str, Any]]:
    """Per kind (code 1..K): its steps and their share of all steps, its onsets and their share of all onsets.

    An onset is a bout's first step: a step of the kind whose previous step, in the same trajectory,
    was not of it (a bout under way at a trajectory's first row counts as one).
    """
    codes = np.asarray(dataset.actions).astype(np.int64)
    starts = np.ones(len(codes), bool)
    starts[1:] = codes[1:] != codes[:-1]
    starts[[t.offset for t in dataset]] = True
    k = dataset.n_actions
    steps = np.bincount(codes, minlength=k)
    onsets = np.bincount(codes[starts & (codes > 0)], minlength=k)
    return [
        {
            "kind": name,
            "steps": int(steps[code]),
            "step_share": float(steps[code] / max(len(codes), 1)),
            "onsets": int(onsets[code]),
            "onset_share": float(onsets[code] / max(int(onsets.sum()), 1)),
        }
        for code, name in enumerate(dataset.action_names)
        if code > 0
    ]


def dataset_summary(dataset: Dataset, *, horizon: int = 200, gamma: float = 0.99) -> dict[str, Any]:
    """The ``dataset info`` figures as a JSON-ready dict."""
    returns = np.concatenate(
        [behavior_return(np.asarray(dataset.rewards[t.rows]), horizon=horizon, gamma=gamma) for t in dataset]
    )
    rewards = np.asarray(dataset.rewards, np.float64)  # float32 squares of a large reward overflow
    folds = []
    for k, fold in enumerate(dataset.folds):
        train = sum(dataset.trajectories[i].length for i in fold["train"])
        test = sum(dataset.trajectories[i].length for i in fold["test"])
        folds.append(
            {
                "fold": k,
                "held_out": fold["held_out"],
                "train_tuples": train,
                "test_tuples": test,
                "train_trajectories": len(fold["train"]),
                "test_trajectories": len(fold["test"]),
            }
        )
    m = dataset.manifest
    problems = [{"where": p.where, "message": p.message, "severity": p.severity} for p in m.problems]
    return {
        "path": str(dataset.path),
        "tuples": len(dataset),
        "trajectories": len(dataset.trajectories),
        "dialogs": len({t.dialog for t in dataset}),
        "hours_per_role": round(len(dataset) * dataset.trajectories[0].step_s / 3600 / 2, 3),
        "kinds": kind_shares(dataset),
        "reward": {
            "mean": float(rewards.mean()),
            "std": float(rewards.std()),
            "min": float(rewards.min()),
            "max": float(rewards.max()),
        },
        "behavior_return": {
            "mean": float(returns.mean()) if len(returns) else None,
            "horizon": horizon,
            "gamma": gamma,
        },
        "folds": folds,
        **m.identity,
        "missing_ce_kinds": dict(m.missing_ce_kinds),
        "problems": len(problems),
        "problem_list": problems,
    }


def format_dataset_summary(s: dict[str, Any], *, max_problems: int = 20) -> str:
    """The summary as text; what the build dropped or caveated is listed (file and reason), as inspect does."""
    behaviour = s["behavior_return"]
    value = "none (no trajectory that long)" if behaviour["mean"] is None else f"{behaviour['mean']:.2f}"
    lines = [
        f"{s['path']}: {s['tuples']:,} tuples in {s['trajectories']} trajectories ({s['dialogs']} dialogs x 2 roles)",
        *format_kind_shares(s["kinds"]),
        f"reward (pace, CE/s): mean {s['reward']['mean']:.3f}, std {s['reward']['std']:.3f}, "
        f"range {s['reward']['min']:.3f}..{s['reward']['max']:.3f}",
        f"behaviour's mean discounted {behaviour['horizon']}-step return (gamma {behaviour['gamma']}): {value}"
        "   (the paper's IEMOCAP batch: 21.47)",
        "folds: "
        + "; ".join(
            f"{f['fold']} = {f['held_out']} held out ({f['train_tuples']:,} : {f['test_tuples']:,})" for f in s["folds"]
        ),
    ]
    if s["missing_ce_kinds"]:
        lines.append(
            "connection events missing: " + ", ".join(f"{k} in {v} dialogs" for k, v in s["missing_ce_kinds"].items())
        )
    listed = s.get("problem_list", [])
    errors = sum(p["severity"] == "error" for p in listed)
    lines.append(
        f"problems met while building: {s['problems']} ({errors} dropped data, {len(listed) - errors} warnings; "
        "all in manifest.json)"
    )
    for p in listed[:max_problems]:
        lines.append(f"  {p['severity']}: {p['where']}: {p['message']}")
    if len(listed) > max_problems:
        lines.append(f"  ... {len(listed) - max_problems} more (dataset info --json lists all)")
    return "\n".join(lines)


def format_kind_shares(kinds: list[dict[str, Any]]) -> list[str]:
    """The kinds table of :func:`kind_shares` as lines of text, a header first."""
    width = max(len("kind"), *(len(k["kind"]) for k in kinds))
    rows = [f"{'kind':<{width}}  {'steps':>11}  {'of steps':>8}  {'onsets':>8}  {'of onsets':>9}"]
    for k in kinds:
        rows.append(
            f"{k['kind']:<{width}}  {k['steps']:>11,}  {100 * k['step_share']:>6.2f} %  "
            f"{k['onsets']:>8,}  {100 * k['onset_share']:>7.2f} %"
        )
    return rows


def plot_trajectory(dataset: Dataset, index: int, out: str | os.PathLike[str]) -> Path:
    """States (a few features), actions and reward of trajectory ``index`` over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from backchannel.features import state_names

    if not 0 <= index < len(dataset.trajectories):
        raise ParameterError(
            f"{dataset.path}: trajectory {index} does not exist; the dataset has {len(dataset.trajectories)} (0..)"
        )
    target = Path(out)
    if not target.parent.is_dir():
        raise ParameterError(f"{target}: the folder {target.parent} does not exist")
    t = dataset.trajectories[index]
    names = state_names()
    if dataset.states.shape[1] != len(names):
        raise ParameterError(
            f"{dataset.path}: expected the {len(names)} named states to plot, found {dataset.states.shape[1]} "
            "columns (a dataset built from arrays)"
        )
    seconds = (t.first_step + np.arange(t.length) + 1) * t.step_s
    fig, axes = plt.subplots(5, 1, figsize=(13, 8), sharex=True)
    for ax, name in zip(axes[:3], ("intensity.mean", "f0.mean", "confidence.mean"), strict=True):
        ax.plot(seconds, dataset.states[t.rows, names.index(name)], lw=0.7)
        ax.set_ylabel(name, fontsize=8)
    axes[3].fill_between(seconds, dataset.actions[t.rows], step="post", color="#e53935")
    axes[3].set_ylabel(f"{'/'.join(dataset.action_names[1:])} (action)", fontsize=8)
    axes[4].plot(seconds, dataset.rewards[t.rows], color="#43a047")
    axes[4].set_ylabel("reward (pace)", fontsize=8)
    axes[4].set_xlabel("seconds")
    fig.suptitle(f"trajectory {index}: {t.dialog}, user {t.environment}, agent {t.agent}", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, target, dpi=100)
    plt.close(fig)
    return target
