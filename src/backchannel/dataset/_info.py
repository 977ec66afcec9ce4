"""What is in a dataset: tuples, trajectories, laughs, rewards, the behaviour's own value, folds; a plot."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_savefig
from backchannel.dataset._store import Dataset
from backchannel.errors import ParameterError

__all__ = ["behavior_return", "dataset_summary", "format_dataset_summary", "plot_trajectory"]


def behavior_return(rewards: np.ndarray, *, horizon: int = 200, gamma: float = 0.99) -> np.ndarray:
    """Discounted returns over ``horizon`` steps from every start with a full window (the paper's 21.47)."""
    if len(rewards) < horizon:
        return np.zeros(0)
    kernel = gamma ** np.arange(horizon)
    return np.asarray(np.convolve(np.asarray(rewards, np.float64), kernel[::-1], mode="valid"))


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
    return {
        "path": str(dataset.path),
        "tuples": len(dataset),
        "trajectories": len(dataset.trajectories),
        "dialogs": len({t.dialog for t in dataset}),
        "hours_per_role": round(len(dataset) * dataset.trajectories[0].step_s / 3600 / 2, 3),
        "laugh_fraction": float(np.mean(dataset.actions)),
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
        "config_hash": m.get("config_hash"),
        "corpus_fingerprint": m.get("corpus_fingerprint"),
        "missing_ce_kinds": dict(m.get("missing_ce_kinds") or {}),
        "problems": len(m.get("problems", [])),
        "problem_list": [
            {"where": p.get("where"), "message": p.get("message"), "severity": p.get("severity", "error")}
            for p in m.get("problems", [])
        ],
    }


def format_dataset_summary(s: dict[str, Any], *, max_problems: int = 20) -> str:
    """The summary as text; what the build dropped or caveated is listed (file and reason), as inspect does."""
    lines = [
        f"{s['path']}: {s['tuples']:,} tuples in {s['trajectories']} trajectories ({s['dialogs']} dialogs x 2 roles)",
        f"laugh steps: {100 * s['laugh_fraction']:.2f} %; reward (pace, CE/s): mean {s['reward']['mean']:.3f}, "
        f"std {s['reward']['std']:.3f}, range {s['reward']['min']:.3f}..{s['reward']['max']:.3f}",
        f"behaviour's mean discounted {s['behavior_return']['horizon']}-step return "
        f"(gamma {s['behavior_return']['gamma']}): {s['behavior_return']['mean']:.2f}"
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
    axes[3].set_ylabel("laugh (action)", fontsize=8)
    axes[4].plot(seconds, dataset.rewards[t.rows], color="#43a047")
    axes[4].set_ylabel("reward (pace)", fontsize=8)
    axes[4].set_xlabel("seconds")
    fig.suptitle(f"trajectory {index}: {t.dialog}, user {t.environment}, agent {t.agent}", fontsize=10)
    fig.tight_layout()
    atomic_savefig(fig, target, dpi=100)
    plt.close(fig)
    return target
