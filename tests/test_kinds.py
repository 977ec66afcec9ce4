"""The action model of K kinds: one kind is the laugh closed form; the logged codes obey the gate."""

from __future__ import annotations

import numpy as np
import pytest

from backchannel.actions import ActionModel, ActionsConfig, Gate, draw, gate_trace, logged_actions, lognormal_length_pmf
from backchannel.errors import ParameterError

NEVER = 1 << 30


def _random_laughs(rng: np.random.Generator, n: int) -> np.ndarray:
    a = np.zeros(n, np.uint8)
    t = 0
    while t < n:
        t += int(rng.integers(20, 200))
        a[t : t + int(rng.integers(1, 80))] = 1
        t += 80
    return a[:n]


def _plain_trace(actions: np.ndarray, lengths: np.ndarray) -> tuple[list[int], list[int]]:
    """(elapsed, silent) before each step, by hand: steps into the current laugh, steps since the last one."""
    elapsed, silent, row = [], [], 0
    for n in lengths:
        e, s = 0, NEVER
        for _ in range(n):
            elapsed.append(e)
            silent.append(s)
            e, s = (e + 1, 0) if actions[row] else (0, min(s + 1, NEVER))
            row += 1
    return elapsed, silent


def _plain_continuation(pmf: np.ndarray) -> list[float]:
    """P(length > d | length >= d) for d = 0..max, the last one repeated past the modelled lengths, kept in (0, 1)."""
    survival = [float(sum(pmf[d:])) for d in range(len(pmf) + 1)]
    cont = [survival[d + 1] / survival[d] if survival[d] > 0 else 0.0 for d in range(len(pmf))]
    cont[-1] = cont[-2]
    return [min(max(c, 1e-6), 1 - 1e-6) for c in cont]


def test_one_kind_is_the_laugh_closed_form() -> None:
    """The general model with one kind against the laugh formulas written out plainly (the paper's bout model)."""
    rng = np.random.default_rng(0)
    lengths = np.array([3000, 2500, 4000])
    actions = _random_laughs(rng, int(lengths.sum()))
    speaking = rng.random(len(actions)) < 0.5  # laughs may start while speaking: it must not matter
    c = ActionsConfig(prior_laughs=0.5)
    model = ActionModel.fit(actions, lengths, speaking, config=c)
    assert model.k == 1 and model.names == ("none", "laugh")
    elapsed, silent = _plain_trace(actions, lengths)
    gap = round(0.75 / 0.025)
    ready = [e == 0 and s >= gap for e, s in zip(elapsed, silent, strict=True)]
    onsets = sum(r and a > 0 for r, a in zip(ready, actions, strict=True))
    assert model.base_onset[0] == pytest.approx((onsets + 0.5) / (sum(ready) + 1.0), rel=1e-12)
    max_steps = round(10.0 / 0.025)
    prior = lognormal_length_pmf(1.2, 0.35, 0.025, max_steps)
    runs = []
    for trajectory in np.split(actions, np.cumsum(lengths)[:-1]):
        run = 0
        for a in [*trajectory, 0]:
            if a:
                run += 1
            elif run:
                runs.append(min(run, max_steps))
                run = 0
    counts = np.bincount(runs, minlength=max_steps + 1) + 0.5 * prior
    counts[0] = 0.0
    np.testing.assert_allclose(model.lengths[0].pmf, counts / counts.sum(), rtol=1e-12)
    cont = _plain_continuation(model.lengths[0].pmf)
    np.testing.assert_allclose(model.continuations[1], cont, rtol=1e-12)
    choose = rng.random(len(actions)) < 0.3
    h0, lam, eps = model.base_onset[0], c.onset_rate, c.explore
    want = [
        cont[min(e, max_steps)] if e > 0 else ((1 - eps) * lam * ch + eps * h0 if s >= gap else 0.0)
        for e, s, ch in zip(elapsed, silent, choose, strict=True)
    ]
    target = model.target_probabilities(choose.astype(np.int64), actions, lengths)
    np.testing.assert_allclose(target[:, 1], want, rtol=1e-12, atol=1e-15)
    current, e, s = gate_trace(actions, lengths)
    np.testing.assert_array_equal(e, elapsed)
    np.testing.assert_array_equal(s, silent)
    np.testing.assert_array_equal(current, (np.asarray(elapsed) > 0).astype(np.int64))
    probs = model.probabilities(model.target_onset(choose), current, e, s, speaking)
    np.testing.assert_allclose(probs[:, 1], want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    step = ActionModel(ActionsConfig(model="step"))  # the paper's per-step policy: 0.95 on the choice
    step_pi = step.target_probabilities(choose.astype(np.int64), actions, lengths)[:, 1]
    np.testing.assert_array_equal(step_pi, np.where(choose, 0.95, 0.05))


def test_one_kind_acts_as_the_plain_laugh_gate() -> None:
    """Drawn (draw), stepped (Gate) and realised offline (the compiled loop), one kind laughs where u < p."""
    model = ActionModel(ActionsConfig(lengths="lognormal", median_s=0.3, min_gap_s=0.2))
    cont, gap = _plain_continuation(model.lengths[0].pmf), round(0.2 / 0.025)
    n, steps = 4, 600
    onset = np.random.default_rng(5).random((n, steps)) * 0.2
    u = np.random.default_rng(7).random(n * steps)  # the realised loop's uniforms, row after row
    want = np.zeros((n, steps), bool)
    for row in range(n):
        e, s = 0, NEVER
        for t in range(steps):
            p = cont[min(e, model.max_steps)] if e > 0 else (onset[row, t] if s >= gap else 0.0)
            want[row, t] = u[row * steps + t] < p
            e, s = (e + 1, 0) if want[row, t] else (0, min(s + 1, NEVER))
    got = model.realised(onset.reshape(-1), np.full(n, steps), seed=7) > 0
    np.testing.assert_array_equal(got.reshape(n, steps), want)
    gate, stepped = Gate(model), np.zeros((n, steps), bool)
    gate.reset(n)
    for t in range(steps):
        p = gate.probabilities(onset[:, t])
        stepped[:, t] = draw(p, u.reshape(n, steps)[:, t]) == 1
        gate.observe(stepped[:, t])
    np.testing.assert_array_equal(stepped, want)


def test_old_laugh_and_kind_dicts_load_as_one_model() -> None:
    """A model.json written before the merge: a laugh ActionModel (K = 1) and a KindModel, as they wrote them."""
    pmf = lognormal_length_pmf(1.0, 0.35, 0.025, 400)
    old_config = {"type": "ActionModelConfig", "kind": "bout", "min_gap_s": 0.5, "lengths": "data", "median_s": 1.2}
    old_config |= {"sigma": 0.35, "prior_laughs": 5.0, "max_s": 10.0, "onset_rate": 0.1, "explore": 0.05}
    laugh = ActionModel.from_dict(
        {"config": old_config, "step_s": 0.025, "lengths": {"pmf": list(pmf)}, "base_onset": 0.002}
    )
    assert laugh.k == 1 and laugh.gaps[0] == 20 and laugh.base_onset == (0.002,) and laugh.config.model == "bout"
    np.testing.assert_array_equal(laugh.lengths[0].pmf, pmf)
    assert ActionModel.from_dict(laugh.to_dict()).to_dict() == laugh.to_dict()
    kinds = {"type": "KindsConfig", "actions": ["laugh", "nod"], "priority": ["laugh", "nod"]}
    kinds |= {"while_speaking": ["laugh"], "min_gap_s": [], "median_s": []}
    old = {"kinds": kinds, "config": old_config, "step_s": 0.025, "lengths": [{"pmf": list(pmf)}] * 2}
    model = ActionModel.from_dict(old | {"base_onset": [0.001, 0.003]})
    assert model.names == ("none", "laugh", "nod") and model.gaps.tolist() == [30, 20]  # the kinds' own gaps
    assert model.speaking_allowed.tolist() == [True, False] and model.base_onset == (0.001, 0.003)


def test_gate_stepping_equals_the_trace() -> None:
    rng = np.random.default_rng(1)
    config = ActionsConfig(actions=("laugh", "nod", "verbal"))
    model = ActionModel(config)
    n, steps = 6, 800
    gate = Gate(model)
    gate.reset(n)
    codes = np.zeros((n, steps), np.uint8)
    speaking = rng.random((n, steps)) < 0.4
    for t in range(steps):
        choice = rng.integers(0, 4, n)
        p = gate.probabilities(model.chosen_onset(choice) * 3, speaking[:, t])
        np.testing.assert_allclose(p.sum(axis=1), 1.0)
        a = draw(p, rng.random(n))
        assert np.all(p[np.arange(n), a] > 0)
        codes[:, t] = a
        gate.observe(a)
    current, elapsed, silent = gate_trace(codes.reshape(-1), np.full(n, steps))
    assert (codes > 0).mean() > 0.05
    # every drawn onset was allowed by the rules: ready for its kind, and listening for a nod or mm-hmm
    flat_codes, talk = codes.reshape(-1), speaking.reshape(-1)
    onset = (flat_codes > 0) & (current == 0)
    ready = model.ready(current, silent, talk)
    assert ready[onset, flat_codes[onset] - 1].all()
    assert not (onset & talk & (flat_codes != 1)).any()


def test_logged_kinds_resolves_overlaps_by_priority_and_drops_listening_kinds_in_speech() -> None:
    config = ActionsConfig(actions=("laugh", "nod", "smile", "verbal"))
    speaking = np.zeros(400, bool)
    speaking[300:400] = True
    bouts = {
        "smile": [(0.5, 2.5)],  # overlaps the laugh: dropped whole (laugh ranks first)
        "laugh": [(1.0, 2.0)],
        "nod": [(2.1, 2.4), (4.0, 4.5), (8.0, 8.3)],  # 2.1: within the gap after the laugh; 8.0: in speech
        "verbal": [(4.6, 4.9), (6.0, 6.3)],  # 4.6: 0.1 s after the nod (gap 0.5 s) -> the nod (lower) goes
    }
    codes = logged_actions(bouts, speaking, config=config, n_steps=400, step_s=0.025)
    names = np.array(config.names)[codes]
    assert set(names[40:80]) == {"laugh"}
    assert set(names[0:40]) == {"none"} and set(names[80:160]) == {"none"}
    assert set(names[160:180]) == {"none"}  # the nod lost to the verbal backchannel after it
    assert set(names[184:196]) == {"verbal"} and set(names[240:252]) == {"verbal"}
    assert set(names[300:400]) == {"none"}
    current, elapsed, silent = gate_trace(codes, np.array([400]))
    model = ActionModel(config)
    p = model.probabilities(np.full((400, 4), 0.01), current, elapsed, silent, speaking)
    assert np.all(p[np.arange(400), codes] > 0)  # the gate can produce the logged sequence


def test_kinds_config_refuses_unknown_kinds() -> None:
    with pytest.raises(ParameterError, match="unknown kind"):
        ActionsConfig(actions=("laugh", "wink"))
    with pytest.raises(ParameterError, match="ActionsConfig.model"):
        ActionsConfig(model="flicker")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="one value per action"):
        ActionsConfig(actions=("laugh", "nod"), min_gap_s=(0.5,))


def test_the_compiled_realised_loop_acts_as_the_gate_stepped_by_hand() -> None:
    """Several kinds with their own gaps and the listening rule: the compiled loop equals Gate + draw, code for code."""
    config = ActionsConfig(actions=("laugh", "nod", "smile"), min_gap_s=(0.75, 0.25, 0.5), median_s=(0.4, 0.2, 0.6))
    model = ActionModel(config, base_onset=(0.01, 0.02, 0.01))
    rng = np.random.default_rng(2)
    n, steps = 5, 700
    speaking = rng.random(n * steps) < 0.3
    taste = rng.random((n * steps, 3))  # the chooser's preference among the allowed kinds, per row

    def choose(rows: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        score = np.where(allowed, taste[rows], -1.0)
        return np.where(score.max(axis=1) > 0.4, score.argmax(axis=1) + 1, 0)

    got = model.realised_actions(choose, np.full(n, steps), speaking, seed=3).reshape(n, steps)
    u = np.random.default_rng(3).random(n * steps).reshape(n, steps)
    gate, want = Gate(model), np.zeros((n, steps), np.int64)
    gate.reset(n)
    for t in range(steps):
        rows = np.arange(n) * steps + t
        choice = choose(rows, gate.allowed(speaking[rows]))
        want[:, t] = draw(gate.probabilities(model.target_onset(choice), speaking[rows]), u[:, t])
        gate.observe(want[:, t])
    assert len(np.unique(want)) == 4
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(
        model.shares_of(got.reshape(-1)), np.bincount(want.reshape(-1), minlength=4) / (n * steps)
    )
