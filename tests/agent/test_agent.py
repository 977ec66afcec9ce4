"""The live agent: streaming equals batch, any chunking acts the same, the model travels, ONNX equals PyTorch."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch

from agent_fixtures import user_audio
from backchannel import CheckpointError
from backchannel.agent import Agent, export_onnx, load_agent_model
from backchannel.features import extract_states
from backchannel.learn import load_policy


def stream(agent: Agent, audio: np.ndarray, seed: int) -> list:
    rng = np.random.default_rng(seed)
    decisions, at = [], 0
    while at < len(audio):
        n = int(rng.integers(1, 2000))
        decisions += agent.push(audio[at : at + n])
        at += n
    return decisions


def acts(decisions: list) -> list[tuple[int, bool, bool, bool]]:
    return [(d.step, d.laughing, d.onset, d.chosen) for d in decisions]


def q_of(decisions: list) -> np.ndarray:
    return np.array([[d.q_silent, d.q_laugh] for d in decisions])


@pytest.mark.parametrize("kind", ["mlp", "fc-lstm"])
def test_streaming_equals_batch_and_any_chunking_acts_the_same(runs: dict[str, Path], kind: str) -> None:
    audio = user_audio(runs["wav"])
    a = stream(Agent(runs[kind], seed=1), audio, seed=0)
    b = stream(Agent(runs[kind], seed=1), audio, seed=1)
    assert [d.step for d in a] == list(range(len(audio) // 400))  # one decision per 25 ms step
    assert acts(a) == acts(b)  # the same decisions (draws included) whatever the chunks
    np.testing.assert_allclose(q_of(a), q_of(b), atol=1e-6, equal_nan=True)
    # the Q-values equal the network over the batch features of the whole recording, state carried
    net = load_policy(runs[kind])
    x = torch.from_numpy(extract_states(audio))
    with torch.no_grad():
        q = (net(x[None])[0][0] if net.recurrent else net(x)[0]).numpy()
    got = np.array([[d.q_silent, d.q_laugh] for d in a if np.isfinite(d.q_silent)])
    assert got.shape == q.shape
    np.testing.assert_allclose(got, q, atol=1e-5)
    assert all(not d.laughing for d in a[:39])  # no state, no laugh, before 1 s of history


def test_pcm_bytes_make_the_same_steps_as_arrays(runs: dict[str, Path]) -> None:
    """What a server receives (PCM bytes, any frame size, arrays between them) makes the very steps that
    int16 arrays make: the unfinished step kept as bytes, then taken up by an array push, and back."""
    pcm = (np.clip(user_audio(runs["wav"])[:40000], -1, 1) * 32767).astype("<i2")
    agent = Agent(runs["mlp"])
    ours, theirs = agent.stream, Agent(runs["mlp"]).stream
    rng = np.random.default_rng(0)
    at, pushes = 0, 0
    while at < len(pcm):
        chunk = pcm[at : at + int(rng.integers(1, 1500))]
        at += len(chunk)
        mine = ours.hear_pcm(chunk.tobytes()) if rng.random() < 0.8 else ours.hear(chunk)
        want = theirs.hear(chunk)
        assert mine.dtype == np.float32 and mine.shape == want.shape and np.array_equal(mine, want)
        pushes += len(want) > 0
    assert pushes > 20 and ours.steps == 0  # steps made, none acted on


def test_laughs_follow_the_action_model(runs: dict[str, Path]) -> None:
    audio = user_audio(runs["wav"], 30.0)
    agent = Agent(runs["mlp"], threshold=0.0, seed=2)  # chooses to laugh everywhere: only the gate limits it
    d = stream(agent, audio, seed=0)
    laughing = np.array([x.laughing for x in d])
    starts = np.flatnonzero(np.diff(np.concatenate([[0], laughing.astype(int)])) == 1)
    ends = np.flatnonzero(np.diff(np.concatenate([laughing.astype(int), [0]])) == -1)
    assert len(starts) >= 3
    assert [x.step for x in d if x.onset] == list(starts)
    gap = int(agent.actions.gaps[0])
    assert np.all(starts[1:] - ends[:-1] - 1 >= gap)  # never within the minimum gap of the last laugh
    lengths = ends - starts + 1
    assert np.all(lengths <= agent.actions.max_steps)


def test_the_model_folder_travels_without_the_dataset(runs: dict[str, Path], tmp_path: Path) -> None:
    moved = tmp_path / "run"
    shutil.copytree(runs["fc-lstm"] / "model", moved / "model")
    meta = json.loads((moved / "model" / "model.json").read_text())
    meta["dataset"] = str(tmp_path / "gone")
    (moved / "model" / "model.json").write_text(json.dumps(meta))
    model = load_agent_model(moved)
    assert model.features.sample_rate == 16000 and model.actions.gaps[0] > 0
    # an older folder without the agent spec and without its dataset: a clear error
    del meta["agent"]
    (moved / "model" / "model.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="no 'agent' section"):
        load_agent_model(moved)


@pytest.mark.parametrize("kind", ["mlp", "fc-lstm"])
def test_onnx_export_equals_pytorch_and_acts_the_same(runs: dict[str, Path], kind: str, tmp_path: Path) -> None:
    report = export_onnx(runs[kind], tmp_path / "m.onnx", check_steps=2000)
    assert report["max_abs_difference"] <= 1e-5 and report["checked_steps"] == 2000
    audio = user_audio(runs["wav"], 8.0)
    torch_side = stream(Agent(runs[kind], seed=3), audio, seed=0)
    onnx_side = stream(Agent(tmp_path / "m.onnx", seed=3), audio, seed=0)
    assert acts(torch_side) == acts(onnx_side)
    np.testing.assert_allclose(q_of(onnx_side), q_of(torch_side), atol=1e-4, equal_nan=True)


def test_a_file_that_is_not_a_model_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="x.onnx: not a loadable ONNX model"):
        load_agent_model(bad)


def test_agent_run_and_export_on_the_command_line(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import csv

    from cli_runner import run

    def read(path: Path) -> list[dict[str, str]]:
        with path.open() as f:
            return list(csv.DictReader(f))

    short = tmp_path / "user.wav"
    sf.write(short, user_audio(runs["wav"], 6.0), 16000)
    code, _, err = run(
        capsys,
        "agent",
        "run",
        str(runs["fc-lstm"]),
        "--audio",
        str(short),
        "--out",
        str(tmp_path / "d.csv"),
        "--mix",
        str(tmp_path / "mix.wav"),
        "--threshold",
        "0",  # laugh wherever the gate allows, so that there is something to hear
    )
    assert code == 0, err
    rows = read(tmp_path / "d.csv")
    assert len(rows) == 240 and rows[0].keys() >= {"time_s", "laughing", "onset", "q_silent", "q_laugh"}
    assert rows[-1]["time_s"] == "6.000" and rows[0]["q_silent"] == "" and rows[-1]["q_silent"] != ""
    mixed, rate = sf.read(tmp_path / "mix.wav")
    assert mixed.shape == (96000, 2) and rate == 16000
    laughing = np.array([int(r["laughing"]) for r in rows], bool)
    heard = np.abs(mixed[:, 1]).reshape(240, 400).max(axis=1) > 0
    assert laughing.sum() > 20 and not heard[~laughing].any()  # silent wherever the agent does not laugh
    assert heard[laughing].mean() > 0.5

    code, _, err = run(capsys, "export", str(runs["fc-lstm"]), "--to", "onnx", "--out", str(tmp_path / "m.onnx"))
    assert code == 0 and "state in / state out" in err
    code, _, err = run(
        capsys,
        "agent",
        "run",
        str(tmp_path / "m.onnx"),
        "--audio",
        str(short),
        "--out",
        str(tmp_path / "o.csv"),
        "--threshold",
        "0",
    )
    assert code == 0, err
    again = read(tmp_path / "o.csv")
    assert [r["laughing"] for r in again] == [r["laughing"] for r in rows]
    # a stereo recording needs its user's channel named
    stereo = tmp_path / "stereo.wav"
    sf.write(stereo, np.zeros((16000, 2), np.float32), 16000)
    code, _, err = run(
        capsys, "agent", "run", str(runs["mlp"]), "--audio", str(stereo), "--out", str(tmp_path / "s.csv")
    )
    assert code == 2 and "stereo.wav: has 2 channels; choose one" in err and not (tmp_path / "s.csv").exists()
