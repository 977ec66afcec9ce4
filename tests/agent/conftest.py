"""Small trained laugh models on a simulated corpus and untrained five-kind ones, shared by the agent's tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from agent_fixtures import agent_run_onsets, kind_model_folder, user_audio
from backchannel.dataset import build_dataset
from backchannel.learn import LearnerConfig, TrainConfig, train
from backchannel.sim import SimConfig, simulate_corpus


@pytest.fixture(scope="session")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("agent")
    simulate_corpus(root / "c", config=SimConfig(dialogs=2, sessions=2, minutes=0.5), seed=5, workers=1)
    build_dataset(root / "c", root / "d", warn=lambda m: None)
    out = {}
    for model in ("mlp", "fc-lstm"):
        config = TrainConfig(
            model=model,  # type: ignore[arg-type]
            learner=LearnerConfig(kind="dqn"),
            samples=2000,
            batch=64,
            sequences=4,
            seq_len=20,
            eval_every=1000,
            eval_rows=1000,
            target_update=20,
            lr=1e-3,
            fold=0,
        )
        train(root / "d", root / model, config, tensorboard=False)
        out[model] = root / model
    out["wav"] = next((root / "c").glob("*/*.wav"))
    out["dataset"] = root / "d"
    return out


@pytest.fixture(scope="session")
def kind_runs(runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Model folders of an untrained MLP and FC-LSTM over none and the five kinds (no training needed)."""
    root = tmp_path_factory.mktemp("kinds")
    audio = user_audio(runs["wav"], 30.0)
    return {kind: kind_model_folder(root / kind, kind, audio) for kind in ("mlp", "fc-lstm")}


@pytest.fixture(params=["asgi", "picows"])
def transport(request: pytest.FixtureRequest) -> str:
    """The server tests' transports: the ASGI app in process, or ``serve`` (picows) over loopback."""
    return str(request.param)


@pytest.fixture(scope="session")
def kinds_model(speech: np.ndarray, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained FC-LSTM over none and the five kinds (every kind acts somewhere on speech): the adapters' tests'."""
    return kind_model_folder(tmp_path_factory.mktemp("adapters") / "kinds", "fc-lstm", speech)


@pytest.fixture(scope="session")
def speech_wav(speech: np.ndarray, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 s of the espeak-ng speech at 16 kHz, 16-bit."""
    path = tmp_path_factory.mktemp("speech16") / "speech.wav"
    sf.write(path, speech[: 10 * 16000], 16000, subtype="PCM_16")
    return path


@pytest.fixture(scope="session")
def dialog_user(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The user's channel (speaker A) of a 12 s simulated dialog."""
    root = tmp_path_factory.mktemp("dialog")
    simulate_corpus(root, config=SimConfig(dialogs=1, sessions=1, minutes=0.2), seed=11, workers=1)
    return next(root.glob("*/*_A.wav"))


@pytest.fixture(params=["speech_wav", "dialog_user"])
def agent_run_case(
    request: pytest.FixtureRequest, kinds_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> tuple[list[dict[str, str]], np.ndarray, int]:
    """``agent run``'s onset rows (threshold 0) on the espeak-ng speech or on a dialog's user channel, and that
    audio's 16-bit PCM (samples, channels) and rate: what an adapter must give on the same audio."""
    wav = request.getfixturevalue(request.param)
    rows = agent_run_onsets(capsys, kinds_model, wav, tmp_path / "decisions.csv")
    assert len(rows) >= 5 and len({r["kind_onset"] for r in rows}) >= 3
    pcm, rate = sf.read(wav, dtype="int16", always_2d=True)
    return rows, pcm, rate
