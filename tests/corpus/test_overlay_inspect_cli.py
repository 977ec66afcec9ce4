"""User overlays, the inspect summary and its JSON schema, the corpus CLI and the timeline plot."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pympi import Elan

from backchannel.corpus import SCHEMA, read_corpus, summarize

from cli_runner import run


@pytest.fixture()
def overlay(tmp_path: Path) -> Path:
    folder = tmp_path / "overlay"
    folder.mkdir()
    (folder / "Ses01F_impro01.csv").write_text(
        "speaker,kind,start,end,text\nF,gaze,1.0,4.0,\nM,gaze,2.0,3.0,\nSes01_M,smile,5.0,6.0,\nF,laugh,99,100,\n"
    )
    eaf = Elan.Eaf()
    eaf.add_tier("M smile")
    eaf.add_annotation("M smile", 8000, 9000, "smile")
    eaf.to_file(str(folder / "Ses03M_impro05a.eaf"))
    (folder / "tiers.toml").write_text('[tiers]\n"{speaker} smile" = "smile"\n')
    (folder / "Ses09X_impro01.csv").write_text("speaker,kind,start,end\n")
    return folder


def test_overlay_adds_gaze_and_smiles(iemocap, overlay: Path) -> None:
    root, _ = iemocap
    corpus = read_corpus(root, overlay=overlay)
    d = corpus.dialog("Ses01F_impro01")
    assert [(e.start, e.end) for e in d.speaker("Ses01_F").of("gaze")] == [(1.0, 4.0)]
    assert [(e.start, e.end) for e in d.speaker("Ses01_M").of("smile")] == [(5.0, 6.0)]
    assert any("starts after the audio ends" in p.message for p in d.problems)
    assert [(e.start, e.end) for e in corpus.dialog("Ses03M_impro05a").speaker("Ses03_M").of("smile")] == [(8.0, 9.0)]
    assert any("Ses09X_impro01" in p.message for p in corpus.problems)
    summary = summarize(corpus)
    assert "mutual_gaze" in summary["connection_events"]["present"]
    assert "smile" in summary["connection_events"]["present"]


def test_summary_schema_and_figures(iemocap) -> None:
    root, truth = iemocap
    summary = summarize(read_corpus(root))
    assert summary["schema"] == SCHEMA
    assert set(summary) >= {
        "name", "format", "root", "dialogs", "sessions", "speakers", "hours", "events", "laugh_step_fraction",
        "untimed_lines", "per_speaker", "connection_events", "problems", "problem_counts",
    }  # fmt: skip
    assert summary["dialogs"] == 3 and summary["untimed_lines"] == 2
    assert summary["hours"] == pytest.approx(sum(t.duration for t in truth.values()) / 3600, abs=1e-3)
    f = summary["per_speaker"]["Ses01_F"]
    assert f["events"]["laugh"]["count"] == 2
    assert f["events"]["laugh"]["seconds"] == pytest.approx(1.6 + 0.81, abs=1e-3)
    # laugh steps: 25 ms steps overlapping 10.9-12.5 and 16.1-16.91 s
    assert f["laugh_steps"] == 64 + 33 and f["steps"] == int(truth["Ses01F_impro01"].duration / 0.025)
    assert summary["connection_events"]["missing"] == ["mutual_gaze", "smile"]
    assert summary["problem_counts"]["error"] == 1
    # per dialog: each speaker's audio file and channel, the channel map IEMOCAP decided and how sure it was
    dialogs = {d["id"]: d for d in summary["per_dialog"]}
    assert set(dialogs) == set(truth)
    first = dialogs["Ses01F_impro01"]
    assert first["duration_s"] == pytest.approx(truth["Ses01F_impro01"].duration, abs=1e-3)
    by_id = {s["id"]: s for s in first["speakers"]}
    assert set(by_id) == {"Ses01_F", "Ses01_M"} and by_id["Ses01_F"]["events"]["laugh"] == 2
    assert by_id["Ses01_F"]["audio"].endswith(".wav") and {s["channel"] for s in first["speakers"]} == {0, 1}
    assert set(first["channel_map"]) == {"Ses01_F", "Ses01_M"}
    assert {"how", "score", "probed_s"} <= set(first["channel_decision"])
    # every problem belongs to a dialog read, but the broken, skipped dialog's, which is the corpus's
    assert sum(len(d["problems"]) for d in dialogs.values()) == len(summary["problems"]) - 1
    assert summary["problems"][0]["where"] == "Ses05F_impro01" and "Ses05F_impro01" not in dialogs
    json.dumps(summary)


def test_inspect_cli_exit_status(capsys, iemocap, tmp_path: Path) -> None:
    root, _ = iemocap
    code, out, _ = run(capsys, "corpus", "inspect", str(root), "--json")
    assert code == 1  # problems were found (and reported)
    assert json.loads(out)["dialogs"] == 3
    code, out, _ = run(capsys, "corpus", "inspect", str(root))
    assert code == 1 and "3 dialogs, 3 sessions, 6 speakers" in out and "missing: mutual_gaze, smile" in out
    code, _, err = run(capsys, "corpus", "inspect", str(root), "--strict")
    assert code == 2 and err.startswith("error: Ses05F_impro01: ")
    code, _, err = run(capsys, "corpus", "inspect", str(tmp_path / "nothing"))
    assert code == 2 and "no such corpus folder" in err


def test_inspect_clean_corpus_exits_0(capsys, tmp_path: Path) -> None:
    import numpy as np

    from backchannel.corpus import FolderCorpusWriter

    from test_folder import _record

    writer = FolderCorpusWriter(tmp_path / "c", name="clean")
    writer.write(_record("d1", "s1", stereo=False, rng=np.random.default_rng(0)))
    code, out, _ = run(capsys, "corpus", "inspect", str(tmp_path / "c"), "--format", "folder")
    assert code == 0 and "problems: 0 errors, 0 warnings" in out


def test_plot_writes_a_png(capsys, iemocap, tmp_path: Path) -> None:
    root, _ = iemocap
    out = tmp_path / "timeline.png"
    code, _, _ = run(
        capsys, "corpus", "plot", str(root), "Ses01F_impro01", "--out", str(out), "--start", "0", "--end", "20"
    )
    assert code == 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20000
    code, _, err = run(capsys, "corpus", "plot", str(root), "Nope", "--out", str(out))
    assert code == 2 and "no dialog 'Nope'" in err
    code, _, err = run(
        capsys, "corpus", "plot", str(root), "Ses01F_impro01", "--out", str(out), "--start", "30", "--end", "10"
    )
    assert code == 2 and "must satisfy 0 <= start < end" in err
