"""The simulator's policies: laughs are the one-kind case (drawn where u < P(laugh)), references through the gate."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig
from backchannel.sim import CallablePolicy, Never, PolicyView, RandomBouts, SimConfig
from backchannel.sim._policies import as_policy, draw_actions


class _LaughShaped:
    """A policy written the laugh way: P(laugh) (N,) per call, no world codes."""

    needs_observation = False

    def reset(self, n: int) -> None:
        self.n = n

    def __call__(self, view: Any) -> np.ndarray:
        return np.linspace(0.0, 1.0, len(view.user))


def _view(n: int) -> PolicyView:
    return PolicyView(np.zeros((n, 209), np.float32), None, np.zeros(n, np.int64), np.zeros(n, np.int64))  # type: ignore[arg-type]


def test_a_laugh_policy_is_the_one_kind_policy_drawn_where_u_is_below_its_probability() -> None:
    n = 200
    u = np.random.default_rng(0).random(n)
    policy = as_policy(_LaughShaped())
    assert isinstance(policy, CallablePolicy) and policy.world_codes.tolist() == [0, 1]
    policy.reset(n)
    p = policy(_view(n))
    np.testing.assert_allclose(p[:, 1], np.linspace(0.0, 1.0, n))
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    np.testing.assert_array_equal(draw_actions(policy, _view(n), u), (u < np.linspace(0.0, 1.0, n)).astype(int))
    plain = as_policy(lambda obs: np.full(len(obs), 0.5))
    assert plain is not None and plain.needs_observation
    np.testing.assert_array_equal(draw_actions(plain, _view(n), u), (u < 0.5).astype(int))


def test_never_and_a_general_policy_keep_their_world_codes() -> None:
    model = ActionModel(ActionsConfig(actions=("nod", "laugh")))
    never = Never(model)
    assert as_policy(never) is never and never.world_codes.tolist() == [0, ACTION_KINDS.index("nod") + 1, 1]
    never.reset(3)
    np.testing.assert_array_equal(draw_actions(never, _view(3), np.array([0.0, 0.5, 0.999])), [0, 0, 0])


@pytest.mark.parametrize("fraction", [0.015, 0.2])
def test_random_bouts_of_one_kind_start_at_the_closed_form_rate(fraction: float) -> None:
    c = SimConfig()
    policy = RandomBouts(c, fraction=fraction)
    pmf = policy.model.lengths[0].pmf
    mean = float(np.dot(np.arange(len(pmf)), pmf))
    gap = round(c.laugh_merge_s / c.step_s)
    assert policy.rate == pytest.approx(1.0 / max(1.0, mean * (1 - fraction) / fraction - gap), rel=1e-12)
    data = RandomBouts(
        c, fraction=None, model=ActionModel(ActionsConfig(actions=("laugh", "nod")), base_onset=(0.01, 0.02))
    )
    assert data.rates.tolist() == [0.01, 0.02]
