"""The look-ahead reward and the estimators consistent with it: a toy with human laugh bouts and the true propensities.

The agent laughs in bouts; a welcome laugh brings the user's laugh a few steps later, a misplaced
one quietens the user for a second. The reward is the future pace, so r_t depends on the actions
after t: step-wise WIS (paper eq. 6) weights r_t by rho_{0:t} and so estimates "pi until t, the
behaviour after" — biased. The causal estimator weights each event by the actions before it.
"""

from __future__ import annotations

import numpy as np
import pytest

from backchannel.actions import ActionModel, ActionsConfig, Gate, gate_trace
from backchannel.evaluate import spearman
from backchannel.evaluate._ope import OPEConfig, OPEData, causal_wis, step_wis
from backchannel.reward import RewardConfig, event_kernel, pace

H, W, STEP, GAMMA = 20, 60, 0.025, 0.95
MODEL = ActionModel(
    ActionsConfig(lengths="lognormal", median_s=0.2, sigma=0.3, min_gap_s=0.1, max_s=1.0), STEP, base_onset=(0.03,)
)
REWARD = RewardConfig(window_s=W * STEP)


def behavior_onset(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0.5, 0.02, 0.04)  # the behaviour laughs at the wrong moments more often


def simulate(rng, n: int, length: int, switch: int | None = None, target=None):
    """Bout actions from onset probabilities, and the user's events they cause."""
    x = rng.random((n, length))
    acts = np.zeros((n, length), np.uint8)
    probs = np.zeros((n, length))
    events = np.zeros((n, length))
    gate = Gate(MODEL)
    gate.reset(n)
    quiet_until = np.zeros(n, np.int64)
    for t in range(length):
        fn = target if switch is not None and switch <= t < switch + H else behavior_onset
        p = gate.probabilities(fn(x[:, t]))[:, 1]
        probs[:, t] = p
        a = rng.random(n) < p
        onset = a & (gate.current == 0)
        gate.observe(a)
        acts[:, t] = a
        quiet_until = np.where(onset & (x[:, t] <= 0.5), t + 40, quiet_until)
        events[:, t] += rng.random(n) < np.where(t < quiet_until, 0.01, 0.06)
        if t + 4 < length:
            events[onset & (x[:, t] > 0.5), t + 4] += 1
    return x, acts, probs, events


def targets():
    eps = MODEL.config.explore
    out = {}
    for p in (0.0, 0.2, 0.6):
        out[f"welcome-{p}"] = lambda x, p=p: (1 - eps) * np.where(x > 0.5, p, 0.0) + eps * MODEL.base_onset[0]
        out[f"anytime-{p}"] = lambda x, p=p: np.full(len(x), (1 - eps) * p + eps * MODEL.base_onset[0])
    return out


@pytest.fixture(scope="module")
def toy():
    rng = np.random.default_rng(0)
    n, length = 200, 1000
    x, acts, probs, events = simulate(rng, n, length)
    rewards = np.concatenate([pace(e, step_s=STEP, config=REWARD) for e in events])
    lengths = np.full(n, length)
    _, elapsed, silent = gate_trace(acts.reshape(-1), lengths)
    config = OPEConfig(horizon=H, gamma=GAMMA, window=W, window_s=W * STEP, n_bootstrap=0)
    truth, est = [], {"step_wis": [], "causal_wis": []}
    for fn in targets().values():
        pi = MODEL.probabilities(fn(x.reshape(-1)), (elapsed > 0).astype(np.int64), elapsed, silent)[:, 1]
        behavior = np.clip(probs.reshape(-1), 1e-9, 1 - 1e-9)
        data = OPEData.binary(rewards, acts.reshape(-1), pi, behavior, lengths, events=events.reshape(-1))
        est["step_wis"].append(step_wis(data, config).value)
        est["causal_wis"].append(causal_wis(data, config).value)
        # the truth: the behaviour until the window, the target for H steps, the behaviour again
        _, _, _, e = simulate(np.random.default_rng(1), 20000, 200 + H + W, switch=200, target=fn)
        r = np.stack([pace(row, step_s=STEP, config=REWARD) for row in e])
        truth.append(float((r[:, 200 : 200 + H] * GAMMA ** np.arange(H)).sum(axis=1).mean()))
    return np.array(truth), {k: np.array(v) for k, v in est.items()}


def test_the_causal_estimator_ranks_and_values_the_bout_policies(toy) -> None:
    truth, est = toy
    assert truth.max() / truth.min() > 1.3  # the policies really differ
    assert spearman(est["causal_wis"], truth) >= 0.9
    assert np.abs(est["causal_wis"] / truth - 1).max() <= 0.10


def test_step_wis_misses_the_look_ahead(toy) -> None:
    truth, est = toy
    assert np.abs(est["step_wis"] / truth - 1).max() >= 0.2  # it sees only the events before each r_t's window
    assert np.abs(est["step_wis"] - truth).mean() > 3 * np.abs(est["causal_wis"] - truth).mean()


def test_the_event_kernel_is_the_pace_written_over_events() -> None:
    rng = np.random.default_rng(2)
    events = (rng.random(400) < 0.1).astype(float)
    r = pace(events, step_s=STEP, config=REWARD).astype(float)
    c = event_kernel(H, W, GAMMA)
    for s in (0, 17, 250):
        direct = float((r[s : s + H] * GAMMA ** np.arange(H)).sum())
        via_events = float((c * events[s : s + H + W - 1]).sum()) / (W * STEP)
        assert via_events == pytest.approx(direct, rel=1e-6)
