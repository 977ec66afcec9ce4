"""Inputs a new user tries that once gave a traceback or slipped through (issue 31, item 7): each is now a
one-line error naming the file and what was wrong, exit status 2 (or, for a corpus problem, its summary)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from cli_runner import run


def one_line_error(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """The error line of a command that must fail with status 2, one line and no traceback."""
    code, _, err = run(capsys, *args)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, err)
    return lines[0]


def test_agent_run_refuses_a_bad_seed_and_folders_for_files(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_args = ["agent", "run", str(runs["mlp"]), "--audio", str(runs["wav"])]
    out = str(tmp_path / "d.csv")
    assert one_line_error(capsys, *run_args, "--out", out, "--seed", "-1") == (
        "error: --seed -1: expected an integer 0..2**64-1"
    )
    folder = tmp_path / "folder"
    folder.mkdir()
    assert one_line_error(capsys, *run_args, "--out", str(folder)) == (
        f"error: {folder}: --out must be a file to write, found a folder"
    )
    assert one_line_error(capsys, *run_args, "--out", out, "--mix", str(folder)) == (
        f"error: {folder}: --mix must be a file to write, found a folder"
    )
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    line = one_line_error(capsys, "agent", "run", str(empty), "--audio", str(runs["wav"]), "--out", out)
    assert line.startswith(f"error: {empty}: an empty file (0 bytes), not an ONNX model")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.onnx", "folder"], "a refused run wrote something"


def test_agent_run_refuses_audio_too_short_for_one_step(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    short = tmp_path / "short.wav"
    sf.write(short, np.zeros(300, np.float32), 16000, subtype="PCM_16")  # 18.75 ms: under one 25 ms step
    line = one_line_error(
        capsys, "agent", "run", str(runs["mlp"]), "--audio", str(short), "--out", str(tmp_path / "d.csv")
    )
    assert line == f"error: {short}: audio is 300 samples (0.019 s) long; a decision needs one step of 400 (0.025 s)"
    enough = tmp_path / "enough.wav"
    sf.write(enough, np.zeros(400, np.float32), 16000, subtype="PCM_16")
    code, _, err = run(
        capsys, "agent", "run", str(runs["mlp"]), "--audio", str(enough), "--out", str(tmp_path / "d.csv")
    )
    assert code == 0, err
    assert len((tmp_path / "d.csv").read_text().splitlines()) == 2  # the header and the one step


def test_export_and_reproduce_refuse_the_wrong_kind_of_output(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "model.onnx"
    folder.mkdir()
    assert one_line_error(capsys, "export", str(runs["mlp"]), "--out", str(folder)) == (
        f"error: {folder}: --out must be a file to write, found a folder"
    )
    file = tmp_path / "report"
    file.write_text("notes\n")
    assert one_line_error(capsys, "reproduce", "--quick", "--out", str(file)) == (
        f"error: {file}: --out must be a folder, found a file"
    )
    assert file.read_text() == "notes\n"


def test_a_stereo_speaker_file_in_a_folder_corpus_asks_which_channel(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    corpus = tmp_path / "corpus"
    shutil.copytree(runs["wav"].parent.parent, corpus)
    speaker = runs["wav"].name  # S1_B.wav of the first dialog
    audio, rate = sf.read(corpus / runs["wav"].parent.name / speaker, dtype="float32")
    sf.write(corpus / runs["wav"].parent.name / speaker, np.stack([audio, audio], axis=1), rate, subtype="PCM_16")
    s = speaker.removesuffix(".wav")
    line = one_line_error(capsys, "corpus", "inspect", str(corpus), "--strict")
    assert f"audio of {s}: {speaker} has 2 channels; say which is {s}'s" in line and "corpus.toml" in line
    toml = (corpus / "corpus.toml").read_text()
    (corpus / "corpus.toml").write_text(
        toml.replace(f'{s} = "{speaker}"', f'{s} = {{ file = "{speaker}", channel = 1 }}', 1)
    )
    code, _, err = run(capsys, "corpus", "inspect", str(corpus), "--strict")
    assert code == 0, err


def test_a_corpus_of_one_session_is_refused_at_dataset_build(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from backchannel.sim import SimConfig, simulate_corpus

    corpus = tmp_path / "corpus"
    simulate_corpus(corpus, config=SimConfig(dialogs=1, sessions=1, minutes=0.25), seed=3, workers=1)
    out = tmp_path / "dataset"
    line = one_line_error(capsys, "dataset", "build", str(corpus), "--out", str(out))
    assert line.startswith(f"error: {corpus}: one session (S1); leave-one-session-out folds need at least two")
    assert not out.exists()
