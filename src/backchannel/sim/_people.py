"""The simulated persons: two per session, each with a voice and a personality baseline."""

from __future__ import annotations

import numpy as np

from backchannel.sim._config import SimConfig
from backchannel.sim._world import PersonParams

__all__ = ["session_persons"]


def session_persons(config: SimConfig, seed: int, session: int) -> tuple[PersonParams, PersonParams]:
    """The two persons of a session (a higher and a lower voice), the same for every dialog of it."""
    rng = np.random.default_rng([seed, 1, session])
    high = PersonParams(
        f0=float(rng.uniform(180, 235)),
        formants=(float(rng.uniform(650, 800)), float(rng.uniform(1150, 1400)), float(rng.uniform(2600, 2950))),
        baseline=float(rng.uniform(config.engagement_low, config.engagement_high)),
        talkativeness=float(rng.uniform(0.85, 1.15)),
    )
    low = PersonParams(
        f0=float(rng.uniform(95, 135)),
        formants=(float(rng.uniform(550, 700)), float(rng.uniform(1000, 1250)), float(rng.uniform(2350, 2700))),
        baseline=float(rng.uniform(config.engagement_low, config.engagement_high)),
        talkativeness=float(rng.uniform(0.85, 1.15)),
    )
    return high, low
