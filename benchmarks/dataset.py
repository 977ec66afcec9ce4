"""Building the IEMOCAP-sized batch, and reading minibatches from it.

1. ``build_dataset`` on the default simulated corpus (151 dialogs x 4.5 min -> 302 trajectories,
   about 3.2 million tuples of 209 float32): wall time on all cores and the peak resident memory of
   the build and its workers (goals: <= 15 minutes, <= 4 GiB).
2. Random minibatches of 256 tuples (s, a, r, s') gathered from the memory-mapped store, warm
   page cache: tuples per second (goal: >= 1 million/s), side by side with d3rlpy's own replay
   buffer (``sample_transition_batch(256)``) on the d3rlpy export of the same dataset, run in the
   peer environment (.venv-peers; d3rlpy pins gymnasium 1.0).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import time
from pathlib import Path

import numpy as np

from backchannel.dataset import Dataset, build_dataset
from backchannel.sim import SimConfig, simulate_corpus

CACHE = Path(__file__).parent / ".cache"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--corpus", type=Path, default=None, help="a corpus (default: simulate the default one, cached)"
    )
    args = parser.parse_args()
    corpus = args.corpus
    if corpus is None:
        corpus = CACHE / "sim-default"
        if not (corpus / "corpus.toml").exists() or len(list(corpus.glob("sim*"))) < 151:
            simulate_corpus(corpus, config=SimConfig(), seed=0, overwrite=True)
    out = CACHE / "dataset-bench"
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    build_dataset(corpus, out, workers=os.cpu_count(), warn=lambda m: None)
    seconds = time.perf_counter() - start
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    peak_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
    ds = Dataset(out)
    size = ds.states.nbytes / 2**30
    print(
        f"build: {len(ds):,} tuples ({size:.2f} GiB of states), {len(ds.trajectories)} trajectories in {seconds:.0f} s "
        f"on {os.cpu_count()} cores (goal <= 900 s); peak memory {peak_self:.2f} GiB (main), "
        f"{peak_children:.2f} GiB (largest worker) (goal <= 4 GiB)"
    )

    timeouts = ds.timeouts
    valid = np.flatnonzero(~timeouts)
    rng = np.random.default_rng(0)
    np.asarray(ds.states[::1000])  # touch
    _ = np.asarray(ds.states).sum()  # warm the page cache
    batches = 2000
    picks = [rng.choice(valid, 256) for _ in range(batches)]
    start = time.perf_counter()
    for rows in picks:
        ds.sample(rows)
    rate = batches * 256 / (time.perf_counter() - start)
    print(f"minibatches of 256 from the memory-mapped store: {rate:,.0f} tuples/s (goal >= 1,000,000)")

    peer = Path(__file__).resolve().parent.parent / ".venv-peers" / "bin" / "python"
    if not peer.exists():
        print("d3rlpy: the peer environment is missing (make peers); no side-by-side figure")
        return
    import json
    import subprocess

    from backchannel.dataset import export_d3rlpy

    h5 = export_d3rlpy(ds, CACHE / "dataset-bench.h5")
    code = f"""
import json, time, d3rlpy
with open({str(h5)!r}, "rb") as f:
    rb = d3rlpy.dataset.ReplayBuffer.load(f, d3rlpy.dataset.InfiniteBuffer())
rb.sample_transition_batch(256)
start = time.perf_counter()
for _ in range(300):
    rb.sample_transition_batch(256)
print(json.dumps({{"rate": 300 * 256 / (time.perf_counter() - start), "transitions": rb.transition_count}}))
"""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([str(peer), "-W", "ignore", "-c", code], capture_output=True, text=True, env=env, check=True)
    d3 = json.loads(done.stdout.strip().splitlines()[-1])
    h5.unlink()
    print(
        f"d3rlpy 2.8.1 ReplayBuffer.sample_transition_batch(256) on the export: {d3['rate']:,.0f} tuples/s "
        f"({d3['transitions']:,} transitions); ours is {rate / d3['rate']:.1f}x"
    )


if __name__ == "__main__":
    main()
