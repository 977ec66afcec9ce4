"""The action model: a greedy policy's laughs have the configured lengths and gaps; the gate equals its trace."""

from __future__ import annotations

import numpy as np
import pytest

from backchannel import ParameterError
from backchannel.actions import ActionModel, ActionsConfig, Gate, bouts, gate_trace


def run_gate(model: ActionModel, onset: np.ndarray, seed: int = 0) -> np.ndarray:
    """Act with the gate for len(onset) steps on each of the rows; (rows, steps) laughing."""
    rng = np.random.default_rng(seed)
    gate = Gate(model)
    rows, steps = onset.shape
    gate.reset(rows)
    out = np.zeros((rows, steps), bool)
    for t in range(steps):
        a = rng.random(rows) < gate.probabilities(onset[:, t])[:, 1]
        gate.observe(a)
        out[:, t] = a
    return out


def test_a_greedy_policy_laughs_with_the_configured_lengths_and_gaps() -> None:
    model = ActionModel(ActionsConfig(lengths="lognormal", median_s=1.2, sigma=0.35, min_gap_s=0.75))
    laughing = run_gate(model, np.ones((200, 4000)))  # it wants to laugh at every step
    runs = bouts(laughing.reshape(-1), np.full(200, 4000))
    # lengths: the configured distribution (median 1.2 s = 48 steps)
    assert np.median(runs) == pytest.approx(48, abs=2)
    assert np.mean(runs) == pytest.approx(model.lengths[0].mean, rel=0.03)
    # gaps: exactly the minimum gap (30 steps), since it starts again as soon as it may
    x = laughing[0].astype(np.int8)
    d = np.diff(x)
    ends, starts = np.flatnonzero(d == -1) + 1, np.flatnonzero(d == 1) + 1
    gaps = starts[starts > ends[0]][: len(ends) - 1] - ends[: len(starts[starts > ends[0]][: len(ends) - 1])]
    assert gaps.min() == model.gaps[0] == 30 and gaps.max() == 30


def test_a_policy_that_never_chooses_laughs_only_by_exploration() -> None:
    model = ActionModel(base_onset=(0.001,))
    laughing = run_gate(model, np.full((100, 4000), model.target_onset(np.zeros(1))[0, 0]))
    starts = bouts(laughing.reshape(-1), np.full(100, 4000))
    assert len(starts) / (100 * 4000) == pytest.approx(0.05 * 0.001, rel=0.35)  # eps x the data's onset rate


def test_the_trace_of_logged_actions_is_the_gate_state() -> None:
    model = ActionModel()
    laughing = run_gate(model, np.full((3, 3000), 0.01), seed=4)
    _, elapsed, silent = gate_trace(laughing.reshape(-1), np.full(3, 3000))
    gate = Gate(model)
    gate.reset(3)
    for t in range(3000):
        assert (gate.elapsed == elapsed.reshape(3, -1)[:, t]).all()
        assert (np.minimum(gate.silent, 10**6) == np.minimum(silent.reshape(3, -1)[:, t], 10**6)).all()
        gate.observe(laughing[:, t])


def test_fitted_lengths_and_onset_rate_follow_the_data() -> None:
    actions = np.zeros(10_000, np.uint8)
    for start in range(100, 10_000, 500):
        actions[start : start + 40] = 1  # 20 laughs of 40 steps
    model = ActionModel.fit(actions, np.array([10_000]), config=ActionsConfig(prior_laughs=0.5))
    assert model.lengths[0].pmf.argmax() == 40
    ready = 10_000 - 20 * (40 + model.gaps[0])
    assert model.base_onset[0] == pytest.approx(20 / ready, rel=0.05)
    assert ActionModel.from_dict(model.to_dict()).to_dict() == model.to_dict()


@pytest.mark.parametrize(
    "field,value", [("model", "flicker"), ("min_gap_s", -1.0), ("explore", 0.0), ("median_s", 0.0)]
)
def test_bad_config_fields_are_named(field: str, value: object) -> None:
    with pytest.raises(ParameterError, match=f"ActionsConfig.{field}"):
        ActionsConfig(**{field: value})  # type: ignore[arg-type]


def test_realised_laughs_follow_the_gate() -> None:
    """The compiled act loop (how often a policy would laugh offline) obeys the same gate as Gate."""
    model = ActionModel(ActionsConfig(lengths="lognormal", median_s=1.2, sigma=0.35, min_gap_s=0.75))
    laughing = model.realised(np.ones(200 * 2000), np.full(200, 2000), seed=1) > 0
    runs = bouts(laughing, np.full(200, 2000))
    assert np.mean(runs) == pytest.approx(model.lengths[0].mean, rel=0.05)
    _, elapsed, silent = gate_trace(laughing, np.full(200, 2000))
    starts = laughing & (elapsed == 0)
    assert (silent[starts] >= model.gaps[0]).all() and (silent[starts][silent[starts] < 10**6] == model.gaps[0]).all()
