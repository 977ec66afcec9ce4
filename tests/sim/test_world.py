"""The simulated world: its config, its statistics against the targets, and that actions and memory matter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backchannel import ParameterError
from backchannel.sim import (
    Estimate,
    Never,
    Oracle,
    RandomBouts,
    RestrictedOracle,
    SimConfig,
    World,
    deployed_values_many,
    window_values,
)
from backchannel.sim._people import session_persons


@pytest.mark.parametrize(
    "change,message",
    [
        ({"turn_log_median_s": -1.0}, "turn_log_median_s=-1.0 must be >= 0"),
        ({"opportunity_s": -0.5}, "opportunity_s=-0.5 must be >= 0"),
        ({"hit_prob": 1.5}, "hit_prob=1.5 must be a probability"),
        ({"switch_prob": 2.0}, "switch_prob=2.0 must be a probability"),
        ({"persons_per_session": 1}, "persons_per_session=1 must be 2"),
        ({"sessions": 0}, "sessions=0 and dialogs=151 must be >= 1"),
        ({"engagement_low": 0.8, "engagement_high": 0.2}, "engagement_low=0.8"),
    ],
)
def test_impossible_configs_name_the_field(change, message: str) -> None:
    with pytest.raises(ParameterError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SimConfig(**change)


def test_config_round_trip() -> None:
    c = SimConfig(minutes=2.0, hit_prob=0.4)
    assert SimConfig.from_dict(c.to_dict()) == c


@pytest.fixture(scope="module")
def recorded() -> dict[str, np.ndarray | float | list]:
    """24 recorded dialogs of the default world (dynamics only)."""
    c = SimConfig()
    n = 24
    world = World(c, [session_persons(c, 0, i % c.sessions) for i in range(n)], list(range(n)), log=True)
    laugh = np.zeros((c.n_steps, n, 2), bool)
    for k in range(c.n_steps):
        laugh[k] = world.step().laughing
    world.finish()
    assert world.log is not None
    return {"config": c, "laugh": laugh, "log": world.log, "n": n}


def test_recorded_statistics_hit_the_targets(recorded) -> None:
    c, log, n = recorded["config"], recorded["log"], recorded["n"]
    assert 0.010 <= recorded["laugh"].mean() <= 0.020  # the paper's 1.5 % of steps laugh
    ce = np.array(log.ce)
    pace = ce.sum() / (n * c.n_steps * c.step_s)
    assert 0.20 <= pace <= 0.40  # both persons' events: about 0.3 per second in the tuned world
    turns = np.array([(b - a) * c.step_s for row in log.events for _, kind, a, b in row if kind == "utterance"])
    assert 1.5 <= np.median(turns) <= 4.0 and np.percentile(turns, 95) > 2 * np.median(turns)  # log-normal-ish
    values = np.concatenate([window_values(np.array(r), config=c) for r in log.ce])
    assert 15 <= values.mean() <= 30  # the paper's batch value is 21.47


def test_humour_cue_comes_before_the_opportunity(recorded) -> None:
    """The cue fills the first part of a humorous turn; the opportunity opens > 1 s after it ends."""
    c, log = recorded["config"], recorded["log"]
    gaps = []
    for row, opps in zip(log.cue, log.opportunities, strict=True):
        cue = np.array(row)
        for owner, start, _, _ in opps:
            full = np.flatnonzero(cue[:start, owner] >= 0.999)
            if len(full):
                gaps.append((start - full[-1]) * c.step_s)
    assert len(gaps) > 50 and min(gaps) > 1.0


@pytest.fixture(scope="module")
def policy_values() -> dict[str, np.ndarray]:
    c = SimConfig()
    policies = {
        "never": Never(),
        "recorded": None,
        "random": RandomBouts(c),
        "oracle": Oracle(c),
        "restricted": RestrictedOracle(c),
    }
    return {name: deployed_values_many([p], config=c, dialogs=60, seed=1)[0] for name, p in policies.items()}


@pytest.mark.parametrize(
    "better,worse",
    [("oracle", "restricted"), ("restricted", "recorded"), ("recorded", "random"), ("recorded", "never")],
)
def test_actions_and_memory_matter(policy_values, better: str, worse: str) -> None:
    """4 > 5 > 2 > 3 and 1: the gap (paired over the same 60 dialogs) exceeds its 95 % interval."""
    gap = Estimate.of(policy_values[better] - policy_values[worse])
    assert gap.low > 0, f"{better} - {worse} = {gap}"


def test_random_policy_laughs_at_the_requested_rate() -> None:
    c = dataclasses.replace(SimConfig(), minutes=3.0)
    policy = RandomBouts(c, fraction=0.015, seed=3)
    n = 16
    policy.reset(n)
    from backchannel.sim import PolicyView
    from backchannel.sim._policies import draw_actions

    world = World(c, [session_persons(c, 0, 0)] * n, list(range(n)), controlled=np.tile([False, True], (n, 1)))
    out = world.step(np.zeros(n))
    laughed = []
    rng = np.random.default_rng(0)
    for _ in range(c.n_steps):
        view = PolicyView(None, out, np.zeros(n, np.int64), world.t.copy())
        out = world.step(draw_actions(policy, view, rng.random(n)))
        laughed.append(out.laughing[:, 1])
    assert 0.010 <= np.mean(laughed) <= 0.020
