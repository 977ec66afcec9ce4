"""The experiment behind the training defaults: learning rate, target sync, batch, on the simulated corpus.

Trains fold 0 of a dataset (default: the full reproduction's, REPORT/work/dataset) once per setting
with 1 M samples and draws the test Bellman residual and mean Q against samples
(docs/figures/learning_defaults.png); prints a table of the final values. Runs that finished are
reused, so a rerun only redraws.

    python scripts/learning_defaults.py --dataset REPORT/work/dataset --work /tmp/sweep
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from backchannel.learn import LearnerConfig, TrainConfig, train  # noqa: E402

SETTINGS = {
    # name: (model, lr, target_update, batch)
    "mlp lr=1e-4 C=1000": ("mlp", 1e-4, 1000, 256),
    "mlp lr=3e-4 C=1000": ("mlp", 3e-4, 1000, 256),
    "mlp lr=1e-3 C=1000": ("mlp", 1e-3, 1000, 256),
    "mlp lr=3e-4 C=100": ("mlp", 3e-4, 100, 256),
    "mlp lr=1e-3 C=100": ("mlp", 1e-3, 100, 256),
    "mlp lr=3e-4 C=100 B=64": ("mlp", 3e-4, 100, 64),
    "mlp lr=3e-4 C=100 B=1024": ("mlp", 3e-4, 100, 1024),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--work", type=Path, default=Path("/tmp/sweep"))
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--out", type=Path, default=Path("docs/figures/learning_defaults.png"))
    args = parser.parse_args()
    curves = {}
    for name, (model, lr, target_update, batch) in SETTINGS.items():
        run = args.work / name.replace(" ", "_").replace("=", "")
        if not (run / "status.json").exists():
            config = TrainConfig(
                model=model,  # type: ignore[arg-type]
                learner=LearnerConfig(kind="double-dqn"),
                samples=args.samples,
                lr=lr,
                target_update=target_update,
                batch=batch,
                eval_every=args.samples // 10,
                checkpoint_every=args.samples,
            )
            train(args.dataset, run, config, resume=run.exists(), tensorboard=False)
        with (run / "metrics.csv").open() as f:
            rows = [r for r in csv.DictReader(f) if r["status"] == "ok"]
        curves[name] = rows
    print("| setting | test Bellman residual | test mean Q | train Bellman residual | seconds |")
    print("|---|---|---|---|---|")
    for name, rows in curves.items():
        last = rows[-1]
        print(
            f"| {name} | {float(last['test_bellman_residual']):.4g} | {float(last['test_mean_q']):.3g} | "
            f"{float(last['train_bellman_residual']):.4g} | {float(last['seconds']):.0f} |"
        )
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for i, (name, rows) in enumerate(curves.items()):
        x = [int(r["samples"]) for r in rows]
        style = "-" if name.startswith("mlp") else "--"
        axes[0].plot(x, [float(r["test_bellman_residual"]) for r in rows], style, color=f"C{i}", label=name)
        axes[1].plot(x, [float(r["test_mean_q"]) for r in rows], style, color=f"C{i}", label=name)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("test Bellman residual (eq. 5)")
    axes[1].set_ylabel("test mean Q(s, a)")
    for ax in axes:
        ax.set_xlabel("training samples")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.suptitle("Training defaults on the simulated corpus (fold 0, Double DQN)")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
