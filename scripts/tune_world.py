"""How the simulated world's defaults were set: deployed values of reference policies under candidate parameters.

With the user's connection events as the reward, the world must make *timing* matter enough for its
truth to referee off-policy evaluation: the oracle (which sees the user's opportunities) clearly above
the recorded behaviour, never laughing and random bouts at the data's rate below it, while about
1.5 % of the recorded steps laugh. Each argument is a Python list of ``SimConfig`` overrides:

    python scripts/tune_world.py '[{"hit_gain": 0.5}, {"humor_prob": 0.25, "hit_prob": 0.3}]'

prints, per candidate, the recorded laugh fraction and each policy's mean deployed value over 40
dialogs (and its ratio to the recorded behaviour's). The defaults in ``SimConfig`` are the third
candidate of the measurement in the closing note of the off-policy issue.
"""

from __future__ import annotations

import ast
import dataclasses
import sys

import numpy as np

from backchannel.sim import Never, Oracle, RandomBouts, SimConfig, World, deployed_values_many
from backchannel.sim._people import session_persons


def measure(**overrides: float) -> None:
    c = dataclasses.replace(SimConfig(), **overrides)
    n = 16
    world = World(c, [session_persons(c, 0, i % c.sessions) for i in range(n)], list(range(n)))
    laugh = np.array([world.step().laughing for _ in range(c.n_steps)])
    policies = {
        "never": Never(),
        "recorded": None,
        "random": RandomBouts(c, fraction=float(laugh.mean())),
        "oracle": Oracle(c),
    }
    values = deployed_values_many(list(policies.values()), config=c, dialogs=40, seed=1).mean(axis=1)
    recorded = values[1]
    ratios = " ".join(f"{k} {v:.2f} ({v / recorded:.2f}x)" for k, v in zip(policies, values, strict=True))
    print(overrides, f"laughing {laugh.mean():.4f}", ratios, flush=True)


if __name__ == "__main__":
    for candidate in ast.literal_eval(sys.argv[1]) if len(sys.argv) > 1 else [{}]:
        measure(**candidate)
