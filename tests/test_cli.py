"""The command line: help, extraction, and one clear error line with status 2 for every bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from backchannel import state_names

from cli_runner import run


def test_help_lists_subcommands(capsys) -> None:
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "features" in out
    code, out, _ = run(capsys, "features", "--help")
    assert code == 0 and "extract" in out and "names" in out


def test_console_script_runs() -> None:
    done = subprocess.run([sys.executable, "-m", "backchannel", "--version"], capture_output=True, text=True)
    assert done.returncode == 0 and "backchannel" in done.stdout


def test_names(capsys) -> None:
    code, out, _ = run(capsys, "features", "names")
    assert code == 0 and out.split() == state_names()
    code, out, _ = run(capsys, "features", "names", "--frames")
    assert out.split()[:2] == ["mfcc0", "mfcc1"] and len(out.split()) == 19


def test_extract_npy_csv_and_frames(capsys, tmp_path: Path, speech_path: Path) -> None:
    code, _, err = run(capsys, "features", "extract", str(speech_path), "--out", str(tmp_path / "s.npy"))
    assert code == 0 and "states x 209" in err and "resampled 22050 -> 16000 Hz" in err
    states = np.load(tmp_path / "s.npy")
    assert states.shape[1] == 209 and states.dtype == np.float32
    code, _, _ = run(capsys, "features", "extract", str(speech_path), "--frames", "--out", str(tmp_path / "f.csv"))
    assert code == 0
    header = (tmp_path / "f.csv").read_text().splitlines()[0]
    assert header.startswith("time_s,mfcc0,mfcc1") and header.endswith("confidence_delta")
    meta = json.loads((tmp_path / "f.csv.json").read_text())
    assert meta["kind"] == "frames" and meta["source"]["source_rate"] == 22050


def test_extract_with_config_file(capsys, tmp_path: Path, speech_path: Path) -> None:
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[features]\nf0_min = 75.0\nn_mels = 26\n")
    code, _, _ = run(
        capsys, "features", "extract", str(speech_path), "--config", str(cfg), "--out", str(tmp_path / "s.npy")
    )
    assert code == 0
    assert json.loads((tmp_path / "s.npy.json").read_text())["feature_config"]["n_mels"] == 26
    cfg.write_text("[features]\nf0_min = -1.0\n")
    code, _, err = run(
        capsys, "features", "extract", str(speech_path), "--config", str(cfg), "--out", str(tmp_path / "t.npy")
    )
    assert code == 2 and err.startswith(f"error: {cfg}: [features]: FeatureConfig.f0_max")
    cfg.write_text("[features]\nbogus = 1\n")
    code, _, err = run(
        capsys, "features", "extract", str(speech_path), "--config", str(cfg), "--out", str(tmp_path / "t.npy")
    )
    assert code == 2 and "no field(s) bogus" in err


def _bad_inputs(tmp: Path, speech: np.ndarray) -> dict[str, tuple[Path, list[str], str]]:
    """name -> (file, extra args, what the error must say)."""
    cases: dict[str, tuple[Path, list[str], str]] = {}
    cases["missing"] = (tmp / "missing.wav", [], "no such file")
    empty = tmp / "empty.wav"
    sf.write(empty, np.zeros(0, np.float32), 16000)
    cases["empty"] = (empty, [], "found none (empty file)")
    good = tmp / "good.wav"
    sf.write(good, speech[:32000], 16000, subtype="PCM_16")
    truncated = tmp / "truncated.wav"
    truncated.write_bytes(good.read_bytes()[:30000])
    cases["truncated"] = (truncated, [], "truncated WAV")
    text = tmp / "notes.wav"
    text.write_text("this is not audio\n" * 20)
    cases["not audio"] = (text, [], "expected WAV or FLAC audio")
    nan = tmp / "nan.wav"
    y = speech[:32000].copy()
    y[12345] = np.nan
    sf.write(nan, y, 16000, subtype="FLOAT")
    cases["nan"] = (nan, [], "sample 12345 (t=0.7716 s) is nan")
    inf = tmp / "inf.wav"
    y[12345] = np.inf
    sf.write(inf, y, 16000, subtype="FLOAT")
    cases["inf"] = (inf, [], "is inf")
    short = tmp / "short.wav"
    sf.write(short, speech[:12000], 16000)
    cases["short"] = (short, [], "a state needs at least 16000")
    stereo = tmp / "stereo.wav"
    sf.write(stereo, np.stack([speech[:32000]] * 2, axis=1), 16000)
    cases["no channel"] = (stereo, [], "has 2 channels; choose one")
    cases["bad channel"] = (stereo, ["--channel", "3"], "channel 3 does not exist; the file has 2 (0..1)")
    return cases


CASES = ["missing", "empty", "truncated", "not audio", "nan", "inf", "short", "no channel", "bad channel"]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_one_line_status_2_and_no_output(capsys, tmp_path: Path, speech: np.ndarray, case: str) -> None:
    path, extra, message = _bad_inputs(tmp_path, speech)[case]
    out = tmp_path / "out" / "states.npy"
    out.parent.mkdir()
    code, _, err = run(capsys, "features", "extract", str(path), *extra, "--out", str(out))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: ")
    assert message in lines[0]
    assert list(out.parent.iterdir()) == []  # nothing written, not even a temporary


def test_bad_output_paths(capsys, tmp_path: Path, speech_path: Path) -> None:
    code, _, err = run(capsys, "features", "extract", str(speech_path), "--out", str(tmp_path / "x.txt"))
    assert code == 2 and "output must end in .npy or .csv" in err
    code, _, err = run(capsys, "features", "extract", str(speech_path), "--out", str(tmp_path / "no" / "x.npy"))
    assert code == 2 and "does not exist" in err


def test_unknown_option_is_a_usage_error(capsys) -> None:
    code, _, err = run(capsys, "features", "extract", "--bogus")
    assert code == 2 and "No such option" in err
