"""The demo on the built-in simulated corpus: simulate, inspect, extract states, and the true values.

Until the dataset and learning boxes land this is the main job: a small simulated corpus in the
folder format, what ``corpus inspect`` sees in it, the 209-dim states of one user channel (batch and
streaming, equal bit for bit), and the ground-truth value of the five reference policies.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from pathlib import Path

import numpy as np

from backchannel import StreamingExtractor, extract_states
from backchannel.corpus import format_summary, read_corpus, summarize
from backchannel.sim import (
    Estimate,
    Never,
    Oracle,
    RandomBouts,
    RestrictedOracle,
    SimConfig,
    deployed_values_many,
    simulate_corpus,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo-output"))
    parser.add_argument("--dialogs", type=int, default=10)
    parser.add_argument("--minutes", type=float, default=1.5)
    args = parser.parse_args()
    if args.out.exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)

    config = dataclasses.replace(SimConfig(), dialogs=args.dialogs, minutes=args.minutes)
    start = time.perf_counter()
    simulate_corpus(args.out / "corpus", config=config, seed=0, progress=True)
    print(
        f"simulated {config.dialogs} dialogs x {config.minutes} min in {time.perf_counter() - start:.1f} s "
        f"-> {args.out / 'corpus'}\n"
    )

    corpus = read_corpus(args.out / "corpus")
    print(format_summary(summarize(corpus)))

    user = corpus.dialogs[0].speakers[0]
    audio = user.audio.read()
    start = time.perf_counter()
    states = extract_states(audio)
    batch_s = time.perf_counter() - start
    ex = StreamingExtractor()
    streamed = np.concatenate([ex.push(audio[i : i + 400]) for i in range(0, len(audio), 400)])
    np.save(args.out / "states.npy", states)
    print(
        f"\nstates of {user.id} in {corpus.dialogs[0].id}: {states.shape[0]} x {states.shape[1]} in {batch_s * 1000:.0f} ms;"
        f" streaming in 25 ms chunks equals batch: {np.array_equal(streamed, states)}"
    )

    truth = dataclasses.replace(SimConfig(), minutes=3.0)
    policies = {
        "never laugh": Never(),
        "recorded behaviour": None,
        "random 1.5 % of steps": RandomBouts(truth),
        "oracle": Oracle(truth),
        "oracle, last 1 s of cue only": RestrictedOracle(truth),
    }
    print("\ntrue value of laugh policies (discounted 200-step return, deployed over 30 simulated dialogs of 3 min):")
    values = {name: deployed_values_many([p], config=truth, dialogs=30, seed=1)[0] for name, p in policies.items()}
    for name, v in values.items():
        gap = v - values["recorded behaviour"]
        versus = "" if name == "recorded behaviour" else f"   minus recorded {Estimate.of(gap)}"
        print(f"  {name:<30} {Estimate.of(v)}{versus}")


if __name__ == "__main__":
    main()
