"""The recommended policy: chosen by off-policy evaluation alone (the highest lower end of a supported
estimate's interval), scored by the truth where it was replayed, and kept in results.json."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from backchannel.evaluate import (
    BehaviorResult,
    Evaluation,
    OPEResult,
    PolicyResult,
    RunResult,
    TruthResult,
    run_selections,
    select_policy,
)
from backchannel.evaluate._selection import recommendation, with_selection


def estimate(value: float, half: float, supported: bool = True) -> OPEResult:
    low, high = value - half, value + half
    return OPEResult(
        "causal_wis", value, low, high, 0.95, 200, 80.0, 60.0, 400, 20, 200, 0.99, "drop", supported=supported
    )


def policy(name: str, value: float, half: float, *, gain: float | None = None, supported: bool = True) -> PolicyResult:
    truth = None if gain is None else TruthResult(20.0 + gain, 0.5, 300, gain=gain)
    kind = "greedy" if name == "greedy" else "rate"
    return PolicyResult(name, kind, {"causal_wis": estimate(value, half, supported)}, 0.02, threshold=0.7, truth=truth)


def evaluation(*runs: RunResult) -> Evaluation:
    behavior = BehaviorResult(estimate(20.0, 1.0), truth=TruthResult(20.0, 0.1))
    share = {"none": 0.98, "laugh": 0.02}
    named = {r.name: r for r in runs}
    return Evaluation("d", 0, ("none", "laugh"), share, 1000, "causal_wis", behavior, named)


def test_the_pick_is_the_highest_lower_bound_among_supported_learned_policies() -> None:
    mlp = RunResult(
        "mlp",
        "mlp",
        {
            "greedy": policy("greedy", 23.0, 4.0, gain=2.0),  # high estimate, wide interval: lower end 19
            "rate-0.05": policy("rate-0.05", 22.0, 1.0, gain=1.0),  # lower end 21: the pick
            "rate-0.2": policy("rate-0.2", 40.0, 1.0, gain=-3.0, supported=False),  # unsupported: never picked
        },
        path="runs/fold0/mlp",
    )
    reference = RunResult("reference", "reference", {"oracle": policy("oracle", 50.0, 1.0, gain=9.0)})
    chosen = select_policy(evaluation(mlp, reference))
    assert chosen is not None and (chosen.run, chosen.policy) == ("mlp", "rate-0.05")
    assert chosen.candidates == 2 and chosen.threshold == 0.7 and chosen.path == "runs/fold0/mlp"
    # the truth's verdict: the pick's paired gain with its interval, and its regret against the best candidate
    assert chosen.gain == 1.0 and chosen.gain_low == pytest.approx(1.0 - 1.959964 * 0.5, abs=1e-6)
    assert chosen.best == "mlp/greedy" and chosen.regret == pytest.approx(0.5)  # the references are no candidates


def test_without_intervals_the_estimate_decides_and_without_support_nothing_is_recommended() -> None:
    a = RunResult(
        "a", "mlp", {"greedy": policy("greedy", 21.0, math.nan), "rate-0.05": policy("rate-0.05", 22.0, math.nan)}
    )
    chosen = select_policy(evaluation(a))
    assert chosen is not None and chosen.policy == "rate-0.05" and chosen.gain is None  # no truth: no verdict
    none = RunResult("a", "mlp", {"greedy": policy("greedy", 30.0, 1.0, supported=False)})
    assert select_policy(evaluation(none)) is None
    assert "No recommendation" in recommendation(with_selection(evaluation(none)))[0]


def test_a_greedy_pick_runs_at_the_agents_default_threshold_and_the_record_round_trips() -> None:
    a = RunResult("a", "mlp", {"greedy": policy("greedy", 25.0, 1.0, gain=3.0)}, path="runs/a")
    chosen = with_selection(evaluation(a))
    assert chosen.selected is not None and chosen.selected.threshold == 0.5
    text = json.dumps(chosen.to_dict(), sort_keys=True)
    again = Evaluation.from_dict(json.loads(text))
    assert json.dumps(again.to_dict(), sort_keys=True) == text and again.selected == chosen.selected
    lines = recommendation(chosen)
    assert lines[0].startswith("Recommended: a / greedy") and "--threshold 0.5 " in lines[3]
    assert "backchannel export runs/a --to onnx" in lines[2]


def test_each_run_has_its_own_pick_and_the_deployed_gain_is_the_picks_acting_one() -> None:
    acting = TruthResult(21.5, 0.8, 8, "dialogs", gain=1.5, gain_sem=0.5)
    mlp = RunResult(
        "mlp",
        "mlp",
        {"greedy": policy("greedy", 22.0, 1.0, gain=1.0), "rate-0.05": policy("rate-0.05", 21.0, 1.0, gain=0.5)},
    )
    lstm = RunResult("lstm", "fc-lstm", {"greedy": policy("greedy", 19.0, 0.5, gain=-1.0)})
    lstm = dataclasses.replace(
        lstm, policies={"greedy": dataclasses.replace(lstm.policies["greedy"], deployed_acting=acting)}
    )
    unsupported = RunResult("bad", "mlp", {"greedy": policy("greedy", 40.0, 1.0, supported=False)})
    ev = evaluation(mlp, lstm, unsupported)
    picks = run_selections(ev)
    assert {name: p.policy for name, p in picks.items()} == {"mlp": "greedy", "lstm": "greedy"}  # "bad": none
    assert select_policy(ev).run == "mlp" and picks["mlp"].regret == 0.0
    assert picks["lstm"].best == "lstm/greedy" and picks["lstm"].regret is None  # within the run; no gain to share
    d = picks["lstm"]
    assert (d.deployed_gain, d.deployed_dialogs) == (1.5, 8)
    assert d.deployed_gain_low == pytest.approx(1.5 - 1.959964 * 0.5, abs=1e-6)
    assert select_policy(ev).deployed_gain is None  # mlp/greedy was not deployed
    assert "Deployed over 8 new dialogs" in recommendation(dataclasses.replace(ev, selected=d))[2]


def with_check(p: PolicyResult, value: float, half: float) -> PolicyResult:
    """``p`` with a per-decision IS estimate beside its headline one."""
    check = dataclasses.replace(estimate(value, half), estimator="per_decision_is")
    return dataclasses.replace(p, estimates={**p.estimates, "per_decision_is": check})


def test_a_pick_needs_a_high_lower_end_from_per_decision_is_too() -> None:
    # the headline vouches most for "inflated" (lower end 21.5); per-decision IS does not (lower end 19)
    inflated = with_check(policy("rate-0.1", 23.0, 1.5, gain=-0.3), 21.0, 2.0)
    sound = with_check(policy("rate-0.03", 22.0, 1.0, gain=0.1), 23.0, 2.0)  # lower of the two: 21.0
    ev = evaluation(RunResult("cql", "fc-lstm", {"rate-0.1": inflated}), RunResult("os", "mlp", {"rate-0.03": sound}))
    chosen = select_policy(ev)
    assert chosen is not None and (chosen.run, chosen.policy, chosen.regret) == ("os", "rate-0.03", 0.0)
    assert "per_decision_is" in chosen.criterion
    # without the check estimator the headline's lower end alone decides
    alone = evaluation(
        RunResult("cql", "fc-lstm", {"rate-0.1": policy("rate-0.1", 23.0, 1.5, gain=-0.3)}),
        RunResult("os", "mlp", {"rate-0.03": policy("rate-0.03", 22.0, 1.0, gain=0.1)}),
    )
    assert select_policy(alone).run == "cql"


def test_the_regret_has_the_interval_of_the_paired_per_window_shortfall() -> None:
    mlp = RunResult(
        "mlp",
        "mlp",
        {"greedy": policy("greedy", 23.0, 4.0, gain=2.0), "rate-0.05": policy("rate-0.05", 22.0, 1.0, gain=1.0)},
    )
    rng = np.random.default_rng(0)
    best = rng.normal(2.0, 3.0, 400)  # noisy per window, far noisier than their difference
    pick = best - 1.0 + rng.normal(0.0, 0.5, 400)
    ev = evaluation(mlp)
    chosen = select_policy(ev, window_gains={"mlp:greedy": best, "mlp:rate-0.05": pick})
    assert chosen is not None and chosen.policy == "rate-0.05" and chosen.regret == pytest.approx(0.5)
    shortfall = best - pick
    half = 1.959964 * shortfall.std(ddof=1) / np.sqrt(400)
    assert chosen.regret_low == pytest.approx((shortfall.mean() - half) / 2.0, abs=1e-6)
    assert chosen.regret_high == pytest.approx((shortfall.mean() + half) / 2.0, abs=1e-6)
    # paired: a pick that trails the best by the same amount on every window has no spread at all
    exact = select_policy(ev, window_gains={"mlp:greedy": best, "mlp:rate-0.05": best - 1.0})
    assert exact is not None and exact.regret_low == pytest.approx(0.5) and exact.regret_high == pytest.approx(0.5)
    assert "regret 50 % [" in recommendation(dataclasses.replace(ev, selected=chosen))[1]
    again = Evaluation.from_dict(json.loads(json.dumps(dataclasses.replace(ev, selected=chosen).to_dict())))
    assert again.selected == chosen
    assert select_policy(ev).regret_low is None  # no per-window gains: the regret alone
    best_pick = RunResult("a", "mlp", {"greedy": policy("greedy", 25.0, 1.0, gain=3.0)})
    top = select_policy(evaluation(best_pick), window_gains={"a:greedy": best})
    assert top is not None and (top.regret, top.regret_low, top.regret_high) == (0.0, 0.0, 0.0)


def test_the_pick_is_the_same_whichever_of_the_two_vouching_estimators_leads() -> None:
    # "wild": per-decision IS's lower end 23, causal WIS's 18; "sound": both 21
    wild = with_check(policy("rate-0.1", 20.0, 2.0, gain=-0.3), 24.0, 1.0)
    sound = with_check(policy("rate-0.03", 22.0, 1.0, gain=0.1), 22.0, 1.0)
    ev = evaluation(RunResult("cql", "fc-lstm", {"rate-0.1": wild}), RunResult("os", "mlp", {"rate-0.03": sound}))
    by_causal = select_policy(ev)
    by_per_decision = select_policy(dataclasses.replace(ev, headline_estimator="per_decision_is"))
    assert by_causal is not None and by_per_decision is not None
    assert (by_causal.run, by_causal.policy) == (by_per_decision.run, by_per_decision.policy) == ("os", "rate-0.03")
    assert by_per_decision.estimator == "per_decision_is" and "causal_wis" in by_per_decision.criterion
