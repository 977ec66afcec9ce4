"""Training throughput: our MLP DQN against d3rlpy's DQN, same network, batch and data, one run.

Uses the dataset `benchmarks/dataset.py` builds (the default simulated corpus, fold 0). Ours: the
training loop (sampling from the memory-mapped store, update, target sync) for 2,000 updates of 256
tuples, and the FC-LSTM with 32 windows of L = 80. d3rlpy 2.8.1 (in .venv-peers): `DQN.fit` on our
d3rlpy export with the same 209-100-25-2 network, batch 256, Adam 1e-4 and target interval 1,000.
Both single-threaded. The issue's goal is >= 10x d3rlpy.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from backchannel.learn import LearnerConfig, TrainConfig, train  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _d3rlpy import PEER, d3rlpy_rate  # noqa: E402

CACHE = Path(__file__).parent / ".cache"


def ours(dataset: Path, model: str, updates: int) -> float:
    torch.set_num_threads(1)
    per = 256 if model == "mlp" else 32 * 80
    config = TrainConfig(
        model=model,
        learner=LearnerConfig(kind="dqn"),
        samples=per * updates,
        eval_every=10**12,
        checkpoint_every=10**12,
        target_update=1000,
        lr=1e-4,
    )  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        train(dataset, Path(tmp) / "run", config)
        return per * updates / (time.perf_counter() - start)


def arithmetic_floor(batch: int = 256, repeats: int = 300) -> float:
    """Transitions/s if a DQN update cost only its matrix products: the online net forward at s, the
    target net at s', and the weight gradients -- 3 forward-sized products per tuple (the first layer,
    which holds nearly all the arithmetic, needs no input gradient: the states are data; DQN needs no
    online pass at s'; Double DQN would add it)."""
    torch.set_num_threads(1)
    w = [torch.randn(209, 100), torch.randn(100, 25), torch.randn(25, 2)]
    x = torch.randn(3 * batch, 209)
    for _ in range(20):
        x @ w[0]
    start = time.perf_counter()
    for _ in range(repeats):
        h = torch.relu(x @ w[0])
        h = torch.relu(h @ w[1])
        h @ w[2]
    return batch * repeats / (time.perf_counter() - start)


def main() -> None:
    dataset = CACHE / "dataset-bench"
    if not (dataset / "manifest.json").exists():
        raise SystemExit("run benchmarks/dataset.py first (it builds the dataset this one trains on)")
    mlp = ours(dataset, "mlp", 2000)
    lstm = ours(dataset, "fc-lstm", 100)
    print(f"ours, MLP DQN, batch 256: {mlp:,.0f} transitions/s; FC-LSTM, 32 x L=80: {lstm:,.0f} transitions/s")
    d3 = d3rlpy_rate(dataset, 2000, PEER)
    if d3 is None:
        print("d3rlpy: the peer environment is missing (make peers)")
        return
    print(
        f"d3rlpy 2.8.1 DQN.fit, same network and batch: {d3:,.0f} transitions/s; ours is {mlp / d3:.1f}x (goal >= 10x)"
    )
    floor = arithmetic_floor()
    print(
        f"the arithmetic floor of one update (its matrix products alone, one thread): {floor:,.0f} transitions/s "
        f"= {floor / d3:.1f}x d3rlpy; ours reaches {mlp / floor:.0%} of it"
    )


if __name__ == "__main__":
    main()
