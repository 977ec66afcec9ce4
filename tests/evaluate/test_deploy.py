"""``simulate deploy``: a trained policy deployed over new dialogs of new persons, paired with the recorded
behaviour in the same world."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from backchannel.dataset import build_dataset
from backchannel.errors import ParameterError
from backchannel.evaluate import deploy
from backchannel.learn import LearnerConfig, TrainConfig, train
from backchannel.sim import SimConfig, deployed_values_many, simulate_corpus

from cli_runner import run

WORLD = SimConfig(dialogs=4, minutes=0.5, sessions=2)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("deploy")
    simulate_corpus(root / "corpus", config=WORLD, seed=3, workers=1)
    build_dataset(root / "corpus", root / "dataset", workers=1, warn=lambda m: None)
    config = TrainConfig(model="mlp", learner=LearnerConfig(kind="dqn"), samples=2048, eval_every=1024, lr=1e-3)
    train(root / "dataset", root / "run", config, tensorboard=False)
    return root / "run"


def test_the_deployment_is_paired_with_the_behaviour_of_the_same_dialogs(trained: Path) -> None:
    found = deploy(trained, dialogs=2, seed=11, minutes=0.4)
    assert found.run == "run" and found.policy == "greedy" and found.threshold == 0.5
    assert found.dialogs == 2 and found.minutes == 0.4
    # the behaviour met exactly the dialogs it meets alone (the world of the run's corpus, the seed's persons)
    alone = deployed_values_many(
        [None], config=WORLD.__class__(**{**WORLD.__dict__, "minutes": 0.4}), dialogs=2, seed=11
    )
    assert found.behaviour_value == pytest.approx(float(alone[0].mean()), abs=1e-12)
    assert found.gain == pytest.approx(found.value - found.behaviour_value, abs=1e-9)  # a mean of paired differences
    assert found.gain_low <= found.gain <= found.gain_high and found.value_low <= found.value <= found.value_high
    assert found.laughs_per_minute >= 0
    assert math.isnan(found.onsets_in_opportunity) or 0 <= found.onsets_in_opportunity <= 1
    # a policy that (almost) never acts: no onsets, and its value is what it is, not the behaviour's
    silent = deploy(trained, threshold=1 - 1e-12, dialogs=2, seed=11, minutes=0.4)
    assert silent.laughs_per_minute == 0 and math.isnan(silent.onsets_in_opportunity)
    assert silent.behaviour_value == found.behaviour_value


def test_the_command_prints_one_json_object_and_refuses_a_rate_without_its_threshold(
    trained: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["simulate", "deploy", str(trained), "--dialogs", "2", "--seed", "11", "--minutes", "0.4", "--json"]
    code, out, err = run(capsys, *args)
    assert code == 0, err
    found = json.loads(out)
    assert {"value", "behaviour_value", "gain", "gain_low", "gain_high", "laughs_per_minute"} <= set(found)
    assert np.isfinite(found["gain"]) and found == json.loads(
        json.dumps(deploy(trained, dialogs=2, seed=11, minutes=0.4).to_dict())
    )
    code, _, err = run(capsys, "simulate", "deploy", str(trained), "--policy", "rate-0.05", "--dialogs", "2")
    assert code == 2 and "error: --policy rate-0.05: its threshold is set by an evaluation" in err
    with pytest.raises(ParameterError, match="--dialogs 1"):
        deploy(trained, dialogs=1)
