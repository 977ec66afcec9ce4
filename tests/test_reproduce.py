"""``reproduce`` end to end on a tiny simulated corpus: every stage, the report, and resuming."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from backchannel.report import MODELS, ReproduceConfig, reproduce

from cli_runner import run


@pytest.mark.slow
def test_reproduce_runs_end_to_end_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = ReproduceConfig(
        dialogs=5,
        minutes=0.6,
        folds=(0,),
        samples=1500,
        eval_every=500,
        lr=1e-3,
        target_sync_samples=2000,
        truth_per_trajectory=1,
        deployed_dialogs=1,
        models=tuple(m for m in MODELS if m.name in ("mlp", "fc-lstm-80", "supervised", "mlp-cql")),
    )
    index = reproduce(tmp_path / "r", config=config)
    page = index.read_text()
    for needle in (
        "Off-policy values beside the paper",
        "Ground truth",
        "figures/ope.png",
        "30.7",
        "21.47",
        "true, deployed",
    ):
        assert needle in page, needle
    report = (tmp_path / "r" / "report.md").read_text()
    assert "| batch data |" in report and "Recompute:" in report
    for png in (
        "ope.png",
        "bellman_residual.png",
        "mean_q.png",
        "ope_conservative.png",
        "calibration.png",
        "truth.png",
    ):
        assert (tmp_path / "r" / "figures" / png).stat().st_size > 0, png
    results = json.loads((tmp_path / "r" / "work" / "eval" / "fold0" / "results.json").read_text())
    assert set(results["runs"]) == {"mlp", "fc-lstm-80", "supervised", "mlp-cql", "reference"}
    assert results["runs"]["mlp"]["policies"]["greedy"]["deployed"]["dialogs"] == 2  # one session, both roles
    assert results["headline_estimator"] == "causal_wis" and "truth_quality" in results
    paper = json.loads((tmp_path / "r" / "work" / "eval-paper" / "fold0" / "results.json").read_text())
    assert paper["headline_estimator"] == "step_wis" and paper["action_model"]["config"]["kind"] == "step"
    assert "reference" not in paper["runs"] and "truth_table" not in paper  # the paper's protocol, estimates only

    # a rerun finds everything finished: the same report, nothing retrained
    stamp = (tmp_path / "r" / "work" / "runs" / "fold0" / "mlp" / "status.json").stat().st_mtime_ns
    trained = json.loads((tmp_path / "r" / "work" / "timings.json").read_text())["stages"]["training"]
    reproduce(tmp_path / "r", config=config)
    assert (tmp_path / "r" / "work" / "runs" / "fold0" / "mlp" / "status.json").stat().st_mtime_ns == stamp
    timings = json.loads((tmp_path / "r" / "work" / "timings.json").read_text())
    assert timings["invocations"] == 2 and timings["stages"]["training"] == trained > 0  # none added by the rerun
    assert set(timings["stages"]) == {
        "corpus",
        "dataset",
        "training",
        "evaluation (with ground truth)",
        "evaluation, paper's protocol",
    }
    assert "summed over 2 invocations" in (tmp_path / "r" / "report.md").read_text()
    with pytest.raises(Exception, match="another experiment"):
        reproduce(tmp_path / "r", config=ReproduceConfig.quick())

    code, _, err = run(capsys, "report", str(tmp_path / "r"))
    assert code == 0 and "index.html" in err
