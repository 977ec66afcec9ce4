"""The experiments as data: what ``ReproduceConfig.plan`` gives, the command each REPORT prints, and the
command line that reads it back (fast: nothing is run)."""

from __future__ import annotations

import shlex
from dataclasses import replace
from pathlib import Path
from typing import Any

import click
import pytest

from backchannel.cli import cli
from backchannel.errors import ParameterError
from backchannel.report import KIND_MODELS, ReproduceConfig


def _parsed(line: str) -> dict[str, Any]:
    """The options the ``reproduce`` command takes from ``line`` (parsed, not run)."""
    argv = shlex.split(line)
    assert argv[:2] == ["backchannel", "reproduce"], line
    command = cli.commands["reproduce"]
    with command.make_context("reproduce", argv[2:]) as ctx:
        return dict(ctx.params)


@pytest.mark.parametrize("experiments", [("paper",), ("kinds",), ("paper", "kinds")])
@pytest.mark.parametrize("quick", [False, True])
def test_the_printed_command_names_the_size_and_the_experiments(experiments: tuple[str, ...], quick: bool) -> None:
    config = replace(ReproduceConfig.quick() if quick else ReproduceConfig.full(), experiments=experiments)
    params = _parsed(config.command("sim", "REPORT"))
    assert params["quick"] is quick and params["out"] == Path("REPORT") and params["config_file"] is None
    named = {"paper": ("paper",), "kinds": ("kinds",), "all": ("paper", "kinds")}
    assert named[params["experiment"] or "paper"] == experiments


def test_a_size_of_ones_own_is_printed_as_its_config_file(tmp_path: Path) -> None:
    config = replace(ReproduceConfig.quick(), samples=1234, experiments=("kinds",))
    params = _parsed(config.command("sim", str(tmp_path)))
    assert params["config_file"] == tmp_path / "work" / "reproduce.toml" and params["experiment"] is None
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "reproduce.toml").write_text(config.to_toml())
    assert ReproduceConfig.from_toml(params["config_file"]) == config  # the experiments travel in the file


def test_the_plan_of_each_experiment() -> None:
    paper, kinds = replace(ReproduceConfig.quick(), experiments=("paper", "kinds")).plan()
    assert (paper.folder, [s.folder for s in paper.stages]) == ("", ["eval", "eval-paper"])
    assert paper.world is not None and paper.world.kinds == ("laugh",) and paper.models == ReproduceConfig().models
    assert [name for name, _ in kinds.datasets] == ["dataset", "dataset-laugh"]
    assert kinds.datasets[0][1].kinds.actions == kinds.world.kinds if kinds.world else False
    assert kinds.datasets[1][1].kinds.actions == ("laugh",)
    laughs, several = kinds.stages
    assert (laughs.dataset, laughs.truth_folds, several.baseline) == ("dataset-laugh", (), "eval-laugh")
    assert several.truth_folds == kinds.folds == ReproduceConfig.quick().kinds.folds
    assert kinds.models == KIND_MODELS and kinds.deployed_dialogs == ReproduceConfig.quick().kinds.deployed_dialogs
    decision = next(s for s in KIND_MODELS if s.transitions == "decision")
    trained = kinds.train_config(decision, 1)
    assert (trained.transitions, trained.fold, trained.samples) == ("decision", 1, kinds.samples)
    assert trained.eval_every == kinds.samples and trained.target_update == 100  # as beyond-laughs trained them
    assert ReproduceConfig().plan("my-corpus")[0].world is None  # a corpus of one's own


def test_a_bad_choice_of_experiments_is_refused_before_any_work() -> None:
    with pytest.raises(ParameterError, match="built-in simulated world only"):
        replace(ReproduceConfig(), experiments=("kinds",)).plan("my-corpus")
    with pytest.raises(ParameterError, match="unknown"):
        replace(ReproduceConfig(), experiments=("laughs",)).plan()
    with pytest.raises(click.BadParameter):
        _parsed("backchannel reproduce --experiment laughs --out R")
