"""Training throughput of many runs trained as one stacked model, against d3rlpy and against our runs alone.

Uses the dataset `benchmarks/dataset.py` builds (the default simulated corpus), or ``--dataset``.
Every figure is a whole training call (sampling from the memory-mapped store, updates, target syncs,
the model written at the end), one thread, measured in this run one after another, so the ratios
compare like with like on a shared machine:

1. d3rlpy 2.8.1 (in .venv-peers) `DQN.fit` on our d3rlpy export, the 209-100-25-2 network, batch 256,
   Adam 1e-4, target interval 1,000 (as `benchmarks/learn.py`);
2. our MLP DQN, one run (`train`), the same network, batch and optimiser;
3. ``--runs`` (default 8) MLP DQN runs on folds 0..4 and seeds 0, 1, ... trained as one stack
   (`train_many`): their aggregate transitions per second. Goal: >= 10x d3rlpy;
4. our FC-LSTM DQN (32 windows of L = 80), one run, and ``--runs`` of them stacked. Goal: >= 4x.

    python benchmarks/learn_stacked.py [--dataset DATASET] [--runs 8] [--updates 2000] [--lstm-updates 40]
        [--peer .venv-peers/bin/python]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from backchannel.dataset import Dataset  # noqa: E402
from backchannel.learn import LearnerConfig, TrainConfig, train, train_many  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _d3rlpy import PEER, d3rlpy_rate  # noqa: E402

CACHE = Path(__file__).parent / ".cache"


def config(model: str, updates: int, fold: int = 0, seed: int = 0) -> TrainConfig:
    """A DQN run of ``updates`` updates with no metrics or checkpoints in between (as benchmarks/learn.py)."""
    per = 256 if model == "mlp" else 32 * 80
    return TrainConfig(
        model=model,  # type: ignore[arg-type]
        learner=LearnerConfig(kind="dqn"),
        fold=fold,
        seed=seed,
        samples=per * updates,
        eval_every=10**12,
        checkpoint_every=10**12,
        target_update=1000,
        lr=1e-4,
    )


def alone(dataset: Path, model: str, updates: int) -> float:
    """Transitions per second of one run trained by `train`."""
    c = config(model, updates)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        train(dataset, Path(tmp) / "run", c, tensorboard=False)
        return c.samples / (time.perf_counter() - start)


def stacked(dataset: Path, model: str, updates: int, runs: int) -> float:
    """Aggregate transitions per second of ``runs`` runs (folds 0..4, then the next seed) trained as one stack."""
    folds = len(Dataset(dataset).folds)
    configs = [config(model, updates, fold=r % folds, seed=r // folds) for r in range(runs)]
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        train_many(dataset, [(Path(tmp) / str(i), c) for i, c in enumerate(configs)], tensorboard=False)
        return sum(c.samples for c in configs) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=CACHE / "dataset-bench")
    parser.add_argument("--runs", type=int, default=8, help="runs per stack")
    parser.add_argument("--updates", type=int, default=2000, help="MLP updates of 256 tuples per run")
    parser.add_argument("--lstm-updates", type=int, default=40, help="FC-LSTM updates of 32 x 80 per run")
    parser.add_argument("--peer", type=Path, default=PEER, help="the Python of the d3rlpy 2.8.1 environment")
    args = parser.parse_args()
    if not (args.dataset / "manifest.json").exists():
        raise SystemExit(f"{args.dataset}: no dataset (run benchmarks/dataset.py first, or pass --dataset)")
    torch.set_num_threads(1)
    print(f"dataset {args.dataset}, one thread each; {args.runs} runs per stack")
    peer = d3rlpy_rate(args.dataset, args.updates, args.peer)
    mlp_alone = alone(args.dataset, "mlp", args.updates)
    mlp_stacked = stacked(args.dataset, "mlp", args.updates, args.runs)
    lstm_alone = alone(args.dataset, "fc-lstm", args.lstm_updates)
    lstm_stacked = stacked(args.dataset, "fc-lstm", args.lstm_updates, args.runs)
    print("| | transitions/s |")
    print("|---|---|")
    if peer is not None:
        print(f"| d3rlpy 2.8.1 DQN.fit, 209-100-25-2, batch 256 | {peer:,.0f} |")
    print(f"| ours, MLP DQN, one run | {mlp_alone:,.0f} |")
    print(f"| ours, {args.runs} MLP DQN runs stacked (aggregate) | {mlp_stacked:,.0f} |")
    print(f"| ours, FC-LSTM DQN (32 x L=80), one run | {lstm_alone:,.0f} |")
    print(f"| ours, {args.runs} FC-LSTM DQN runs stacked (aggregate) | {lstm_stacked:,.0f} |")
    if peer is None:
        print("d3rlpy: the peer environment is missing (make peers)")
    else:
        print(
            f"stacked MLP / d3rlpy: {mlp_stacked / peer:.1f}x (goal >= 10x); one run of ours / d3rlpy: "
            f"{mlp_alone / peer:.1f}x"
        )
    print(f"stacked MLP / our MLP alone: {mlp_stacked / mlp_alone:.1f}x")
    print(f"stacked FC-LSTM / our FC-LSTM alone: {lstm_stacked / lstm_alone:.1f}x (goal >= 4x)")


if __name__ == "__main__":
    main()
