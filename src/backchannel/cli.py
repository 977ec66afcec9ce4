"""The ``backchannel`` command: a thin layer that parses, calls the library, and reports.

Every user-facing failure is a :class:`~backchannel.errors.BackchannelError`; it is printed as one
line, ``error: <file>: <what was expected, what was found>``, and the exit status is 2. Anything else
is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import click
import numpy as np

from backchannel._version import __version__
from backchannel.config import FeatureConfig
from backchannel.errors import BackchannelError, ParameterError

__all__ = ["cli", "main"]


def _load_feature_config(path: Path | None) -> FeatureConfig:
    """A FeatureConfig from the ``[features]`` table of a TOML file (defaults for what it omits)."""
    if path is None:
        return FeatureConfig()
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{path}: expected a TOML config file ({exc})") from None
    table = data.get("features", {})
    if not isinstance(table, dict):
        raise ParameterError(f"{path}: [features] must be a table, found {type(table).__name__}")
    try:
        return FeatureConfig.from_dict(table)
    except (TypeError, ParameterError) as exc:
        raise ParameterError(f"{path}: [features]: {exc}") from None


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="backchannel")
def cli() -> None:
    """Learn when an agent should backchannel, from recorded dialogs (Hussain et al., ACII 2019)."""


@cli.group()
def features() -> None:
    """Speech features: 19 frame features per 25 ms step, 209-dim states over the past 1 s."""


@features.command("extract")
@click.argument("audio", type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path), help="OUT.npy or OUT.csv")
@click.option("--channel", type=int, default=None, help="Channel to analyse (required for multi-channel files).")
@click.option("--frames", is_flag=True, help="Write the 19 frame features instead of the 209-dim states.")
@click.option(
    "--config",
    "config_path",
    type=click.Path(path_type=Path),
    default=None,
    help="TOML file whose [features] table overrides FeatureConfig defaults.",
)
def features_extract(audio: Path, out: Path, channel: int | None, frames: bool, config_path: Path | None) -> None:
    """Extract states (or frame features) of one channel of AUDIO (WAV/FLAC, any rate).

    Writes OUT (float32 .npy, or .csv with a time_s column and a header of names) and OUT.json with
    the names, the source and the feature config. Both appear atomically.
    """
    from backchannel.features import check_output, extract_file, write_table

    check_output(out)
    config = _load_feature_config(config_path)
    started = time.perf_counter()
    table = extract_file(audio, channel=channel, frames=frames, config=config)
    write_table(table, out)
    seconds = time.perf_counter() - started
    duration = table.source["duration_s"]
    f0_column = table.names.index("f0" if frames else "f0.mean")
    voiced = float(np.mean(table.values[:, f0_column] > 0))
    resampled = (
        f", resampled {table.source['source_rate']} -> {config.sample_rate} Hz"
        if table.source["source_rate"] != config.sample_rate
        else ""
    )
    click.echo(
        f"wrote {out}: {table.values.shape[0]} {table.kind} x {table.values.shape[1]} from {duration:.1f} s of "
        f"{audio} (channel {table.source['channel']}{resampled}) in {seconds:.2f} s "
        f"({duration / max(seconds, 1e-9):.0f}x real time); "
        f"{100 * voiced:.0f} % of {'frames voiced' if frames else 'states with voice in their window'}",
        err=True,
    )


@features.command("names")
@click.option("--frames", is_flag=True, help="Names of the 19 frame features instead of the 209 states.")
def features_names(frames: bool) -> None:
    """Print the column names, one per line, in array order."""
    from backchannel.features import frame_feature_names, state_names

    for name in frame_feature_names() if frames else state_names():
        click.echo(name)


def main(argv: list[str] | None = None) -> Any:
    """Entry point of the console script: run the CLI, turning toolkit errors into status 2."""
    try:
        return cli.main(args=argv, prog_name="backchannel", standalone_mode=False)
    except BackchannelError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
