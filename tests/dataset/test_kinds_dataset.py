"""A dataset of several backchannel kinds, from the corpus of the world of kinds to a trained K-action policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig, gate_trace
from backchannel.dataset import Dataset, DatasetConfig, build_dataset
from backchannel.learn import LearnerConfig, TrainConfig, load_policy, train
from backchannel.learn._policy import KindNetworkPolicy
from backchannel.sim import SimConfig, simulate_corpus
from backchannel.sim._truth import deployed_values_many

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
    policy = KindNetworkPolicy(net, model)
    values = deployed_values_many([policy], config=SimConfig(kinds=ACTION_KINDS, minutes=0.5), dialogs=2, seed=0)
    assert values.shape == (1, 2) and np.isfinite(values).all()
