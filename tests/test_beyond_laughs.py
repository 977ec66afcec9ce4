"""``backchannel beyond-laughs`` end to end on a tiny world: every stage, resumable, and its report section."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from backchannel.report._kinds import BeyondLaughsConfig, beyond_laughs
from backchannel.report._page import Table
from backchannel.report._render import beyond_laughs_section

TINY = BeyondLaughsConfig(
    dialogs=10, minutes=1.0, folds=1, samples=2048, deploy_dialogs=2, truth_per_trajectory=2, workers=1
)


@pytest.mark.slow
def test_beyond_laughs_end_to_end_and_resumed(tmp_path: Path) -> None:
    out = tmp_path / "kinds"
    md = beyond_laughs(out, TINY, log=lambda _: None)
    text = md.read_text()
    summary = json.loads((out / "beyond_laughs.json").read_text())
    results = json.loads((out / "eval" / "fold0" / "results.json").read_text())
    learned = [p for run, e in results["runs"].items() if run != "reference" for p in e["policies"].values()]
    assert len(learned) == len(TINY.learners) * (1 + 4 + 5)  # learners x (greedy, four rates, each kind alone)
    assert any("decision" in run for run in results["runs"])  # the semi-MDP learners beside the per-step ones
    assert all("truth" in p and "realised_share" in p for p in learned)
    assert {"oracle: 5 kinds", "oracle: laughs only", "oracle timing, wrong kind"} <= set(results["extra_truth"])
    assert any(k.startswith("laughs only:") for k in results["extra_truth"])
    deployed = json.loads((out / "eval" / "fold0" / "deployed.json").read_text())
    assert "behaviour" in deployed and "oracle: 5 kinds" in deployed
    assert summary["folds"][0]["fold"] == 0 and "### The goals" in text
    assert (out / "beyond_laughs.png").is_file()
    before = (out / "eval" / "fold0" / "results.json").stat().st_mtime_ns
    beyond_laughs(out, TINY, log=lambda _: None)  # resumed: nothing recomputed
    assert (out / "eval" / "fold0" / "results.json").stat().st_mtime_ns == before
    figures = tmp_path / "figures"
    figures.mkdir()
    section = beyond_laughs_section(out, figures)
    assert section.title == "Beyond laughs" and (figures / "beyond_laughs.png").is_file()
    table = next(item for item in section.items if isinstance(item, Table))
    assert len(table.rows) == 1 and table.rows[0][0] == "0"
