"""``reproduce`` end to end on a tiny simulated corpus: every stage, the report, resuming, and
resuming after kill -9 to the same bytes; the experiment of several kinds the same way, its laugh-only
policies and oracles replayed beside, its picks deployed, every command of both reports run as printed."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

from backchannel.report import KIND_MODELS, MODELS, KindsExperiment, ReproduceConfig, reproduce

from cli_runner import run
from tree import kill_when, python, snapshot

CONFIG = ReproduceConfig(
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

KIND_RUNS = tuple(m for m in KIND_MODELS if m.name in ("double-dqn", "supervised-decision"))
KINDS = replace(
    CONFIG,
    experiments=("kinds",),
    kinds=KindsExperiment(
        dialogs=10, minutes=1.0, folds=(0,), samples=2048, models=KIND_RUNS, truth_per_trajectory=2, deployed_dialogs=3
    ),
)
"""the experiment of several kinds alone: a step and a decision-transition learner on both datasets"""

_COMPUTE_TIME = re.compile(r" Wall time per stage, summed over .*? in all [0-9.]+ min\.")


def _outputs(root: Path) -> dict[str, str]:
    """Every file and folder of a REPORT, byte for byte, except what records the clock.

    Left out: ``work/timings.json`` (compute time per stage), each run's ``tensorboard/`` (its events
    carry wall times and the host name); the ``seconds`` column of each run's metrics.csv and the
    report's sentence that quotes timings.json are cut out before comparing.
    """
    found = {}
    for rel, digest in snapshot(root).items():
        parts = rel.split("/")
        if rel == "work/timings.json" or "tensorboard" in parts:
            continue
        if parts[-1] == "metrics.csv":
            lines = [line.split(",") for line in (root / rel).read_text().splitlines()]
            at = lines[0].index("seconds")
            digest = json.dumps([line[:at] + line[at + 1 :] for line in lines])
        found[rel] = digest
    for rel in ("report.md", "index.html"):
        text, cut = _COMPUTE_TIME.subn("", (root / rel).read_text())
        assert cut == 1, rel  # the sentence cut, not a changed one kept
        found[rel] = hashlib.sha256(text.encode()).hexdigest()
    return found


@dataclass(frozen=True)
class Finished:
    whole: Path
    """the uninterrupted run of CONFIG (made at ``base``, then moved here)"""
    base: Path
    """where it ran: a run there has the same absolute paths inside (the dataset's, the runs')"""
    outputs: dict[str, str]
    """its :func:`_outputs`, taken at ``base``"""


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Finished:
    folder = tmp_path_factory.mktemp("reproduce")
    reproduce(folder / "r", config=CONFIG)
    outputs = _outputs(folder / "r")
    os.replace(folder / "r", folder / "whole")
    return Finished(folder / "whole", folder / "r", outputs)


@pytest.mark.slow
def test_reproduce_runs_end_to_end_and_resumes(finished: Finished, capsys: pytest.CaptureFixture[str]) -> None:
    config = CONFIG
    root = finished.whole
    index = root / "index.html"
    page = index.read_text()
    for needle in (
        "The recommended policy",
        "Off-policy values beside the paper",
        "Ground truth",
        "figures/ope.png",
        "30.7",
        "21.47",
        "true, deployed",
    ):
        assert needle in page, needle
    report = (root / "report.md").read_text()
    assert "| batch data |" in report and "Recompute:" in report
    for png in (
        "ope.png",
        "bellman_residual.png",
        "mean_q.png",
        "ope_conservative.png",
        "calibration.png",
        "truth.png",
    ):
        assert (root / "figures" / png).stat().st_size > 0, png
    results = json.loads((root / "work" / "eval" / "fold0" / "results.json").read_text())
    assert set(results["runs"]) == {"mlp", "fc-lstm-80", "supervised", "mlp-cql", "reference"}
    assert results["runs"]["mlp"]["policies"]["greedy"]["deployed"]["dialogs"] == 2  # one session, both roles
    assert results["headline_estimator"] == "per_decision_is" and "truth_quality" in results
    assert results["selected"]["run"] in set(results["runs"]) - {"reference"}  # chosen by OPE, among the learned
    paper = json.loads((root / "work" / "eval-paper" / "fold0" / "results.json").read_text())
    assert paper["headline_estimator"] == "step_wis" and paper["action_model"]["config"]["model"] == "step"
    assert "reference" not in paper["runs"] and "truth_table" not in paper  # the paper's protocol, estimates only

    # a rerun finds everything finished: the same report, nothing retrained
    stamp = (root / "work" / "runs" / "fold0" / "mlp" / "status.json").stat().st_mtime_ns
    trained = json.loads((root / "work" / "timings.json").read_text())["stages"]["training"]
    reproduce(root, config=config)
    assert (root / "work" / "runs" / "fold0" / "mlp" / "status.json").stat().st_mtime_ns == stamp
    timings = json.loads((root / "work" / "timings.json").read_text())
    assert timings["invocations"] == 2 and timings["stages"]["training"] == trained > 0  # none added by the rerun
    stages = set(timings["stages"])
    evaluations = stages - {"corpus", "dataset", "training"}
    assert {"corpus", "dataset", "training"} <= stages
    side_by_side = {"evaluation (folds side by side)"}  # on more than one core
    assert evaluations in (side_by_side, {"evaluation eval (with ground truth)", "evaluation eval-paper"})
    assert set(timings["cpu"]) == stages and timings["cpu"]["training"] > 0  # the cores kept busy, per stage
    assert "summed over 2 invocations" in (root / "report.md").read_text()
    with pytest.raises(Exception, match="another experiment"):
        reproduce(root, config=ReproduceConfig.quick())

    code, _, err = run(capsys, "report", str(root))
    assert code == 0 and "index.html" in err


@pytest.mark.slow
def test_killed_reproduce_resumes_to_the_same_bytes(finished: Finished) -> None:
    """kill -9 three times, each once new work is on disk: the corpus marker (the kill lands in the
    dataset build), a training checkpoint (in training), the first file of the evaluation (in it);
    then run to the end: every output the same bytes as the uninterrupted run's (:func:`_outputs`).

    Between the kills the folder is also given what kills at other moments leave: the corpus finished
    but its marker not written; the temporaries of a marker, of the report and of an evaluation file.
    """
    root = finished.base
    work = root / "work"
    argv = python(
        "from backchannel.report import KindsExperiment, ReproduceConfig, RunSpec, reproduce\n"
        f"reproduce({str(root)!r}, config={CONFIG!r})\n"
    )
    kill_when(argv, lambda: (work / "corpus.done").exists())
    (work / "corpus.done").unlink()  # killed after simulating, before the marker
    (work / ".timings.json.k1ll3d.tmp").write_text("{")
    (root / ".report.md.k1ll3d.tmp").write_text("#")
    kill_when(argv, lambda: any(work.glob("runs/fold0/*/checkpoint/state.json")))
    assert not (work / "eval").exists()
    kill_when(argv, lambda: (work / "eval" / "fold0").is_dir() and any((work / "eval" / "fold0").iterdir()))
    assert not (work / "eval" / "fold0" / "results.json").exists()
    (work / "eval" / "fold0" / ".results.csv.k1ll3d.tmp").write_text("run")
    reproduce(root, config=CONFIG)
    assert _outputs(root) == finished.outputs


def _run_every_command(root: Path, capsys: pytest.CaptureFixture[str]) -> list[str]:
    """Each "Recompute" line of report.md and the intro's reproduce line, with REPORT replaced by the
    report's folder, run as printed; returns them."""
    blocks = re.findall(r"Recompute:\n\n```\n(.*?)\n```", (root / "report.md").read_text(), flags=re.S)
    lines = list(dict.fromkeys(line for block in blocks for line in block.splitlines()))
    intro = (root / "report.md").read_text().split("\n")[2]
    lines.append(re.search(r"`(backchannel reproduce [^`]*)`", intro).group(1))  # type: ignore[union-attr]
    for line in lines:
        assert "REPORT" in line or line.startswith("backchannel report"), line
        code, _, err = run(capsys, *shlex.split(line.replace("REPORT", str(root)))[1:])
        assert code == 0, f"{line}\n{err}"
    return lines


def _same_json(a: Path, b: Path) -> bool:
    return json.dumps(json.loads(a.read_text()), sort_keys=True) == json.dumps(
        json.loads(b.read_text()), sort_keys=True
    )


def _same_metrics(ours: Path, theirs: Path) -> bool:
    """The same metrics.csv rows, all but the clock."""
    rows = [[r.split(",")[:7] for r in p.read_text().splitlines()] for p in (ours, theirs)]
    return rows[0] == rows[1]


@pytest.mark.slow
def test_every_command_the_report_prints_runs_as_printed_and_gives_its_numbers(
    finished: Finished, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each "Recompute" line of report.md, with REPORT replaced by the report's folder, runs as printed;
    the evaluation it recomputes is the report's own, number for number."""
    root = finished.base  # where the experiment ran: its dataset knows its corpus there
    if not (root / "index.html").exists():
        shutil.copytree(finished.whole, root)
    lines = _run_every_command(root, capsys)
    assert any(line.startswith("backchannel train ") for line in lines)
    assert any(line.startswith("backchannel evaluate ") and "--truth" in line for line in lines)
    assert _same_json(root / "recomputed" / "eval" / "fold0" / "results.json", root / "work/eval/fold0/results.json")
    for spec in CONFIG.models:  # trained alone as printed, as in the experiment's stacks
        ours, theirs = (root / part / "runs" / "fold0" / spec.name / "metrics.csv" for part in ("recomputed", "work"))
        assert _same_metrics(ours, theirs), spec.name
    shutil.rmtree(root / "recomputed")


@pytest.fixture(scope="module")
def kinds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("kinds") / "r"
    reproduce(root, config=KINDS)
    return root


def _gain(truth: dict[str, float], behaviour: dict[str, float]) -> str:
    """The report's cell of a true gain on the same windows, from results.json (a reference written here)."""
    gain, half = truth["value"] - behaviour["value"], 1.96 * truth["sem"]
    return f"{gain:+.2f} [{gain - half:+.2f}, {gain + half:+.2f}]"


@pytest.mark.slow
def test_the_experiment_of_several_kinds_is_the_same_pipeline(kinds: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Its stages in REPORT/work/kinds: both datasets, both learners on each, the laugh-only candidates (each
    laugh run's greedy and best rate policy) and the oracles replayed beside the policies of several kinds,
    the picks deployed; the report's table from those records; a rerun recomputes nothing."""
    home = kinds / "work" / "kinds"
    results = json.loads((home / "eval" / "fold0" / "results.json").read_text())
    laughs = json.loads((home / "eval-laugh" / "fold0" / "results.json").read_text())
    names = {m.name for m in KINDS.kinds.models}
    assert set(results["runs"]) == names | {"reference"} and set(laughs["runs"]) == names
    assert results["actions"] == ["none", "laugh", "nod", "head_shake", "smile", "verbal"]
    assert laughs["actions"] == ["none", "laugh"] and not (kinds / "work" / "eval").exists()  # no paper's
    assert all("truth" in p for r in results["runs"].values() for p in r["policies"].values())
    expected = set()
    for name, entry in laughs["runs"].items():
        head = laughs["headline_estimator"]  # the best rate policy by the headline estimate
        rates = [(p["estimates"][head], k) for k, p in entry["policies"].items() if p["kind"] == "rate"]
        supported = [x for x in rates if x[0].get("supported", True)] or rates
        expected |= {
            f"laughs only: {name} greedy",
            f"laughs only: {name} {max(supported, key=lambda x: x[0]['value'])[1]}",
        }
    extra = results["extra_truth"]
    assert {k for k in extra if k.startswith("laughs only: ")} == expected
    assert {"oracle: 5 kinds", "oracle: laughs only", "oracle timing, wrong kind"} <= set(extra)
    best = max(expected, key=lambda k: extra[k]["value"])
    deployed = json.loads((home / "deploy" / "fold0.json").read_text())
    assert deployed["laughs only"]["run"] == best and deployed["oracle"]["dialogs"] == KINDS.kinds.deployed_dialogs
    for d in deployed.values():  # paired with the behaviour on the same dialogs: one behaviour value
        assert d["behaviour_value"] == deployed["oracle"]["behaviour_value"]
        assert (
            abs(d["gain"] - (d["value"] - d["behaviour_value"])) < 1e-9 and d["gain_low"] < d["gain"] < d["gain_high"]
        )
    report = (kinds / "report.md").read_text()
    assert "## Beyond laughs: the selected policy of several kinds" in report and "figures/kinds_truth.png" in report
    row = next(line for line in report.splitlines() if line.startswith("| 0 |"))
    b = results["behavior"]["truth"]
    assert _gain(extra[best], b) in row and best.removeprefix("laughs only: ") in row
    if results["selected"] is not None:
        s = results["selected"]
        assert (
            f"{s['run']} / {s['policy']}" in row
            and _gain(results["runs"][s["run"]]["policies"][s["policy"]]["truth"], b) in row
        )
    before = (home / "eval" / "fold0" / "results.json").stat().st_mtime_ns
    reproduce(kinds, config=KINDS)
    assert (home / "eval" / "fold0" / "results.json").stat().st_mtime_ns == before


@pytest.mark.slow
def test_every_command_of_the_kinds_report_runs_as_printed(kinds: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The kinds report's commands run as printed: the step learners retrain to the same metrics, the
    laugh-only evaluation to the same numbers; the one of several kinds runs (its replays beside are the
    experiment's own: only ``reproduce`` recomputes them)."""
    lines = _run_every_command(kinds, capsys)
    assert lines[-1].startswith("backchannel reproduce ") and any(" --truth " in line for line in lines)
    fold = ("eval-laugh", "fold0", "results.json")
    assert _same_json(kinds / "recomputed" / "kinds" / Path(*fold), kinds / "work" / "kinds" / Path(*fold))
    trained = [line for line in lines if line.startswith("backchannel train ")]
    assert len(trained) == 2  # double-dqn on both datasets; supervised-decision has no train option
    for folder in ("runs/fold0/double-dqn", "runs-laugh/fold0/double-dqn"):
        assert _same_metrics(
            kinds / "recomputed" / "kinds" / folder / "metrics.csv", kinds / "work" / "kinds" / folder / "metrics.csv"
        )
    again = json.loads((kinds / "recomputed" / "kinds" / "eval" / "fold0" / "results.json").read_text())
    assert set(again["runs"]) == {m.name for m in KINDS.kinds.models} | {"reference"}
    shutil.rmtree(kinds / "recomputed")
