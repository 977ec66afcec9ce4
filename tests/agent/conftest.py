"""A small trained MLP and FC-LSTM on a simulated corpus, shared by the agent's tests."""

from __future__ import annotations

from pathlib import Path

import pytest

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
