"""The off-policy estimators: eq. 6 by hand, a brute-force twin, DR's unbiasedness, log space, bootstrap, errors."""

from __future__ import annotations

import dataclasses
import json
import math

import mpmath
import numpy as np
import pytest

from backchannel.errors import ParameterError
from backchannel.evaluate import _ope, _ope_kernels
from backchannel.evaluate._ope import (
    ESTIMATORS,
    OPEConfig,
    OPEData,
    behavior_value,
    per_decision_dr,
    per_decision_is,
    step_wis,
    trajectory_wis,
    weighted_dr,
)


def random_data(rng: np.random.Generator, lengths: list[int], *, zeros: bool = False) -> OPEData:
    n = sum(lengths)
    target = rng.uniform(0, 1, n)
    if zeros:  # the target policy cannot take some logged actions: rho = 0 from there on
        target[rng.random(n) < 0.04] = 0.0
        target[rng.random(n) < 0.04] = 1.0
    return OPEData.binary(
        rewards=rng.normal(0.3, 1.0, n),
        actions=rng.integers(0, 2, n),
        p_target=target,
        p_behavior=rng.uniform(0.1, 0.9, n),
        lengths=np.array(lengths),
        q_hat=rng.normal(0, 1, (n, 2)),
    )


def random_kinds(rng: np.random.Generator, lengths: list[int], kinds: int, *, zeros: bool = False) -> OPEData:
    """Rows of kinds + 1 actions: Dirichlet target policies, a behaviour giving each logged action 0.05-0.9."""
    n = sum(lengths)
    probs = rng.dirichlet(np.ones(kinds + 1), size=n)
    if zeros:  # some actions the target never takes
        probs[rng.random((n, kinds + 1)) < 0.1] = 0.0
        probs[probs.sum(axis=1) == 0, 0] = 1.0
        probs /= probs.sum(axis=1, keepdims=True)
    actions = rng.integers(0, kinds + 1, n)
    return OPEData(
        rewards=rng.normal(0.3, 1.0, n),
        target_taken=probs[np.arange(n), actions],
        behavior_taken=rng.uniform(0.05, 0.9, n),
        lengths=np.array(lengths),
        actions=actions,
        target_probs=probs,
        q_hat=rng.normal(0, 1, (n, kinds + 1)),
    )


def brute_force(data: OPEData, horizon: int, gamma: float, partial: str) -> dict[str, float]:
    """Every estimator window by window with plain products of ratios (an independent implementation)."""
    assert data.actions is not None and data.target_probs is not None and data.q_hat is not None
    rows = np.arange(data.n_steps)
    ratio = data.target_probs[rows, data.actions] / data.behavior_taken
    q = data.q_hat
    taken = q[rows, data.actions]
    v_hat = np.array(
        [sum(p * x for p, x in zip(pi, qs, strict=True)) for pi, qs in zip(data.target_probs, q, strict=True)]
    )
    windows = []  # each window as its rows
    first = 0
    for length in data.lengths:
        last_start = length - 1 if partial == "truncate" else length - horizon
        for s in range(last_start + 1):
            windows.append(np.arange(first + s, first + min(s + horizon, length)))
        first += length
    out = dict.fromkeys(["step_wis", "trajectory_wis", "per_decision_is", "weighted_dr", "per_decision_dr"], 0.0)
    out["behavior_value"] = 0.0
    ess = []

    def normalised(weights: list[float], xs: list[float]) -> float:
        total = sum(weights)
        return sum(w * x for w, x in zip(weights, xs, strict=True)) / total if total > 0 else 0.0

    for t in range(horizon):
        alive = [w for w in windows if len(w) > t]
        if not alive:
            break
        rho = [float(np.prod(ratio[w[: t + 1]])) for w in alive]
        rho_before = [float(np.prod(ratio[w[:t]])) for w in alive]  # empty product at t = 0: 1
        rho_final = [float(np.prod(ratio[w])) for w in alive]
        r = [float(data.rewards[w[t]]) for w in alive]
        residual = [float(data.rewards[w[t]] - taken[w[t]]) for w in alive]
        v = [float(v_hat[w[t]]) for w in alive]
        n_t = len(alive)
        g = gamma**t
        out["step_wis"] += g * normalised(rho, r)
        out["trajectory_wis"] += g * normalised(rho_final, r)
        out["per_decision_is"] += g * sum(p * x for p, x in zip(rho, r, strict=True)) / n_t
        out["weighted_dr"] += g * (normalised(rho, residual) + normalised(rho_before, v))
        out["per_decision_dr"] += (
            g * sum(p * x + pb * y for p, x, pb, y in zip(rho, residual, rho_before, v, strict=True)) / n_t
        )
        out["behavior_value"] += g * sum(r) / n_t
        ess.append(sum(rho) ** 2 / sum(p * p for p in rho) if any(rho) else 0.0)
    out["ess_last"] = ess[-1]
    out["ess_min"] = min(ess)
    out["n_windows"] = len(windows)
    return out


def test_step_wis_by_hand():
    # One trajectory of 3 steps, H = 2: windows start at steps 0 and 1. Ratios pi/pi_b:
    # laugh 0.75 / 0.5 = 1.5, no laugh 0.25 / 0.5 = 0.5, so steps (a = 1, 0, 1) give 1.5, 0.5, 1.5.
    # Window 0: rho = 1.5, 0.75 on rewards 1, 2.  Window 1: rho = 0.5, 0.75 on rewards 2, 3.
    # t = 0: (1.5 * 1 + 0.5 * 2) / 2 = 1.25;  t = 1: (0.75 * 2 + 0.75 * 3) / 1.5 = 2.5
    # V = 1.25 + 0.5 * 2.5 = 2.5
    data = OPEData.binary(
        rewards=np.array([1.0, 2.0, 3.0]),
        actions=np.array([1, 0, 1]),
        p_target=np.full(3, 0.75),
        p_behavior=np.full(3, 0.5),
        lengths=np.array([3]),
    )
    result = step_wis(data, OPEConfig(horizon=2, gamma=0.5, n_bootstrap=0))
    assert result.value == pytest.approx(2.5, rel=1e-14)
    assert result.n_windows == 2
    assert result.ess_last == pytest.approx(2.0)  # equal weights 0.75, 0.75
    assert result.ess_min == pytest.approx(4 / 2.5)  # (1.5 + 0.5)^2 / (1.5^2 + 0.5^2)


def test_on_policy_equals_the_data_average(rng):
    lengths = [300, 520, 260]
    n = sum(lengths)
    behavior = rng.uniform(0.01, 0.2, n)
    data = OPEData.binary(
        rewards=rng.uniform(0.1, 0.4, n),
        actions=(rng.random(n) < behavior).astype(int),
        p_target=behavior,
        p_behavior=behavior,
        lengths=np.array(lengths),
    )
    config = OPEConfig(horizon=50, gamma=0.99, n_bootstrap=0)
    discount = 0.99 ** np.arange(50)
    returns = np.concatenate(
        [
            np.lib.stride_tricks.sliding_window_view(r, 50) @ discount
            for r in np.split(data.rewards, np.cumsum(lengths)[:-1])
        ]
    )
    for estimate in (step_wis, trajectory_wis, per_decision_is, behavior_value):
        result = estimate(data, config)
        assert result.value == pytest.approx(returns.mean(), rel=1e-12), result.estimator
        assert result.n_windows == returns.size
        assert result.ess_last == pytest.approx(returns.size, rel=1e-12)  # ESS = n when pi = pi_b
        assert result.ess_min == pytest.approx(returns.size, rel=1e-12)


@pytest.mark.parametrize("kinds", [1, 3])
@pytest.mark.parametrize("partial", ["drop", "truncate"])
def test_agrees_with_brute_force(rng, partial, kinds):
    lengths = [23, 5, 40, 11, 1, 17, 9]
    data = random_data(rng, lengths, zeros=True) if kinds == 1 else random_kinds(rng, lengths, kinds, zeros=True)
    config = OPEConfig(horizon=9, gamma=0.9, partial_windows=partial, n_bootstrap=0)
    expected = brute_force(data, 9, 0.9, partial)
    for name, estimate in ESTIMATORS.items():
        if name.startswith("causal"):  # checked against their own brute force below
            continue
        result = estimate(data, config)
        assert result.estimator == name
        assert result.value == pytest.approx(expected[name], rel=1e-11, abs=1e-12), name
        assert result.n_windows == expected["n_windows"]
    result = step_wis(data, config)
    assert result.ess_last == pytest.approx(expected["ess_last"], rel=1e-11)
    assert result.ess_min == pytest.approx(expected["ess_min"], rel=1e-11)


def test_doubly_robust_reduces_to_importance_sampling_without_a_model(rng):
    data = random_data(rng, [60, 45])
    data = dataclasses.replace(data, q_hat=np.zeros((105, 2)))
    config = OPEConfig(horizon=12, n_bootstrap=0)
    assert weighted_dr(data, config).value == pytest.approx(step_wis(data, config).value, rel=1e-13)
    assert per_decision_dr(data, config).value == pytest.approx(per_decision_is(data, config).value, rel=1e-13)


class TinyMDP:
    """3 states, laugh or not; stochastic transitions, rewards by (s, a). Episodes are exactly one window."""

    def __init__(self, rng: np.random.Generator, horizon: int = 6, gamma: float = 0.9):
        self.horizon, self.gamma = horizon, gamma
        self.next = rng.dirichlet(np.ones(3), size=(3, 2))  # P(s' | s, a)
        self.reward = rng.uniform(0, 1, (3, 2))
        self.start = np.array([0.5, 0.3, 0.2])
        self.behavior = np.array([0.2, 0.5, 0.7])  # pi_b(laugh | s)
        self.target = np.array([0.8, 0.1, 0.4])  # pi(laugh | s)

    def q_values(self) -> np.ndarray:
        """Q_h(s, a) of the target policy with h steps to go, h = 0..H: (H + 1, 3, 2)."""
        pi = np.stack([1 - self.target, self.target], axis=1)
        q = np.zeros((self.horizon + 1, 3, 2))
        for h in range(1, self.horizon + 1):
            v_next = (pi * q[h - 1]).sum(axis=1)
            q[h] = self.reward + self.gamma * self.next @ v_next
        return q

    def true_value(self) -> float:
        pi = np.stack([1 - self.target, self.target], axis=1)
        return float(self.start @ (pi * self.q_values()[self.horizon]).sum(axis=1))

    def sample(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """n episodes under pi_b: states, actions, rewards, each (n, H)."""
        states = np.zeros((n, self.horizon), np.int64)
        actions = np.zeros((n, self.horizon), np.int64)
        s = rng.choice(3, size=n, p=self.start)
        for t in range(self.horizon):
            states[:, t] = s
            actions[:, t] = rng.random(n) < self.behavior[s]
            cumulative = self.next[s, actions[:, t]].cumsum(axis=1)
            s = np.minimum((rng.random(n)[:, None] > cumulative).sum(axis=1), 2)
        return states, actions, self.reward[states, actions]


def test_per_decision_dr_is_unbiased_on_a_small_mdp(rng):
    mdp = TinyMDP(rng)
    truth = mdp.true_value()
    h = mdp.horizon
    config = OPEConfig(horizon=h, gamma=mdp.gamma, n_bootstrap=0)
    wrong_q = rng.normal(2.0, 1.0, (3, 2))  # an arbitrary, wrong model
    true_q = mdp.q_values()[h - np.arange(h)]  # (H, 3, 2): step t has H - t steps to go
    estimates: dict[str, list[float]] = {"wrong": [], "true": [], "pdis": []}
    n, datasets = 50, 400
    for _ in range(datasets):
        states, actions, rewards = mdp.sample(rng, n)
        base = OPEData.binary(
            rewards=rewards.ravel(),
            actions=actions.ravel(),
            p_target=mdp.target[states].ravel(),
            p_behavior=mdp.behavior[states].ravel(),
            lengths=np.full(n, h),
            q_hat=wrong_q[states].reshape(-1, 2),
        )
        estimates["wrong"].append(per_decision_dr(base, config).value)
        exact = dataclasses.replace(base, q_hat=true_q[np.arange(h), states].reshape(-1, 2))
        estimates["true"].append(per_decision_dr(exact, config).value)
        estimates["pdis"].append(per_decision_is(base, config).value)
    for name in ("wrong", "true", "pdis"):
        values = np.array(estimates[name])
        standard_error = values.std(ddof=1) / math.sqrt(datasets)
        assert abs(values.mean() - truth) < 4 * standard_error, name
    # With the true Q only the transitions' randomness is left: far below importance sampling's.
    assert np.std(estimates["true"]) < 0.5 * np.std(estimates["pdis"])


def test_log_space_survives_what_a_direct_product_cannot(rng):
    # 2,000 steps at the paper's odds, pi_b(laugh) = 0.015. First half: the data laugh 90% of the
    # time and the target laughs at 0.95 (a ratio of 63 a laugh: rho reaches e^700 and beyond);
    # second half: no laughs where the target laughs at 0.99 (0.01 / 0.985 a step: rho < 1e-400).
    # The direct products of ratios leave float64 both ways.
    n, h, gamma = 2000, 200, 0.99
    first = np.arange(n) < n // 2
    behavior = np.full(n, 0.015)
    actions = np.where(first, rng.random(n) < 0.9, 0).astype(int)
    target = np.where(first, 0.95, 0.99)
    rewards = rng.uniform(0.1, 0.4, n)
    data = OPEData.binary(rewards=rewards, actions=actions, p_target=target, p_behavior=behavior, lengths=np.array([n]))
    ratio = np.where(actions == 1, target / behavior, (1 - target) / (1 - behavior))
    windows = np.lib.stride_tricks.sliding_window_view(ratio, h)
    with np.errstate(over="ignore", under="ignore"):
        direct = np.cumprod(windows, axis=1)
    assert np.isinf(direct).any() and (direct == 0).any()  # the naive estimate is not computable

    result = step_wis(data, OPEConfig(horizon=h, gamma=gamma, n_bootstrap=0))
    assert np.isfinite(result.value)

    # Reference: exact products in mpmath (prefix products, rho_t(s) = P[s + t + 1] / P[s]).
    mpmath.mp.dps = 40
    prefix = [mpmath.mpf(1)]
    for x in ratio:
        prefix.append(prefix[-1] * mpmath.mpf(float(x)))
    starts = n - h + 1
    expected = mpmath.mpf(0)
    for t in range(h):
        rho = [prefix[s + t + 1] / prefix[s] for s in range(starts)]
        numerator = mpmath.fsum(p * mpmath.mpf(float(rewards[s + t])) for s, p in enumerate(rho))
        expected += mpmath.mpf(gamma) ** t * numerator / mpmath.fsum(rho)
    assert result.value == pytest.approx(float(expected), rel=1e-11)


def test_fast_exponential_matches_math_exp():
    y = np.concatenate([-np.geomspace(1e-300, 708, 200_000), [0.0, -0.3465735902799727, -707.9, -709.0, -np.inf]])
    out = np.empty_like(y)
    _ope_kernels.exp_shifted(y, 0.0, y.size, out, np.empty(y.size, np.int64))
    reference = np.array([math.exp(v) if v >= -708 else 0.0 for v in y])
    assert np.all(np.abs(out - reference) <= 3e-16 * reference)


def test_bootstrap_recomputes_the_normalisation_per_resample(rng):
    data = random_data(rng, [30, 25, 41, 19])
    config = OPEConfig(horizon=10, n_bootstrap=0)
    counts = np.array([[2.0, 0.0, 1.0, 1.0]])  # trajectory 0 twice, 1 left out
    stats = _ope._stats(data, config, _ope_kernels.STEP, data.rewards[None], data.log_ratios)
    plan = _ope._Plan("step_wis", ((_ope_kernels.STEP, data.rewards),), True, data.log_ratios)
    combined = _ope._values([_ope_kernels.combine(stats, counts)], plan, config.gamma, config.horizon)[0]
    pieces = [0, 0, 2, 3]
    offsets = np.concatenate([[0], np.cumsum(data.lengths)])
    rows = np.concatenate([np.arange(offsets[j], offsets[j + 1]) for j in pieces])
    resampled = OPEData(
        rewards=data.rewards[rows],
        target_taken=data.target_taken[rows],
        behavior_taken=data.behavior_taken[rows],
        lengths=data.lengths[pieces],
    )
    assert combined == pytest.approx(step_wis(resampled, config).value, rel=1e-12)


def synthetic(rng: np.random.Generator, n_trajectories: int) -> OPEData:
    lengths = rng.integers(400, 800, n_trajectories)
    n = int(lengths.sum())
    behavior = np.full(n, 0.1)
    return OPEData.binary(
        rewards=rng.uniform(0.1, 0.4, n) + np.repeat(rng.normal(0, 0.1, n_trajectories), lengths),
        actions=(rng.random(n) < behavior).astype(int),
        p_target=np.where(rng.random(n) < 0.1, 0.95, 0.05),
        p_behavior=behavior,
        lengths=lengths,
    )


def test_bootstrap_interval_contains_the_estimate_and_narrows_with_data():
    config = OPEConfig(horizon=40, n_bootstrap=200, seed=3)
    ratios = []
    for seed in range(5):  # one interval from 8 trajectories is itself noisy: compare medians over seeds
        rng = np.random.default_rng(seed)
        widths = []
        for n_trajectories in (8, 96):
            for estimate in (step_wis, behavior_value):
                result = estimate(synthetic(rng, n_trajectories), config)
                assert result.ci_low <= result.value <= result.ci_high, (estimate, n_trajectories)
                if estimate is step_wis:
                    widths.append(result.ci_high - result.ci_low)
        ratios.append(widths[1] / widths[0])
    assert np.median(ratios) < 0.6, ratios  # 12x the data: about sqrt(12) = 3.5x narrower
    again = step_wis(synthetic(np.random.default_rng(1), 8), config)
    assert again == step_wis(synthetic(np.random.default_rng(1), 8), config)  # seeded


def test_result_is_json_ready(rng):
    result = step_wis(random_data(rng, [30, 30]), OPEConfig(horizon=5, n_bootstrap=0))
    text = json.dumps(result.to_dict(), allow_nan=False)
    assert json.loads(text)["ci_low"] is None
    assert OPEConfig.from_dict(OPEConfig(horizon=7).to_dict()) == OPEConfig(horizon=7)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"rewards": np.zeros((10, 1))}, r"rewards has shape \(10, 1\)"),
        ({"rewards": np.r_[np.zeros(9), np.nan]}, "rewards must be finite; found nan at row 9"),
        ({"actions": np.r_[np.zeros(9), 2]}, "OPEData.binary.actions must be 0 or 1; found 2.0 at row 9"),
        ({"actions": np.zeros(9)}, r"actions has shape \(9,\); expected \(N,\) = \(10,\)"),
        ({"p_target": np.r_[np.zeros(9), 1.5]}, r"p_target must be in \[0, 1\]; found 1.5 at row 9"),
        ({"p_behavior": np.r_[np.full(9, 0.5), 0.0]}, r"strictly inside \(0, 1\).*found 0.0 at row 9"),
        ({"p_behavior": np.r_[np.full(9, 0.5), 1.0]}, "found 1.0 at row 9"),
        ({"lengths": [4, 5]}, "lengths sum to 9, but there are 10 rows"),
        ({"lengths": [10, 0]}, "lengths must be >= 1; found 0 at row 1"),
        ({"lengths": [4.0, 6.0]}, "lengths must be integers"),
        ({"q_hat": np.zeros((10, 3))}, r"q_hat has shape \(10, 3\); expected \(N, A\) = \(10, 2\)"),
    ],
)
def test_bad_input_says_what_it_found(change, message):
    good = {
        "rewards": np.zeros(10),
        "actions": np.zeros(10),
        "p_target": np.full(10, 0.5),
        "p_behavior": np.full(10, 0.5),
        "lengths": [4, 6],
    }
    with pytest.raises(ParameterError, match=message):
        OPEData.binary(**{**good, **change})


@pytest.mark.parametrize(
    ("field", "value"),
    [("horizon", 0), ("gamma", 0.0), ("gamma", 1.5), ("partial_windows", "pad"), ("n_bootstrap", -1)]
    + [("confidence", 1.0), ("seed", -2), ("horizon", 2.5)],
)
def test_bad_config(field, value):
    with pytest.raises(ParameterError, match=f"OPEConfig.{field}="):
        OPEConfig(**{field: value})


def test_estimators_refuse_what_they_cannot_do(rng):
    data = dataclasses.replace(random_data(rng, [20, 30]), q_hat=None)
    with pytest.raises(ParameterError, match="weighted_dr needs OPEData.q_hat"):
        weighted_dr(data)
    with pytest.raises(ParameterError, match="no full window of horizon=200: the longest trajectory has 30 steps"):
        step_wis(data)
    assert step_wis(data, OPEConfig(partial_windows="truncate", n_bootstrap=0)).n_windows == 50


def test_causal_wis_agrees_with_brute_force(rng):
    """Each event k steps into a window weighted by the window's rho up to min(k, H - 1), normalised per k."""
    from backchannel.evaluate._ope import causal_wis
    from backchannel.reward import event_kernel

    lengths = [40, 31, 25]
    data = random_data(rng, lengths)
    events = rng.integers(0, 3, data.n_steps).astype(float)
    data = dataclasses.replace(data, events=events)
    h, w, gamma, window_s = 6, 8, 0.9, 0.2
    config = OPEConfig(horizon=h, gamma=gamma, window=w, window_s=window_s, n_bootstrap=0)
    c = event_kernel(h, w, gamma)
    lr = data.log_ratios
    numerator = np.zeros(h + w - 1)
    denominator = np.zeros(h + w - 1)
    offset = 0
    for n in lengths:
        for s in range(n - h + 1):
            rho = np.exp(np.cumsum(lr[offset + s : offset + s + h]))
            for k in range(h + w - 1):
                if s + k >= n:
                    continue  # the pace is truncated at the trajectory's end
                weight = rho[min(k, h - 1)]
                numerator[k] += weight * events[offset + s + k]
            for k in range(h + w - 1):
                denominator[k] += rho[min(k, h - 1)]
        offset += n
    expected = float((c * numerator / denominator).sum() / window_s)
    assert causal_wis(data, config).value == pytest.approx(expected, rel=1e-10)


def test_resolved_concordance_scores_only_the_pairs_the_truth_tells_apart() -> None:
    from backchannel.evaluate import resolved_concordance

    truths = np.array([10.0, 10.1, 12.0, 14.0])
    sems = np.full(4, 0.2)
    # 0 and 1 are within the truth's noise: their order does not count; 2 > 0, 1; 3 > all
    resolved, share = resolved_concordance(np.array([11.0, 9.0, 12.5, 13.9]), truths, sems)
    assert resolved == 5 and share == 1.0
    # swapping 2 and 3 gets one of the five resolved pairs wrong; a tie counts half
    assert resolved_concordance(np.array([11.0, 9.0, 14.0, 12.5]), truths, sems) == (5, 0.8)
    assert resolved_concordance(np.array([11.0, 9.0, 13.0, 13.0]), truths, sems) == (5, 0.9)
    assert resolved_concordance(np.array([1.0, 2.0]), np.array([1.0, 1.1]), np.array([1.0, 1.0])) == (
        0,
        pytest.approx(np.nan, nan_ok=True),
    )


def test_paired_resolution_sees_through_the_windows_common_noise() -> None:
    from backchannel.evaluate import paired_resolved_concordance, resolved_concordance

    rng = np.random.default_rng(1)
    common = rng.normal(0.0, 3.0, 500)  # each window's own luck, shared by every policy replayed on it
    gains = np.stack([common, common + 0.2 + rng.normal(0, 0.1, 500), common + 5.0 + rng.normal(0, 0.1, 500)])
    sems = gains.std(axis=1, ddof=1) / np.sqrt(500)
    # unpaired, only the pairs with the large gap are resolved; paired, all three are
    assert resolved_concordance(np.array([1.0, 2.0, 3.0]), gains.mean(axis=1), sems)[0] == 2
    assert paired_resolved_concordance(np.array([1.0, 2.0, 3.0]), gains) == (3, 1.0)
    assert paired_resolved_concordance(np.array([2.0, 1.0, 3.0]), gains) == (3, pytest.approx(2 / 3))
    assert paired_resolved_concordance(np.array([1.0, 1.0, 3.0]), gains) == (3, pytest.approx(2.5 / 3))  # a tie
    # the closed form of one pair: |mean d| > 2 sd(d) / sqrt(n)
    d = gains[1] - gains[0]
    assert abs(d.mean()) > 2 * d.std(ddof=1) / np.sqrt(500)
    same = np.stack([common, common + rng.normal(0, 0.1, 500)])  # within the noise of their difference
    found = paired_resolved_concordance(np.array([1.0, 2.0]), same)
    assert found[0] == 0 and np.isnan(found[1])


def test_the_spearman_ceiling_and_the_data_needed() -> None:
    from backchannel.evaluate import (
        BehaviorResult,
        Evaluation,
        OPEResult,
        PolicyResult,
        RunResult,
        TruthResult,
        spearman_ceiling,
        truth_table,
    )

    # Spearman-Brown: a split-half r gives a reliability 2r / (1 + r); the ceiling is its root
    assert spearman_ceiling(1.0) == 1.0 and spearman_ceiling(-0.3) == 0.0
    assert spearman_ceiling(0.5) == pytest.approx(math.sqrt(2 / 3))

    # two supported policies with bootstrap SE 1.0 (a 95 % interval of +-1.96) and true values 1 apart
    def record(name: str, value: float, truth: float) -> PolicyResult:
        e = OPEResult("causal_wis", value, value - 1.959964, value + 1.959964, 0.95, 200, 9.0, 9.0, 9, 3, 200, 1.0, "")
        return PolicyResult(name, "rate", {"causal_wis": e}, truth=TruthResult(truth, 0.1))

    # and one unsupported policy, ordered wrong against both: counted among all the pairs, not the supported
    wrong = record("c", 0.0, 3.0)
    wrong = dataclasses.replace(
        wrong, estimates={"causal_wis": dataclasses.replace(wrong.estimates["causal_wis"], supported=False)}
    )
    run = RunResult("r", "mlp", {"a": record("a", 1.0, 1.0), "b": record("b", 2.5, 2.0), "c": wrong})
    behavior = BehaviorResult(record("b", 0.0, 0.0).estimates["causal_wis"])
    results = Evaluation("d", 0, ("none", "laugh"), {"none": 1.0, "laugh": 0.0}, 9, "causal_wis", behavior, {"r": run})
    t = truth_table(results)["causal_wis"]
    spread = np.std([1.0, 2.0, 3.0], ddof=1)
    assert t["se_over_spread"] == pytest.approx(1.0 / spread, rel=1e-5)
    rmse = np.sqrt((0.0**2 + 0.5**2 + 3.0**2) / 3)
    assert t["rmse_over_spread"] == pytest.approx(rmse / spread)
    assert t["data_needed"] == pytest.approx((rmse / spread / 0.25) ** 2)
    assert t["resolved_pairs"] == 3 and t["resolved_concordance"] == pytest.approx(1 / 3)
    assert t["resolved_pairs_supported"] == 1 and t["resolved_concordance_supported"] == 1.0
    assert "resolved_pairs_paired" not in t  # no per-window gains: no paired columns
    # with the per-window gains, the supported pairs judged paired: a and b (gains 1 apart on every window)
    windows = np.random.default_rng(0).normal(0.0, 5.0, 40)
    gains = {"r:a": windows + 1.0, "r:b": windows + 2.0, "r:c": windows + 3.0}
    p = truth_table(results, window_gains=gains)["causal_wis"]
    assert (p["resolved_pairs_paired"], p["resolved_concordance_paired"]) == (1, 1.0)
    assert {k: v for k, v in p.items() if "paired" not in k} == pytest.approx(t, nan_ok=True)


@pytest.mark.parametrize("partial", ["drop", "truncate"])
def test_estimating_many_at_once_gives_each_estimators_own_result(partial: str) -> None:
    """estimate_many shares the weights' passes among the estimators; every result is the estimator's alone."""
    from backchannel.evaluate._ope import ESTIMATORS, estimate_many

    rng = np.random.default_rng(5)
    n = 3000
    data = OPEData.binary(
        rewards=rng.random(n),
        actions=(rng.random(n) < 0.1).astype(np.int64),
        p_target=np.clip(rng.random(n) * 0.3, 0.01, 0.99),
        p_behavior=np.full(n, 0.1),
        lengths=np.array([1500, 900, 600]),
        events=rng.poisson(0.2, n).astype(np.float64),
        q_hat=rng.random((n, 2)) * 5,
    )
    config = OPEConfig(horizon=50, n_bootstrap=20, window=80, window_s=2.0, partial_windows=partial)
    names = list(ESTIMATORS)
    together = estimate_many(data, config, names)
    assert list(together) == names
    for name in names:
        alone = ESTIMATORS[name](data, config)
        assert together[name] == alone, name
    with pytest.raises(ParameterError, match="unknown estimator"):
        estimate_many(data, config, ["step_wis", "magic"])
