"""The report's answer to the paper's question: each run's own pick deployed, the best of each memory family."""

from __future__ import annotations

from pathlib import Path

from backchannel.evaluate import BehaviorResult, Evaluation, OPEResult, PolicyResult, RunResult, TruthResult
from backchannel.report import ReproduceConfig
from backchannel.report._render import _Experiment, _memory_question


def _estimate(value: float) -> OPEResult:
    return OPEResult("causal_wis", value, value - 0.5, value + 0.5, 0.95, 200, 80.0, 60.0, 400, 20, 200, 0.99, "drop")


def _run(name: str, model: str, deployed_gain: float) -> RunResult:
    acting = TruthResult(20.0 + deployed_gain, 1.0, 8, unit="dialogs", gain=deployed_gain, gain_sem=1.0)
    greedy = PolicyResult("greedy", "greedy", {"causal_wis": _estimate(20.0)}, 0.02, deployed_acting=acting)
    return RunResult(name, model, {"greedy": greedy})


def _fold(fold: int, gains: dict[str, float]) -> Evaluation:
    models = {"fc-lstm-80": "fc-lstm", "mlp": "mlp", "onestep": "history", "onestep-leaky": "leaky"}
    runs = {name: _run(name, models[name], gain) for name, gain in gains.items()}
    behavior = BehaviorResult(_estimate(20.0), truth=TruthResult(20.0, 0.1))
    return Evaluation("d", fold, ("none", "laugh"), {"none": 0.98, "laugh": 0.02}, 1000, "causal_wis", behavior, runs)


def test_each_memory_family_gets_its_best_run_over_the_folds_with_an_interval() -> None:
    folds = (
        _fold(0, {"fc-lstm-80": -1.0, "mlp": -0.5, "onestep": 2.0, "onestep-leaky": 3.0}),
        _fold(1, {"fc-lstm-80": -3.0, "mlp": -1.5, "onestep": 4.0, "onestep-leaky": 2.0}),
    )
    experiment = _Experiment(Path("R"), ReproduceConfig(), "sim", (0, 1), folds, None)
    section = _memory_question(experiment)
    half = 1.959963984540054 * (2**0.5) / 2  # two folds' sems of 1, the mean's interval
    assert f"The best recurrent (LSTM) run over the folds: fc-lstm-80, -2.00 [{-2 - half:+.2f}, {-2 + half:+.2f}]" in (
        section.text
    )
    assert "The best recurrent (leaky integrators) run over the folds: onestep-leaky, +2.50" in section.text
    assert "The best 4 s history run over the folds: onestep, +3.00" in section.text
    assert "The best memoryless run over the folds: mlp, -1.00" in section.text
    (table,) = section.items
    memory = {row[1]: row[3] for row in table.rows}  # type: ignore[attr-defined]
    assert memory == {
        "fc-lstm-80": "recurrent (LSTM)",
        "mlp": "none",
        "onestep": "4 s of past states",
        "onestep-leaky": "recurrent (leaky integrators)",
    }
