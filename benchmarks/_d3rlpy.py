"""The peer of the training benchmarks: d3rlpy 2.8.1's `DQN.fit` in its own environment (.venv-peers).

On our d3rlpy export of the dataset, the 209-100-25-2 network, batch 256, Adam 1e-4, target interval
1,000, one thread: what `benchmarks/learn.py` and `benchmarks/learn_stacked.py` compare against.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from backchannel.dataset import Dataset, export_d3rlpy

CACHE = Path(__file__).parent / ".cache"
PEER = Path(__file__).resolve().parent.parent / ".venv-peers" / "bin" / "python"

PEER_CODE = """
import json, sys, time, d3rlpy, torch
torch.set_num_threads(1)
h5, steps = sys.argv[1], int(sys.argv[2])
with open(h5, "rb") as f:
    rb = d3rlpy.dataset.ReplayBuffer.load(f, d3rlpy.dataset.InfiniteBuffer())
dqn = d3rlpy.algos.DQNConfig(batch_size=256, learning_rate=1e-4, target_update_interval=1000,
    encoder_factory=d3rlpy.models.VectorEncoderFactory(hidden_units=[100, 25])).create(device="cpu:0")
dqn.build_with_dataset(rb)
dqn.fit(rb, n_steps=200, n_steps_per_epoch=200, show_progress=False, save_interval=10**9,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory())
start = time.perf_counter()
dqn.fit(rb, n_steps=steps, n_steps_per_epoch=steps, show_progress=False, save_interval=10**9,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory())
print(json.dumps({"rate": steps * 256 / (time.perf_counter() - start)}))
"""


def d3rlpy_rate(dataset: Path, updates: int, peer: Path) -> float | None:
    """d3rlpy's `DQN.fit` transitions per second on the same data and network, or None without the peer."""
    if not peer.exists():
        return None
    CACHE.mkdir(exist_ok=True)
    h5 = export_d3rlpy(Dataset(dataset), CACHE / "d3rlpy-bench.h5")
    try:
        done = subprocess.run(
            [str(peer), "-W", "ignore", "-c", PEER_CODE, str(h5), str(updates)],
            capture_output=True,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
            check=True,
        )
    finally:
        h5.unlink(missing_ok=True)
    rate: float = json.loads(done.stdout.strip().splitlines()[-1])["rate"]
    return rate
