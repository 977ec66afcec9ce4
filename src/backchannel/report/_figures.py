"""The report's own figures: training curves of the runs, and the estimates against the simulated truth."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_savefig
from backchannel.evaluate import Evaluation

__all__ = ["curves", "line_figure", "plot_truth"]


def _metrics(run: Path) -> dict[str, np.ndarray]:
    with (run / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["status"] == "ok"]
    keys = ("samples", "train_bellman_residual", "test_bellman_residual", "train_mean_q", "test_mean_q")
    return {k: np.array([float(r[k]) for r in rows]) for k in keys}


def curves(work: Path, names: list[str], folds: list[int], key: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per run name, samples and the mean of ``key`` over the folds (on the samples all folds share)."""
    out = {}
    for name in names:
        series = [
            _metrics(work / "runs" / f"fold{k}" / name) for k in folds if (work / "runs" / f"fold{k}" / name).exists()
        ]
        series = [s for s in series if len(s["samples"])]
        if not series:
            continue
        n = min(len(s["samples"]) for s in series)
        out[name] = (series[0]["samples"][:n], np.mean([s[key][:n] for s in series], axis=0))
    return out


def line_figure(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str, path: Path, log: bool
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, (name, (x, y)) in enumerate(curves.items()):
        ax.plot(x, y, color=f"C{i % 10}", label=name)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("training samples")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)
    plt.close(fig)


def plot_truth(results: list[Evaluation], path: Path) -> None:
    """The headline estimate (with its interval) against each policy's true value on the same windows.

    One panel per fold. Open markers: estimates flagged unsupported; squares: the reference policies
    and the batch data. The deployed values answer another question and are not drawn against these.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5.2 * len(results) + 2.4, 4.6), squeeze=False, sharey=True)
    seen: dict[str, Any] = {}
    for ax, r in zip(axes[0], results, strict=True):
        head = r.headline_estimator
        xs: list[float] = []
        b = r.behavior
        if b.truth is not None:
            ax.plot(b.truth.value, b.value.value, "s", color="k", ms=7)
            ax.annotate("batch", (b.truth.value, b.value.value), fontsize=7, xytext=(4, -9), textcoords="offset points")
            xs.append(b.truth.value)
        names = [n for n, run in r.runs.items() if not run.is_reference]
        for run, p in r.policies():
            if p.truth is None or head not in p.estimates:
                continue
            color = "k" if run.is_reference else f"C{names.index(run.name) % 10}"
            e, t = p.estimates[head], p.truth
            low = e.ci_low if np.isfinite(e.ci_low) else e.value
            high = e.ci_high if np.isfinite(e.ci_high) else e.value
            marker = "s" if run.is_reference else ("o" if p.kind == "greedy" else ".")
            handle = ax.errorbar(
                t.value,
                e.value,
                xerr=1.96 * t.sem if np.isfinite(t.sem) else None,
                yerr=[[e.value - low], [high - e.value]],
                fmt=marker,
                mfc=None if e.supported else "none",
                color=color,
                alpha=0.8,
                elinewidth=0.7,
            )
            if run.is_reference:
                ax.annotate(p.name, (t.value, e.value), fontsize=7, xytext=(4, 3), textcoords="offset points")
            else:
                seen.setdefault(run.name, handle)
            xs.append(t.value)
        if xs:
            lo, hi = min(xs) - 1, max(xs) + 1
            ax.plot([lo, hi], [lo, hi], color="0.5", lw=0.8, ls="--")
        ax.set_xlabel("true value on the same windows")
        ax.set_title(f"fold {r.fold}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"{results[0].headline_estimator} estimate [95 % CI]")
    if seen:
        fig.legend(
            list(seen.values()), list(seen), loc="center left", bbox_to_anchor=(0.995, 0.5), fontsize=7, frameon=False
        )
    fig.suptitle(
        "Off-policy estimates against the simulated world's truth "
        "(large: greedy, small: laugh-rate, open: unsupported, squares: references)",
        fontsize=10,
    )
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)
