"""The world of several backchannel kinds: the laugh world is untouched, and choosing the kind matters."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig
from backchannel.sim import Oracle, RandomBouts
from backchannel.sim._config import SimConfig
from backchannel.sim._people import session_persons
from backchannel.sim._truth import deployed_values_many
from backchannel.sim._world import NOD, SHAKE, SMILE, VERBAL, World

# sha256 of the laugh world's step outputs below, computed with the code before kinds existed (fe154cb)
LAUGH_WORLD_DIGEST = "cc28c2f5fb488cfb37296250111f82b1313d8fc87c9473a6fa9304371b4d3ca8"


def _run(config: SimConfig, steps: int) -> tuple[str, list]:
    pairs = [session_persons(config, 0, s % 5) for s in range(6)]
    world = World(config, pairs, list(range(6)), controlled=np.array([[False, i % 2 == 0] for i in range(6)]))
    digest = hashlib.sha256()
    rng = np.random.default_rng(3)
    outs = []
    for _ in range(steps):
        out = world.step((rng.random(6) < 0.02).astype(np.int64))
        for f in ("ce", "events", "speaking", "laughing", "backchannel", "cue", "opportunity", "engagement"):
            digest.update(np.ascontiguousarray(getattr(out, f)).tobytes())
        outs.append(out)
    return digest.hexdigest(), outs


def test_the_laugh_world_is_unchanged_number_for_number() -> None:
    digest, outs = _run(SimConfig(), 6000)
    assert digest == LAUGH_WORLD_DIGEST
    assert outs[0].doing is None and outs[0].opening is None


def test_the_world_of_kinds_has_negative_statements_pauses_and_openings_of_every_kind() -> None:
    _, outs = _run(SimConfig(kinds=ACTION_KINDS), 8000)
    cue = np.stack([o.cue for o in outs])
    opening = np.stack([o.opening for o in outs])
    assert (cue < 0).any() and (cue > 0).any()  # negative statements sound the other way round
    assert {NOD, SHAKE, SMILE, VERBAL} <= set(np.unique(opening).tolist())
    # where a negative statement ends, its speaker's head-shake opening begins
    t, row, person = np.nonzero((cue[:-1] < 0) & (cue[1:] >= 0))
    assert len(t) > 5
    assert (opening[t + 1, row, person] == SHAKE).mean() > 0.9


@pytest.mark.slow
def test_choosing_the_kind_matters_to_the_true_value() -> None:
    """Deployed over the same dialogs: the oracle of five kinds beats the laughs-only oracle, which beats
    the recorded behaviour; the oracle that times well but chooses the wrong kind is below the behaviour."""
    world = SimConfig(kinds=ACTION_KINDS, minutes=3)
    full = ActionModel(ActionsConfig(actions=ACTION_KINDS))
    laugh = ActionModel(ActionsConfig(actions=("laugh",)))
    v = deployed_values_many(
        [
            None,
            Oracle(model=full, onset=0.4),
            Oracle(model=laugh, onset=0.4),
            Oracle(model=full, onset=0.4, wrong=True),
            RandomBouts(model=full, fraction=None),
        ],
        config=world,
        dialogs=40,
        seed=2,
    )
    gain = v - v[0]
    se = gain.std(axis=1, ddof=1) / np.sqrt(v.shape[1])
    kinds_over_laughs = v[1] - v[2]  # paired: the same dialogs
    assert kinds_over_laughs.mean() > 2 * kinds_over_laughs.std(ddof=1) / np.sqrt(v.shape[1])
    assert gain[2].mean() > 2 * se[2]  # the laugh oracle beats the behaviour
    assert gain[3].mean() < -2 * se[3]  # the wrong kind is worse than the behaviour


def test_world_codes_name_the_policy_kinds() -> None:
    model = ActionModel(ActionsConfig(actions=("nod", "laugh", "verbal"), priority=("laugh", "verbal", "nod")))
    np.testing.assert_array_equal(model.world_codes, [0, NOD, 1, VERBAL])
    np.testing.assert_array_equal(model.own_codes([0, 1, NOD, SHAKE, VERBAL]), [0, 2, 1, 0, 3])


def test_the_gymnasium_environment_takes_every_kind() -> None:
    from backchannel.sim._env import BackchannelEnv

    env = BackchannelEnv(SimConfig(kinds=ACTION_KINDS), minutes=0.3)
    assert env.action_space.n == 6
    env.reset(seed=0)
    seen = set()
    for t in range(300):
        _, reward, _, _, info = env.step(np.int64(2 if t % 60 < 20 else 0))  # nod in bouts
        seen.add(info["doing"])
        assert np.isfinite(reward)
    assert "nod" in seen
    laugh_env = BackchannelEnv(minutes=0.3)
    assert laugh_env.action_space.n == 2


def test_the_vector_environment_names_what_the_single_one_names_dialog_for_dialog() -> None:
    """One dialog stepped by the vector environment is the single environment's (same seed): the same
    states, rewards, kinds performed and user's openings (of several kinds in one minute)."""
    from backchannel.sim._env import BackchannelEnv, BackchannelVectorEnv

    config = SimConfig(kinds=ACTION_KINDS)
    single, vector = BackchannelEnv(config, minutes=1.0), BackchannelVectorEnv(1, config, minutes=1.0)
    obs, info = single.reset(seed=4)
    obs_v, info_v = vector.reset(seed=4)
    assert info["dialog_seed"] == info_v["dialog_seed"][0]
    np.testing.assert_array_equal(obs, obs_v[0])
    rng = np.random.default_rng(0)
    openings = []
    for _ in range(SimConfig(minutes=1.0).n_steps - 40):
        action = rng.integers(6) if rng.random() < 0.02 else 0
        obs, reward, _, _, info = single.step(np.int64(action))
        obs_v, reward_v, _, _, info_v = vector.step(np.array([action]))
        np.testing.assert_array_equal(obs, obs_v[0])
        assert reward == reward_v[0]
        assert (info["doing"], info["opening"]) == (info_v["doing"][0], info_v["opening"][0])
        openings.append(info["opening"])
    assert len(set(openings) - {"none"}) >= 3, set(openings)
