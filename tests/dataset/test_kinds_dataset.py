"""A dataset of several backchannel kinds, from the corpus of the world of kinds to a trained K-action policy."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig, gate_trace
from backchannel.dataset import (
    ArrayTrajectory,
    Dataset,
    DatasetConfig,
    build_dataset,
    dataset_from_arrays,
    dataset_summary,
    format_dataset_summary,
    kind_shares,
)
from backchannel.learn import LearnerConfig, NetworkPolicy, TrainConfig, load_policy, train
from backchannel.sim import SimConfig, simulate_corpus
from backchannel.sim._truth import deployed_values_many

from cli_runner import run

# DatasetConfig().hash() before kinds existed (fe154cb): a laugh dataset keeps its identity and caches
LAUGH_CONFIG_HASH = "d9f05b77575a4b02"


def test_a_laugh_dataset_keeps_its_identity() -> None:
    assert DatasetConfig().hash() == LAUGH_CONFIG_HASH
    assert "kinds" not in DatasetConfig().to_dict()
    config = DatasetConfig(kinds=ActionsConfig(actions=ACTION_KINDS))
    assert DatasetConfig.from_dict(config.to_dict()) == config
    assert config.hash() != LAUGH_CONFIG_HASH


@pytest.fixture(scope="module")
def kinds_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("kinds")
    world = SimConfig(kinds=ACTION_KINDS, dialogs=6, minutes=1.0)
    corpus = simulate_corpus(root / "corpus", config=world, seed=0, workers=1)
    config = DatasetConfig(kinds=ActionsConfig(actions=ACTION_KINDS))
    return build_dataset(corpus, root / "kinds", config=config, workers=1), build_dataset(
        corpus, root / "laugh", workers=1
    )


def test_the_logged_codes_are_kinds_the_gate_can_produce(kinds_dataset: tuple[Path, Path]) -> None:
    ds, laugh = Dataset(kinds_dataset[0]), Dataset(kinds_dataset[1])
    assert ds.action_names == ("none", *ACTION_KINDS) and ds.n_actions == 6
    assert laugh.n_actions == 2 and laugh.kinds == ActionsConfig()
    codes = np.asarray(ds.actions)
    assert set(np.unique(codes).tolist()) >= {0, 1, 2, 4}  # none, laughs, nods and smiles at least
    lengths = np.array([t.length for t in ds.trajectories])
    speaking = ds.agent_speaking(slice(None))
    assert 0.1 < speaking.mean() < 0.9
    model = ActionModel.fit(codes, lengths, speaking, config=ds.kinds)
    current, elapsed, silent = gate_trace(codes, lengths)
    p = model.probabilities(np.full((len(codes), 5), 1e-3), current, elapsed, silent, speaking)
    assert (p[np.arange(len(codes)), codes] > 0).all()  # every logged action possible: gaps, listening rule
    # the laugh codes of the kinds dataset are laughs of the laugh dataset (priority never invents one)
    assert not ((codes == 1) & (np.asarray(laugh.actions) == 0)).any()


def _steps_and_onsets(ds: Dataset) -> tuple[Counter[int], Counter[int]]:
    """Per action code, its steps and its bouts' first steps, counted row by row in each trajectory."""
    steps: Counter[int] = Counter()
    onsets: Counter[int] = Counter()
    for t in ds.trajectories:
        before = None
        for code in np.asarray(ds.actions[t.rows]).tolist():
            steps[code] += 1
            onsets[code] += code != 0 and code != before
            before = code
    return steps, onsets


@pytest.mark.parametrize("which", [0, 1], ids=["five kinds", "laughs"])
def test_info_gives_each_kind_its_share_of_steps_and_onsets(
    kinds_dataset: tuple[Path, Path], capsys: pytest.CaptureFixture[str], which: int
) -> None:
    ds = Dataset(kinds_dataset[which])
    steps, onsets = _steps_and_onsets(ds)
    all_onsets = sum(onsets.values())
    code, out, err = run(capsys, "dataset", "info", str(ds.path), "--json")
    assert code == 0, err
    table = json.loads(out)["kinds"]
    assert (
        [row["kind"] for row in table] == list(ds.action_names[1:]) == (list(ACTION_KINDS) if which == 0 else ["laugh"])
    )
    for k, row in enumerate(table, start=1):
        assert (row["steps"], row["onsets"]) == (steps[k], onsets[k]) and onsets[k] > 0
        assert row["step_share"] == pytest.approx(steps[k] / len(ds), rel=1e-12)
        assert row["onset_share"] == pytest.approx(onsets[k] / all_onsets, rel=1e-12)
    code, text, _ = run(capsys, "dataset", "info", str(ds.path))
    assert code == 0 and text.strip() == format_dataset_summary(dataset_summary(ds))
    for k, row in enumerate(table, start=1):
        line = next(line for line in text.splitlines() if line.startswith(f"{row['kind']} "))
        assert line.split() == [
            row["kind"],
            f"{steps[k]:,}",
            f"{100 * steps[k] / len(ds):.2f}",
            "%",
            f"{onsets[k]:,}",
            f"{100 * onsets[k] / all_onsets:.2f}",
            "%",
        ]
    assert "laugh steps" not in text


def test_a_bout_at_a_trajectory_start_is_an_onset(tmp_path: Path) -> None:
    """The next trajectory's rows follow the last one's: a bout at its first row is its own, an onset."""
    kinds = ActionsConfig(actions=("laugh", "nod"))
    codes = [[0, 1, 1], [1, 1, 0, 2, 2, 0, 2], [2, 0]]
    trajectories = [
        ArrayTrajectory(np.zeros((len(c), 2), np.float32), np.array(c, np.uint8), np.zeros(len(c), np.float32), "s")
        for c in codes
    ]
    ds = Dataset(dataset_from_arrays(tmp_path / "ds", trajectories, kinds=kinds))
    steps, onsets = _steps_and_onsets(ds)
    assert (onsets[1], onsets[2]) == (2, 3)
    assert [(row["steps"], row["onsets"]) for row in kind_shares(ds)] == [(steps[1], onsets[1]), (steps[2], onsets[2])]


@pytest.mark.parametrize("learner", ["bcq", "double-dqn"])
def test_every_learner_takes_k_actions(kinds_dataset: tuple[Path, Path], tmp_path: Path, learner: str) -> None:
    ds = Dataset(kinds_dataset[0])
    for transitions in ("step", "decision"):
        config = TrainConfig(
            model="mlp", learner=LearnerConfig(kind=learner), samples=1024, eval_every=1024, transitions=transitions
        )
        status = train(ds.path, tmp_path / transitions, config, tensorboard=False)
        assert status["status"] == "finished" and load_policy(tmp_path / transitions).config.actions == 6


def test_a_network_learns_k_actions_and_acts_in_the_world(kinds_dataset: tuple[Path, Path], tmp_path: Path) -> None:
    ds = Dataset(kinds_dataset[0])
    config = TrainConfig(model="mlp", learner=LearnerConfig(kind="cql"), samples=2048, eval_every=2048)
    train(ds.path, tmp_path / "run", config, tensorboard=False)
    net = load_policy(tmp_path / "run")
    assert net.config.actions == 6
    lengths = np.array([t.length for t in ds.trajectories])
    model = ActionModel.fit(np.asarray(ds.actions), lengths, ds.agent_speaking(slice(None)), config=ds.kinds)
    policy = NetworkPolicy(net, model)
    values = deployed_values_many([policy], config=SimConfig(kinds=ACTION_KINDS, minutes=0.5), dialogs=2, seed=0)
    assert values.shape == (1, 2) and np.isfinite(values).all()
