"""The settings options of train and evaluate are their configs' fields: each default the field's, and
``--config FILE.toml`` the same config as the options that spell it."""

from __future__ import annotations

import dataclasses
import inspect
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import click
import pytest

from backchannel._options import FieldOption
from backchannel.cli import cli
from backchannel.errors import ParameterError
from backchannel.evaluate import EvaluateConfig, FQEConfig
from backchannel.learn import TrainConfig, train

from cli_runner import run


def leaves(config: Any, at: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Any]]:
    """Every field of a config that is no config itself, by its path, with its value."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            yield from leaves(value, (*at, f.name))
        else:
            yield (*at, f.name), value


def parsed(command: str, *args: str) -> tuple[dict[str, FieldOption], dict[str, Any]]:
    """The command's settings options by dotted field, and the values a command line gives them."""
    ctx = cli.commands[command].make_context(command, list(args))
    options = {".".join(p.path): p for p in ctx.command.params if isinstance(p, FieldOption)}
    return options, ctx.params


def test_every_train_config_field_is_an_option_whose_default_is_the_field_s() -> None:
    options, values = parsed("train", "DATASET", "--out", "RUN")
    fields = {".".join(path): value for path, value in leaves(TrainConfig())}
    assert sorted(options) == sorted(fields)
    for name, option in options.items():
        assert values[option.name] == ((fields[name],) if option.several else fields[name]), name
    assert options["learner.kind"].opts == ["--learner"]  # the names users type kept
    runs = inspect.signature(train).parameters  # how it runs: train()'s own defaults
    assert [values[name] for name in ("device", "tensorboard", "threads")] == ["cpu", True, 1]
    assert [runs[name].default for name in ("device", "tensorboard", "threads")] == ["cpu", True, 1]


def test_evaluate_settings_options_have_the_defaults_of_evaluate_config() -> None:
    options, values = parsed("evaluate", "RUN", "--dataset", "DATASET", "--out", "EVAL")
    fields = {".".join(path): value for path, value in leaves(EvaluateConfig())}
    assert {o.opts[0] for o in options.values()} >= {"--horizon", "--bootstrap", "--deployed", "--fqe-updates"}
    for name, option in options.items():
        assert values[option.name] == fields[name], name


@pytest.fixture
def trained(monkeypatch: pytest.MonkeyPatch) -> list[TrainConfig]:
    """The configs ``train`` would train (nothing trains)."""
    import backchannel.learn as learn

    configs: list[TrainConfig] = []

    def one(dataset: Path, out: Path, config: TrainConfig, **options: Any) -> dict[str, Any]:
        configs.append(config)
        return {"status": "finished", "samples": config.samples, "updates": 0}

    def many(dataset: Path, runs: list[tuple[Path, TrainConfig]], **options: Any) -> list[dict[str, Any]]:
        return [one(dataset, out, config) for out, config in runs]

    monkeypatch.setattr(learn, "train", one)
    monkeypatch.setattr(learn, "train_many", many)
    return configs


def test_train_config_file_trains_the_run_its_options_spell(
    trained: list[TrainConfig], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = "--model linear --learner cql --gamma 0.9 --td-loss mse --cql-alpha 0.5 --bcq-threshold 0.2 --fold 2"
    line += " --samples 4096 --batch 128 --sequences 16 --seq-len 40 --burn-in 8 --lr 1e-3 --target-update 50"
    line += " --polyak 0.01 --laugh-weight 2 --eval-every 1024 --eval-rows 5000 --checkpoint-every 2048 --seed 3"
    line += " --diverge-at 1e4 --transitions decision"
    code, _, err = run(capsys, "train", "DATASET", *line.split(), "--out", str(tmp_path / "a"))
    assert code == 0, err
    (config,) = trained
    assert all(value != default for (_, value), (_, default) in zip(leaves(config), leaves(TrainConfig()), strict=True))
    assert (config.learner.kind, config.learner.gamma, config.seq_len, config.diverge_at) == ("cql", 0.9, 40, 1e4)
    file = tmp_path / "train.toml"
    file.write_text(config.to_toml())
    code, _, err = run(capsys, "train", "DATASET", "--config", str(file), "--out", str(tmp_path / "b"))
    assert code == 0, err
    assert trained == [config, config]
    code, _, err = run(capsys, "train", "DATASET", "--config", str(file), "--lr", "0.1", "--out", str(tmp_path / "c"))
    assert code == 2 and err == f"error: --config {file}: its file holds the settings; give --lr there\n"


def test_train_products_and_option_errors(
    trained: list[TrainConfig], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run(capsys, "train", "DATASET", "--fold", "0,1", "--seed", "4,5", "--out", str(tmp_path))
    assert code == 0, err
    assert [(c.fold, c.seed) for c in trained] == [(0, 4), (0, 5), (1, 4), (1, 5)]
    assert f"{tmp_path / 'mlp-double-dqn-fold1-seed4'}: finished" in err
    code, _, err = run(capsys, "train", "DATASET", "--fold", "0,-1", "--out", str(tmp_path / "x"))
    assert code == 2 and err.startswith("error: --fold 0,-1: TrainConfig.fold=-1 must be >= 0")
    code, _, err = run(capsys, "train", "DATASET", "--gamma", "1", "--out", str(tmp_path / "x"))
    assert code == 2 and err.startswith("error: --gamma 1.0: LearnerConfig.gamma=1.0 must be in [0, 1)")


def test_evaluate_reads_its_options_as_evaluate_config(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import backchannel.dataset as dataset
    import backchannel.evaluate as evaluate

    class Evaluated(Exception):
        pass

    def evaluate_runs(*args: Any, **kwargs: Any) -> None:
        raise Evaluated(args[4])

    monkeypatch.setattr(dataset, "Dataset", lambda path: SimpleNamespace(kinds=SimpleNamespace(multi=False)))
    monkeypatch.setattr(evaluate, "evaluate_runs", evaluate_runs)
    line = ["evaluate", "RUN", "--dataset", "DATASET", "--out", str(tmp_path)]
    with pytest.raises(Evaluated) as got:
        run(capsys, *line)
    assert got.value.args[0] == EvaluateConfig()
    with pytest.raises(Evaluated) as got:
        run(capsys, *line, "--fqe-updates", "0", "--fractions", "0.05,0.5", "--k", "7", "--allow-other-fold")
    default = EvaluateConfig()
    assert got.value.args[0] == dataclasses.replace(
        default,
        behavior=dataclasses.replace(default.behavior, k=7),
        fractions=(0.05, 0.5),
        truth_fractions=(0.05,),
        estimators=tuple(e for e in default.estimators if not e.endswith("_dr")),
        headline=default.headline,
        fqe=FQEConfig(),
        allow_other_fold=True,
    )
    code, _, err = run(capsys, *line, "--bootstrap", "-1")
    assert code == 2 and err.startswith("error: --bootstrap -1: OPEConfig.n_bootstrap=-1 must be")
    with pytest.raises(click.BadParameter, match="expected float values separated by commas"):
        cli.commands["evaluate"].make_context("evaluate", [*line[1:], "--fractions", "0.1,x"])


@dataclasses.dataclass(frozen=True)
class Example:
    documented: int = 1
    """its meaning,
    on two lines"""
    bare: int = 2


def test_field_docs_are_the_string_under_each_field() -> None:
    from backchannel.config import field_docs

    assert field_docs(Example) == {"documented": "its meaning, on two lines"}


def test_the_settings_options_are_made_when_their_command_runs_so_help_imports_no_torch() -> None:
    """The configs' modules import PyTorch; ``backchannel --help`` and ``backchannel features ...`` should not."""
    code = "import sys\nfrom backchannel.cli import main\nmain(['--help'])\nprint('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.splitlines()[-1] == "False", done.stderr


def test_a_dataset_config_file_is_read_whole_and_serves_features_extract(tmp_path: Path) -> None:
    from backchannel.actions import ActionsConfig
    from backchannel.config import FeatureConfig
    from backchannel.dataset import DatasetConfig, StoreConfig

    file = tmp_path / "dataset.toml"
    text = 'folds = "speaker"\n[features]\nn_mels = 26\n[kinds]\nactions = ["laugh", "nod"]\n'
    file.write_text(text + '[store]\nstates = "float16"\n')
    expected = DatasetConfig(
        features=FeatureConfig(n_mels=26),
        folds="speaker",
        kinds=ActionsConfig(actions=("laugh", "nod")),
        store=StoreConfig(states="float16"),
    )
    assert DatasetConfig.from_toml(file) == expected
    file.write_text("[feature]\nn_mels = 26\n")
    with pytest.raises(ParameterError, match=f"^{file}: unknown key\\(s\\) feature"):
        DatasetConfig.from_toml(file)
