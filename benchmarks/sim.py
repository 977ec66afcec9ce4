"""The simulated world's speed: the IEMOCAP-sized corpus, the environment, and ground truth (b).

1. ``simulate_corpus`` with the default config (151 dialogs of 4.5 minutes, ~11.3 h of two-channel
   audio) on all cores (goal: <= 10 minutes on 2 cores). ``--dialogs`` makes a smaller one and
   scales the figure.
2. The vectorised environment (64 dialogs in one world, observations from the streaming extractor):
   environment steps per second on one core (goal: >= 5,000), against the single environment.
3. Ground truth (b) for one policy over 2,000 branch points (goal: <= 5 minutes): the oracle
   (no observations needed) and an observation-driven policy (the streaming states).
4. Ground truth (a), deployed: 10 observation-driven policies over the same new dialogs of 4.5
   minutes, as rows of one world (``deployed_values_many``, what ``evaluate --truth`` does) against
   one policy alone, per dialog-step.
5. Ground truth (b) of many policies at once, as ``evaluate --truth`` runs it (``branch_values_many``):
   rollouts that share a history share one stream of the world, voices and extractor, against one
   row per rollout (``share_streams=False``, the same values bit for bit), in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from backchannel.sim import (
    BackchannelEnv,
    BackchannelVectorEnv,
    Never,
    Oracle,
    PolicyView,
    RandomBouts,
    SimConfig,
    branch_values_many,
    deployed_values_many,
    simulate_corpus,
)


class LoudnessPolicy:
    """An observation-driven stand-in for a learned policy: laughs when the user's pitch rises."""

    needs_observation = True

    def __init__(self, threshold: float = 260.0) -> None:
        self.threshold = threshold

    def reset(self, n: int) -> None:
        self.n = n

    def __call__(self, view: PolicyView) -> np.ndarray:
        assert view.observation is not None
        f0_mean = view.observation[:, 14 * 11]  # f0.mean
        return (f0_mean > self.threshold).astype(np.float64) * 0.5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dialogs", type=int, default=151, help="dialogs to generate (scaled to 151)")
    parser.add_argument("--branches", type=int, default=2000)
    parser.add_argument("--deployed-dialogs", type=int, default=2, help="new dialogs per deployed policy")
    parser.add_argument("--many-branches", type=int, default=120, help="branch points of the many-policy truth")
    args = parser.parse_args()

    config = dataclasses.replace(SimConfig(), dialogs=args.dialogs)
    out = Path(tempfile.mkdtemp(prefix="simbench-"))
    start = time.perf_counter()
    simulate_corpus(out / "corpus", config=config, seed=0, workers=os.cpu_count())
    corpus_s = time.perf_counter() - start
    size = sum(p.stat().st_size for p in (out / "corpus").rglob("*.wav"))
    shutil.rmtree(out)
    hours = config.dialogs * config.minutes / 60
    scaled = corpus_s * 151 / config.dialogs
    print(
        f"corpus: {config.dialogs} dialogs, {hours:.1f} h, {size / 2**30:.2f} GiB of wav in {corpus_s:.0f} s "
        f"on {os.cpu_count()} cores ({scaled / 60:.1f} min for 151 dialogs; goal <= 10 min)"
    )

    single = BackchannelEnv(minutes=1.0)
    single.reset(seed=0)
    start = time.perf_counter()
    for _ in range(1000):
        single.step(0)
    single_rate = 1000 / (time.perf_counter() - start)
    venv = BackchannelVectorEnv(64, minutes=1.0)
    venv.reset(seed=0)
    start = time.perf_counter()
    for _ in range(300):
        venv.step(np.zeros(64, np.int64))
    vector_rate = 64 * 300 / (time.perf_counter() - start)
    print(
        f"environment, with observations: single {single_rate:,.0f} steps/s; vectorised x64 {vector_rate:,.0f} "
        f"steps/s ({vector_rate / single_rate:.1f}x; goal >= 5,000 per core)"
    )

    for name, policy, rollouts in (("oracle", Oracle(config), 4), ("observation policy", LoudnessPolicy(), 1)):
        per_dialog = args.branches // 10
        start = time.perf_counter()
        starts = [np.linspace(100, config.n_steps - 300, per_dialog).astype(int) for _ in range(10)]
        (results,) = branch_values_many(
            [policy], config=config, seed=0, dialogs=list(range(10)), starts=starts, rollouts=rollouts
        )
        seconds = time.perf_counter() - start
        n = sum(r.values.shape[0] for r in results)
        print(f"ground truth (b), {name}: {n} branch points x {rollouts} rollouts in {seconds:.0f} s (goal <= 300 s)")

    n, default = args.deployed_dialogs, SimConfig()
    start = time.perf_counter()
    deployed_values_many([LoudnessPolicy()], config=default, dialogs=n, seed=1)
    alone = (time.perf_counter() - start) / (n * default.n_steps)
    start = time.perf_counter()
    deployed_values_many([LoudnessPolicy(200 + 10 * i) for i in range(10)], config=default, dialogs=n, seed=1)
    together = (time.perf_counter() - start) / (10 * n * default.n_steps)
    print(
        f"ground truth (a), deployed: {1e3 * alone:.2f} ms per dialog-step alone, {1e3 * together:.2f} ms for "
        f"10 policies x {n} dialogs as one world ({alone / together:.1f}x)"
    )

    def policies() -> list[object]:
        return [
            None,
            Never(),
            Oracle(config),
            *(RandomBouts(config, fraction=f, seed=1) for f in (0.01, 0.04, 0.2)),
            *(LoudnessPolicy(240 + 20 * i) for i in range(6)),
        ]

    per_dialog = max(1, args.many_branches // 6)
    starts = [np.linspace(100, config.n_steps - 300, per_dialog).astype(int) for _ in range(6)]
    kw: dict[str, Any] = {"config": config, "seed": 0, "dialogs": list(range(6)), "starts": starts, "rollouts": 2}
    timings = {}
    for share in (True, False):
        start = time.perf_counter()
        values = branch_values_many(policies(), share_streams=share, **kw)
        timings[share] = time.perf_counter() - start
        flat = np.concatenate([r.values.ravel() for per in values for r in per])
        if share:
            shared = flat
    assert np.array_equal(shared, flat)  # the same values bit for bit
    print(
        f"ground truth (b), 12 policies x {6 * per_dialog} branch points x 2 rollouts: shared streams "
        f"{timings[True]:.0f} s, one row per rollout {timings[False]:.0f} s ({timings[False] / timings[True]:.1f}x)"
    )


if __name__ == "__main__":
    main()
