"""Both ground truths against plain references: one dialog, one rollout at a time, stepping ``World`` by hand.

The truth runs every policy's rollouts as shared, forked rows of one vectorised world; the references
below follow the documented recipe literally (the recording, a copy at the warm-up, the recorded
actions, the fresh randomness of each rollout, the policy's draws, the behaviour again), so the two
agree only if the sharing changes nothing.
"""

from __future__ import annotations

import numpy as np
import pytest

from backchannel.sim import (
    Oracle,
    PolicyView,
    RandomBouts,
    SimConfig,
    World,
    branch_values_many,
    deployed_values_many,
    dialog_ids,
    reward_of,
    user_events,
    window_values,
)
from backchannel.sim._corpus import world_seed
from backchannel.sim._people import session_persons
from backchannel.sim._policies import draw_actions

C = SimConfig(dialogs=3, sessions=3, minutes=0.5)
SEED, HORIZON, WARM_UP, ROLLOUTS = 4, 100, 40, 2
STARTS = np.array([300, 700])


def _policies() -> list[object]:
    return [Oracle(C, onset=0.5), RandomBouts(C, fraction=0.2)]


def _view(hidden: object, world: World) -> PolicyView:
    return PolicyView(None, hidden, np.array([0]), world.t.copy())  # type: ignore[arg-type]


def _return(ce: list[int], t: int) -> float:
    """sum_k 0.99^k pace(t + k) over the horizon, the pace the events in [t + k, t + k + window), cut at the end."""
    window, reward = reward_of(C, None).window_steps(C.step_s), reward_of(C, None).window_s
    ce = ce[: C.n_steps]
    return sum(0.99**k * sum(ce[t + k : t + k + window]) / reward for k in range(min(HORIZON, C.n_steps - t)))


def _recording(dialog: int) -> tuple[list[int], list[int], dict[int, World]]:
    """The recorded dialog's counted user events and agent actions per step, and copies at the warm-ups."""
    pair = session_persons(C, SEED, dialog_ids(C)[dialog][1])
    recorder = World(C, [pair], [world_seed(SEED, dialog)])
    ce, actions, copies = [], [], {}
    for k in range(C.n_steps):
        if k in set((STARTS - WARM_UP).tolist()):
            copies[k] = recorder.copy_rows([0])
        out = recorder.step()
        ce.append(int(user_events(out, 0, reward_of(C, None))[0]))
        actions.append(int(out.laughing[0, 1]))
    return ce, actions, copies


def _branch_reference(policy: object, dialog: int) -> tuple[np.ndarray, np.ndarray]:
    """(starts, rollouts) values and (starts,) recorded values of one dialog, one rollout after another."""
    ce, actions, copies = _recording(dialog)
    draws = np.random.default_rng([SEED, 6, dialog, 1]).random((HORIZON, len(STARTS) * ROLLOUTS))
    span = WARM_UP + HORIZON + reward_of(C, None).window_steps(C.step_s)
    values = np.zeros((len(STARTS), ROLLOUTS))
    for i, s in enumerate(STARTS):
        for k in range(ROLLOUTS):
            world = copies[s - WARM_UP].copy_rows([0])
            world.controlled[0, 1] = True
            policy.reset(1)  # type: ignore[attr-defined]
            future, hidden = list(ce[: s - WARM_UP]), None
            for j in range(span):
                if j == WARM_UP:
                    world.reseed(np.array([0]), [np.random.SeedSequence([SEED, 5, dialog, int(s), k])])
                if j < WARM_UP:
                    action = actions[min(int(world.t[0]), C.n_steps - 1)]
                    if hidden is not None:
                        policy(_view(hidden, world))  # type: ignore[operator]
                elif j < WARM_UP + HORIZON:
                    u = draws[j - WARM_UP, i * ROLLOUTS + k : i * ROLLOUTS + k + 1]
                    action = int(draw_actions(policy, _view(hidden, world), u)[0])  # type: ignore[arg-type]
                else:
                    if j == WARM_UP + HORIZON:
                        world.release(1)
                    action = 0
                hidden = world.step(np.array([action]))
                future.append(int(user_events(hidden, 0, reward_of(C, None))[0]))
            values[i, k] = _return(future, int(s))
    recorded = np.array([_return(ce, int(s)) for s in STARTS])
    return values, recorded


@pytest.mark.parametrize("which", [0, 1])
def test_branch_truth_equals_rollouts_stepped_one_by_one(which: int) -> None:
    truth = branch_values_many(
        _policies(),
        config=C,
        seed=SEED,
        dialogs=[2, 0],
        starts=[STARTS, STARTS],
        rollouts=ROLLOUTS,
        horizon=HORIZON,
        warm_up=WARM_UP,
    )[which]
    for dialog, result in zip([2, 0], truth, strict=True):
        values, recorded = _branch_reference(_policies()[which], dialog)
        np.testing.assert_array_equal(result.starts, STARTS)
        np.testing.assert_allclose(result.values, values, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(result.recorded, recorded, rtol=1e-12, atol=1e-12)
    assert np.ptp(truth[0].values) > 0  # the rollouts differ: their randomness is their own


def test_deployed_truth_equals_dialogs_stepped_one_by_one() -> None:
    dialogs = 2
    truth = deployed_values_many([None, *_policies()], config=C, dialogs=dialogs, seed=SEED, horizon=HORIZON)
    for row, policy in zip(truth, [None, *_policies()], strict=True):
        draws = np.random.default_rng([SEED, 8]).random((C.n_steps - 1, dialogs))
        for i in range(dialogs):
            pair = session_persons(C, SEED, i % C.sessions)
            controlled = np.array([[False, policy is not None]])
            world = World(C, [pair], [np.random.SeedSequence([SEED, 7, i])], controlled=controlled)
            if policy is not None:
                policy.reset(1)  # type: ignore[attr-defined]
            hidden = world.step(np.zeros(1, np.int64))
            ce = [int(user_events(hidden, 0, reward_of(C, None))[0])]
            for k in range(1, C.n_steps):
                action = np.zeros(1, np.int64)
                if policy is not None:
                    action = draw_actions(policy, _view(hidden, world), draws[k - 1, i : i + 1])  # type: ignore[arg-type]
                hidden = world.step(action)
                ce.append(int(user_events(hidden, 0, reward_of(C, None))[0]))
            assert row[i] == window_values(np.array(ce), config=C, horizon=HORIZON).mean()
    assert not np.array_equal(truth[0], truth[1])  # the oracle acts
