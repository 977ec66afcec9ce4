"""The truth counts what the dataset counts, and the oracle propensity is the world's own."""

from __future__ import annotations

import numpy as np
import pytest

from backchannel.dataset import Dataset, DatasetConfig, build_dataset
from backchannel.sim import SimConfig, World, behavior_laugh_propensity, simulate_corpus, user_events
from backchannel.sim._corpus import dialog_ids, speaker_ids, world_seed
from backchannel.sim._people import session_persons


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[SimConfig, Dataset]:
    root = tmp_path_factory.mktemp("replay")
    config = SimConfig(dialogs=2, sessions=1, minutes=1.0)
    simulate_corpus(root / "c", config=config, seed=5, workers=1)
    build_dataset(root / "c", root / "d", config=DatasetConfig(folds="speaker"), warn=lambda m: None, workers=1)
    return config, Dataset(root / "d")


def test_a_replayed_dialog_counts_the_events_the_dataset_was_built_with(built) -> None:
    config, ds = built
    ids = dialog_ids(config)
    for index, (name, session) in enumerate(ids):
        world = World(config, [session_persons(config, 5, session)], [world_seed(5, index)])
        outs = [world.step() for _ in range(config.n_steps)]
        for t in (t for t in ds.trajectories if t.dialog == name):
            user = speaker_ids(session).index(t.environment)
            replayed = np.array([user_events(o, user, ds.reward_config)[0] for o in outs])
            stored = ds.connection_events(np.arange(t.offset, t.offset + t.length))
            assert stored.sum() >= 3
            np.testing.assert_array_equal(replayed[t.first_step : t.first_step + t.length], stored)


def test_the_reward_counts_the_users_events_not_the_agents(built) -> None:
    _, ds = built
    assert ds.reward_config.whose == "environment"
    events = np.asarray(ds.events)
    laugh = 2  # CE_KINDS order
    agent_laughs = events[:, laugh, 1].sum()
    assert agent_laughs > 0
    assert ds.connection_events(np.arange(len(ds))).sum() == events[:, :, 0].sum()


def test_the_oracle_propensity_is_calibrated_against_the_worlds_own_draws() -> None:
    config = SimConfig(minutes=4.5)
    n = 24
    world = World(config, [session_persons(config, 0, i % 5) for i in range(n)], list(range(n)), log=True)
    laughing = np.array([world.step().laughing[:, 1] for _ in range(config.n_steps)]).T
    world.finish()
    assert world.log is not None
    p, y = [], []
    for i in range(n):
        starts = np.array([s for owner, s, _, _ in world.log.opportunities[i] if owner == 0])
        p.append(behavior_laugh_propensity(config, starts, laughing[i]))
        y.append(laughing[i])
    prob, laughed = np.concatenate(p), np.concatenate(y)
    onsets_possible = (prob > 1e-4) & (prob < 0.5)  # ready steps inside a response window
    assert onsets_possible.sum() > 5000
    for lo, hi in ((0.0, 1e-3), (1e-3, 0.5), (0.5, 0.97), (0.97, 1.0)):
        m = (prob >= lo) & (prob < hi)
        expected, seen = prob[m].sum(), laughed[m].sum()
        assert abs(seen - expected) <= 4 * np.sqrt(expected) + 2, (lo, hi, seen, expected)


def test_without_opportunities_only_the_spontaneous_rate_and_the_laughs_own_length() -> None:
    config = SimConfig()
    actions = np.zeros(400, np.uint8)
    actions[100:148] = 1
    p = behavior_laugh_propensity(config, np.array([], np.int64), actions)
    assert p[:100] == pytest.approx(config.spontaneous_rate * config.step_s)
    assert (p[101:149] > 0.5).all()  # inside the laugh (and at its end, which its length decided): continuation
    gap = config.steps(config.laugh_merge_s)
    # the laugh ends at row 148 (its probability there was the continuation's); rows 148 .. 148 + gap - 1 are
    # the merge gap, where the behaviour never starts a laugh; then the spontaneous rate again
    assert (p[149 : 148 + gap] == 0).all() and p[148 + gap] > 0
