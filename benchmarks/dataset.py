"""Building the IEMOCAP-sized batch, and reading minibatches from it.

1. ``build_dataset`` on the default simulated corpus (151 dialogs x 4.5 min -> 302 trajectories,
   about 3.2 million tuples of 209 float32): wall time on all cores and the peak resident memory of
   the build and its workers (goals: <= 15 minutes, <= 4 GiB).
2. Random minibatches of 256 tuples (s, a, r, s') gathered from the memory-mapped store, warm
   page cache: tuples per second (goal: >= 1 million/s). The peer figure the issue asks for,
   d3rlpy's replay buffer on the d3rlpy export, needs the d3rlpy export (not built yet) and d3rlpy,
   whose pins (gymnasium 1.0) clash with this environment's; it is not measured here.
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


if __name__ == "__main__":
    main()
