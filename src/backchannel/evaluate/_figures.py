"""The evaluation's figure: estimated value against the fraction of laughs, and the batch data's (paper Fig. 4)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

from backchannel._io import atomic_savefig
from backchannel.evaluate._results import Evaluation

__all__ = ["plot_ope_protocols", "plot_ope_sweep"]


def _draw_sweep(ax: Any, many: list[Evaluation], estimator: str) -> None:
    """Each run's rate policies against their laugh fraction on ``ax`` (mean over folds), truths as open marks."""
    import numpy as np

    names = list(dict.fromkeys(name for r in many for name, run in r.runs.items() if not run.is_reference))
    for i, name in enumerate(names):
        curves: dict[str, list[tuple[float, float, float, float, float]]] = {}
        for r in many:
            run = r.runs.get(name)
            if run is None:
                continue
            for pname, p in run.policies.items():
                if p.kind != "rate" or estimator not in p.estimates:
                    continue
                e = p.estimates[estimator]
                truth = p.truth.value if p.truth is not None else float("nan")
                curves.setdefault(pname, []).append((p.fraction, e.value, e.ci_low, e.ci_high, truth))
        if not curves:
            continue
        with warnings.catch_warnings():  # folds without ground truth leave nan in the truth column
            warnings.simplefilter("ignore", RuntimeWarning)
            rows = np.array(
                sorted((np.nanmean(np.array(v, float), axis=0) for v in curves.values()), key=lambda r: r[0])
            )
        color = f"C{i % 10}"
        x = np.maximum(rows[:, 0] * 100, 1e-3)
        ax.plot(x, rows[:, 1], "o-", color=color, label=name, linewidth=1.2, ms=4)
        # thin whiskers rather than bands: eleven overlapping bands bury the curves
        ax.errorbar(
            x,
            rows[:, 1],
            yerr=[rows[:, 1] - rows[:, 2], rows[:, 3] - rows[:, 1]],
            fmt="none",
            ecolor=color,
            elinewidth=0.6,
            alpha=0.5,
            capsize=0,
        )
        if np.isfinite(rows[:, 4]).any():
            ax.plot(x, rows[:, 4], "o", mfc="none", color=color, ms=8, label=f"{name} (true)")
    batch = float(np.mean([r.behavior.value.value for r in many]))
    ax.axhline(batch, color="k", linestyle="--", linewidth=1, label=f"batch data ({batch:.2f})")
    truths = [r.behavior.truth.value for r in many if r.behavior.truth is not None]
    if truths:
        ax.axhline(float(np.mean(truths)), color="k", linestyle=":", linewidth=1, label="batch data (true)")
    ax.set_xscale("log")
    ax.set_xlabel("laughs (% of evaluation steps)")
    ax.set_ylabel(f"value, {estimator.replace('_', '-')} (H = {many[0].behavior.value.horizon})")
    ax.grid(alpha=0.3)


def plot_ope_sweep(
    results: Evaluation | list[Evaluation],
    path: str | os.PathLike[str],
    *,
    estimator: str = "step_wis",
    title: str | None = None,
) -> Path:
    """Each run's rate policies (estimate and bootstrap interval) against their laugh fraction.

    ``results`` is one evaluation, or several (folds): then each run's curve is the
    mean over folds at each swept fraction. Ground-truth values, when present, are open markers.
    """
    return plot_ope_protocols([(title or "", results if isinstance(results, list) else [results], estimator)], path)


def plot_ope_protocols(panels: list[tuple[str, list[Evaluation], str]], path: str | os.PathLike[str]) -> Path:
    """One panel per protocol, ``(title, evaluations, estimator)`` each, with one legend outside the axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels) + 2.6, 4.6), squeeze=False)
    for ax, (title, many, estimator) in zip(axes[0], panels, strict=True):
        _draw_sweep(ax, many, estimator)
        ax.set_title(title or f"Off-policy evaluation, {len(many)} fold(s)", fontsize=10)
    handles, labels = axes[0][-1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(0.995, 0.5), fontsize=7, frameon=False)
    fig.tight_layout()
    target = atomic_savefig(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return target
