"""Does the choice of kind matter in the world of five kinds? The reference policies deployed, paired.

    python scripts/kinds_world.py [--dialogs 40] [--minutes 3] [--seed 1]

Prints each policy's mean window value over whole new dialogs and its paired gain over the recorded
behaviour (the same dialogs for every policy): the oracle that answers every opening with its kind,
the oracle of laughs alone, an oracle that times well but chooses the wrong kind, random bouts of
every kind at the data's rate, and never. docs/kinds.md quotes its output.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig
from backchannel.sim import Never, Oracle, RandomBouts, SimConfig
from backchannel.sim._truth import deployed_values_many


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dialogs", type=int, default=40)
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    world = SimConfig(kinds=ACTION_KINDS, minutes=args.minutes)
    full = ActionModel(ActionsConfig(actions=ACTION_KINDS))
    policies = {
        "behaviour": None,
        "oracle: 5 kinds": Oracle(model=full, onset=0.4),
        "oracle: laughs only": Oracle(model=ActionModel(ActionsConfig()), onset=0.4),
        "oracle timing, wrong kind": Oracle(model=full, onset=0.4, wrong=True),
        "random bouts of every kind": RandomBouts(model=full, fraction=None),
        "never": Never(),
    }
    started = time.perf_counter()
    values = deployed_values_many(list(policies.values()), config=world, dialogs=args.dialogs, seed=args.seed)
    print(f"{args.dialogs} dialogs of {args.minutes:g} min, {time.perf_counter() - started:.0f} s")
    for name, v in zip(policies, values, strict=True):
        d = v - values[0]
        se = d.std(ddof=1) / np.sqrt(len(d))
        print(f"  {name:28s} {v.mean():6.2f}   vs behaviour {d.mean():+6.2f} ± {se:.2f}")


if __name__ == "__main__":
    main()
