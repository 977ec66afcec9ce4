"""The evaluation's figure: estimated value against the fraction of laughs, and the batch data's (paper Fig. 4)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

__all__ = ["plot_ope_sweep"]


def plot_ope_sweep(
    results: dict[str, Any] | list[dict[str, Any]],
    path: str | os.PathLike[str],
    *,
    estimator: str = "step_wis",
    title: str | None = None,
) -> Path:
    """Each run's rate policies (estimate and bootstrap interval) against their laugh fraction.

    ``results`` is one evaluation's results.json, or several (folds): then each run's curve is the
    mean over folds at each swept fraction. Ground-truth values, when present, are open markers.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    many = results if isinstance(results, list) else [results]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    names = list(dict.fromkeys(name for r in many for name in r["runs"]))
    for i, name in enumerate(names):
        curves: dict[str, list[tuple[float, float, float, float, float]]] = {}
        for r in many:
            entry = r["runs"].get(name)
            if entry is None:
                continue
            for pname, record in entry["policies"].items():
                if record["kind"] != "rate" or estimator not in record["estimates"]:
                    continue
                e = record["estimates"][estimator]
                truth = record.get("truth", {}).get("value", float("nan"))
                curves.setdefault(pname, []).append((record["fraction"], e["value"], e["ci_low"], e["ci_high"], truth))
        if not curves:
            continue
        with warnings.catch_warnings():  # folds without ground truth leave nan in the truth column
            warnings.simplefilter("ignore", RuntimeWarning)
            rows = np.array(
                sorted((np.nanmean(np.array(v, float), axis=0) for v in curves.values()), key=lambda r: r[0])
            )
        color = f"C{i % 10}"
        ax.plot(rows[:, 0] * 100, rows[:, 1], "o-", color=color, label=name)
        ax.fill_between(rows[:, 0] * 100, rows[:, 2], rows[:, 3], color=color, alpha=0.15, linewidth=0)
        if np.isfinite(rows[:, 4]).any():
            ax.plot(rows[:, 0] * 100, rows[:, 4], "o", mfc="none", color=color, ms=9, label=f"{name} (true)")
    batch = float(np.mean([r["behavior"]["value"]["value"] for r in many]))
    ax.axhline(batch, color="k", linestyle="--", linewidth=1, label=f"batch data ({batch:.2f})")
    truths = [r["behavior"]["truth"]["value"] for r in many if "truth" in r["behavior"]]
    if truths:
        ax.axhline(float(np.mean(truths)), color="k", linestyle=":", linewidth=1, label="batch data (true)")
    ax.set_xscale("log")
    ax.set_xlabel("laughs (% of evaluation steps)")
    ax.set_ylabel(f"value, {estimator.replace('_', '-')} (H = {many[0]['config']['ope']['horizon']})")
    ax.set_title(title or f"Off-policy evaluation, {len(many)} fold(s)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    target = Path(path)
    fig.savefig(target, dpi=120)
    plt.close(fig)
    return target
