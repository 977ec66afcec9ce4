"""Config records to TOML and back: every config the CLI reads with --config round-trips, and a typo is
refused with the file and the table it is in."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from backchannel._records import read_toml
from backchannel.config import config_from_dict
from backchannel.errors import ParameterError
from backchannel.evaluate import EvaluateConfig, FQEConfig, OPEConfig
from backchannel.report import ReproduceConfig, RunSpec


@pytest.mark.parametrize(
    "config",
    [
        EvaluateConfig(),
        EvaluateConfig(
            ope=OPEConfig(horizon=50, n_bootstrap=0),
            fqe=FQEConfig(updates=10),
            fractions=(0.1, 0.2),
            truth_fractions=(0.2,),
        ),
        ReproduceConfig.quick(),
        ReproduceConfig(models=(RunSpec("a", "mlp", "cql"), RunSpec("b", "fc-lstm", "dqn", 40))),
    ],
)
def test_a_config_written_as_toml_reads_back_equal(config: EvaluateConfig | ReproduceConfig, tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(config.to_toml())
    again = read_toml(type(config), path)
    assert again == config
    assert all(isinstance(m, RunSpec) for m in getattr(again, "models", ()))


def test_nested_tables_and_lists_of_tables_are_records() -> None:
    c = config_from_dict(
        ReproduceConfig, {"folds": [1, 2], "models": [{"name": "x", "model": "mlp", "learner": "bcq"}]}
    )
    assert c.folds == (1, 2) and c.models == (RunSpec("x", "mlp", "bcq"),)
    e = config_from_dict(EvaluateConfig, {"ope": {"horizon": 7}})
    assert e.ope == dataclasses.replace(OPEConfig(), horizon=7) and e.fqe == FQEConfig()


def test_an_unknown_setting_is_refused_with_its_place(tmp_path: Path) -> None:
    path = tmp_path / "e.toml"
    path.write_text("[ope]\nhorizon = 9\nbootstraps = 1\n")
    with pytest.raises(ParameterError, match=r"e\.toml: EvaluateConfig\.ope has no field\(s\) bootstraps$"):
        read_toml(EvaluateConfig, path)
    with pytest.raises(ParameterError, match=r"ReproduceConfig\.models\[0\] has no field\(s\) layers"):
        config_from_dict(ReproduceConfig, {"models": [{"name": "x", "model": "mlp", "learner": "dqn", "layers": 3}]})
    path.write_text("horizon = [")
    with pytest.raises(ParameterError, match="not a readable TOML file"):
        read_toml(EvaluateConfig, path)


def test_a_value_the_config_refuses_is_a_parameter_error() -> None:
    with pytest.raises(ParameterError, match="horizon"):
        config_from_dict(EvaluateConfig, {"ope": {"horizon": 0}})
    with pytest.raises(ParameterError, match=r"EvaluateConfig\.ope\.horizon='9': expected a whole number"):
        config_from_dict(EvaluateConfig, {"ope": {"horizon": "9"}})
