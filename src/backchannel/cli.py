"""The ``backchannel`` command: a thin layer that parses, calls the library, and reports.

Every user-facing failure is a :class:`~backchannel.errors.BackchannelError`; it is printed as one
line, ``error: <file>: <what was expected, what was found>``, and the exit status is 2. Where work
finishes but data had to be dropped (``corpus inspect``, ``dataset build``) the status is 1 and the
summary lists each problem. Anything else is a bug and keeps its traceback. ``docs/errors.md`` is the
catalogue of every bad input and its message.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click
import numpy as np
from click.core import ParameterSource

from backchannel._version import __version__
from backchannel.config import FeatureConfig
from backchannel.errors import BackchannelError, CheckpointError, ParameterError

__all__ = ["cli", "main"]


def _read_toml(path: Path) -> dict[str, Any]:
    """A TOML config file as a dict, or a ParameterError naming the file."""
    try:
        return tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{path}: expected a TOML config file ({exc})") from None


def _option_error(exc: ParameterError) -> ParameterError:
    """A config field's error as the option the user set it with: ``--seq-len 5000: TrainConfig.seq_len=...``.

    The library names the field (``TrainConfig.samples=0 must be >= 1``); the user typed an option, so
    the line starts with that option and its value where one of the fields named was given on the line.
    """
    ctx = click.get_current_context()
    params = {p.name: p for p in ctx.command.params if isinstance(p, click.Option)}
    for name in re.findall(r"\b(\w+)=", str(exc)):
        if name in params and ctx.get_parameter_source(name) is ParameterSource.COMMANDLINE:
            return ParameterError(f"{params[name].opts[0]} {ctx.params[name]}: {exc}")
    return exc


def _check_workers(workers: int | None) -> None:
    """``--workers`` must name at least one process (None: all cores)."""
    if workers is not None and workers < 1:
        raise ParameterError(f"--workers {workers}: expected a number of processes >= 1 (or none: all cores)")


def _ray_option(command: Callable[..., Any]) -> Callable[..., Any]:
    """``--ray ADDRESS``: the command's pieces of work as Ray tasks on that cluster (docs/scale.md)."""

    @click.option(
        "--ray",
        "ray_address",
        default=None,
        metavar="ADDRESS",
        help="Run the pieces of work as Ray tasks: auto, HOST:PORT of a head node, or local (start one); "
        "the outputs do not depend on it (docs/scale.md).",
    )
    @functools.wraps(command)
    def on_cluster(*args: Any, ray_address: str | None, **kwargs: Any) -> Any:
        from backchannel.cluster import connected

        with connected(ray_address):
            return command(*args, **kwargs)

    return on_cluster


def _load_feature_config(path: Path | None) -> FeatureConfig:
    """A FeatureConfig from the ``[features]`` table of a TOML file (defaults for what it omits)."""
    if path is None:
        return FeatureConfig()
    data = _read_toml(path)
    unknown = sorted(set(data) - {"features", "reward", "folds"})  # a dataset's TOML serves here too
    if unknown:
        raise ParameterError(f"{path}: unknown key(s) {', '.join(unknown)}; expected a [features] table")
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


@cli.group()
def corpus() -> None:
    """Corpora of dyadic dialogs: IEMOCAP's layout or the folder format (with ELAN/TextGrid)."""


_FORMAT = click.option(
    "--format",
    "corpus_format",
    type=click.Choice(["auto", "iemocap", "folder"]),
    default="auto",
    show_default=True,
    help="How to read PATH.",
)
_OVERLAY = click.option(
    "--overlay",
    type=click.Path(path_type=Path),
    default=None,
    help="Folder of per-dialog user annotations (<dialog>.csv / .eaf / .TextGrid) laid over the corpus.",
)


@corpus.command("inspect")
@click.argument("path", type=click.Path(path_type=Path))
@_FORMAT
@_OVERLAY
@click.option(
    "--json", "as_json", is_flag=True, help="Print the summary as JSON (stable schema, docs/corpus-format.md)."
)
@click.option("--strict", is_flag=True, help="Any problem is an error (status 2).")
def corpus_inspect(path: Path, corpus_format: str, overlay: Path | None, as_json: bool, strict: bool) -> None:
    """Summarise a corpus: dialogs, hours, events per speaker, laugh steps, connection events, problems.

    Exit status: 0 when no problem was found, 1 when problems were found (and reported), 2 on error.
    """
    import json

    from backchannel.corpus import format_summary, read_corpus, summarize

    result = read_corpus(path, format=corpus_format, overlay=overlay, strict=strict)  # type: ignore[arg-type]
    summary = summarize(result)
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
    if summary["problems"]:
        sys.exit(1)


@corpus.command("plot")
@click.argument("path", type=click.Path(path_type=Path))
@click.argument("dialog")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="FIG.png")
@click.option("--start", type=float, default=0.0, show_default=True, help="Seconds.")
@click.option("--end", type=float, default=None, help="Seconds (default: the end of the dialog).")
@_FORMAT
@_OVERLAY
def corpus_plot(
    path: Path, dialog: str, out: Path, start: float, end: float | None, corpus_format: str, overlay: Path | None
) -> None:
    """Draw a timeline of DIALOG: both speakers' energy, utterances, laughs, nods, gaze, backchannels."""
    from backchannel.corpus import plot_dialog, read_corpus

    if not out.parent.is_dir():
        raise ParameterError(f"{out}: the folder {out.parent} does not exist")
    result = read_corpus(path, format=corpus_format, overlay=overlay)  # type: ignore[arg-type]
    plot_dialog(result.dialog(dialog), out, start=start, end=end)
    click.echo(f"wrote {out}", err=True)


@cli.group()
def simulate() -> None:
    """The simulated dyadic world: the built-in corpus and ground truth for off-policy evaluation."""


@simulate.command("corpus")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--dialogs", type=int, default=None, help="Dialogs (default 151, IEMOCAP's count).")
@click.option("--minutes", type=float, default=None, help="Minutes per dialog (default 4.5).")
@click.option("--sessions", type=int, default=None, help="Sessions of two persons each (default 5).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--workers", type=int, default=None, help="Processes (default: all cores); the output does not depend on it."
)
@click.option("--overwrite", is_flag=True, help="Replace OUT if it is a simulated corpus (nothing else is deleted).")
@_ray_option
def simulate_corpus_command(
    out: Path,
    dialogs: int | None,
    minutes: float | None,
    sessions: int | None,
    seed: int,
    workers: int | None,
    overwrite: bool,
) -> None:
    """Write a simulated corpus to OUT in the folder format (hidden truth in OUT/_hidden/).

    An unfinished corpus of the same settings is resumed dialog by dialog; any other existing OUT is
    refused unless --overwrite.
    """
    import dataclasses

    from backchannel.sim import SimConfig, simulate_corpus

    _check_workers(workers)
    changes = {k: v for k, v in {"dialogs": dialogs, "minutes": minutes, "sessions": sessions}.items() if v is not None}
    try:
        config = dataclasses.replace(SimConfig(), **changes)  # type: ignore[arg-type]
    except ParameterError as exc:
        raise _option_error(exc) from None
    started = time.perf_counter()
    simulate_corpus(out, config=config, seed=seed, workers=workers, overwrite=overwrite, progress=True)
    hours = config.dialogs * config.minutes / 60
    seconds = time.perf_counter() - started
    click.echo(
        f"wrote {out}: {config.dialogs} dialogs, {hours:.2f} h of two-channel audio in {seconds:.0f} s", err=True
    )


@simulate.command("deploy")
@click.argument("run", metavar="RUN", type=click.Path(path_type=Path))
@click.option("--policy", default="greedy", show_default=True, help="greedy, or a rate policy (rate-0.05) of --eval.")
@click.option(
    "--eval",
    "eval_folder",
    type=click.Path(path_type=Path),
    default=None,
    help="EVAL of the run: a rate policy's threshold.",
)
@click.option("--threshold", type=float, default=None, help="Or the score threshold itself (the agent's --threshold).")
@click.option("--dialogs", type=int, default=40, show_default=True, help="New dialogs of new persons.")
@click.option("--seed", type=int, default=1000, show_default=True, help="The world's seed: its persons and dialogs.")
@click.option("--minutes", type=float, default=None, help="Minutes per dialog (default: the run's world's).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout instead of the text.")
def simulate_deploy_command(
    run: Path,
    policy: str,
    eval_folder: Path | None,
    threshold: float | None,
    dialogs: int,
    seed: int,
    minutes: float | None,
    as_json: bool,
) -> None:
    """A trained policy deployed in the simulated world over new dialogs of new persons, paired with the
    recorded behaviour on the same dialogs: its value, the behaviour's, the gain with a 95 % interval,
    its laughs a minute and the share of them inside the user's opportunities."""
    import json

    from backchannel.evaluate import deploy, load_results

    evaluation = load_results(eval_folder) if eval_folder is not None else None
    found = deploy(
        run,
        policy=policy,
        threshold=threshold,
        evaluation=evaluation,
        dialogs=dialogs,
        seed=seed,
        minutes=minutes,
        progress=not as_json,
    )
    click.echo(json.dumps(found.to_dict(), indent=1) if as_json else found.text())


@cli.group()
def dataset() -> None:
    """The batch: tuples with the engagement reward, both roles of every dialog, folds, a resumable store."""


def _dataset_config(path: Path | None) -> Any:
    from backchannel.dataset import DatasetConfig

    if path is None:
        return DatasetConfig()
    data = _read_toml(path)
    try:
        return DatasetConfig.from_dict(data)
    except (TypeError, ParameterError) as exc:
        raise ParameterError(f"{path}: {exc}") from None


@dataset.command("build")
@click.argument("corpus_path", metavar="CORPUS", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="DATASET folder.")
@click.option(
    "--config",
    "config_path",
    type=click.Path(path_type=Path),
    default=None,
    help="TOML with [features], [reward] tables and folds = session|speaker.",
)
@click.option(
    "--workers", type=int, default=None, help="Processes (default: all cores); the output does not depend on it."
)
@click.option("--strict", is_flag=True, help="Corpus problems and missing connection-event kinds are errors.")
@click.option(
    "--shard-rows",
    type=int,
    default=None,
    help="Store the states as shards of at most this many rows (whole trajectories each; [store] shard_rows).",
)
@click.option("--float16", is_flag=True, help="Store the states as float16, half the bytes ([store] states).")
@click.option(
    "--force",
    is_flag=True,
    help="Rebuild even if DATASET was built from another config or corpus (only a dataset folder is replaced).",
)
@_ray_option
def dataset_build(
    corpus_path: Path,
    out: Path,
    config_path: Path | None,
    workers: int | None,
    strict: bool,
    shard_rows: int | None,
    float16: bool,
    force: bool,
) -> None:
    """Build the dataset of CORPUS (resumes an interrupted build; refuses a changed config or corpus).

    Exit status: 0 when nothing was dropped or caveated, 1 when the build met problems (a dialog whose
    audio is missing or broken, an events line that cannot be used; each listed), 2 on error.
    """
    from backchannel.dataset import Dataset, build_dataset, dataset_summary, format_dataset_summary

    _check_workers(workers)
    started = time.perf_counter()
    config = _dataset_config(config_path)
    if shard_rows is not None or float16:
        import dataclasses

        from backchannel.dataset import StoreConfig

        try:
            store = StoreConfig(
                shard_rows=config.store.shard_rows if shard_rows is None else shard_rows,
                states="float16" if float16 else config.store.states,
            )
        except ParameterError as exc:
            raise _option_error(exc) from None
        config = dataclasses.replace(config, store=store)
    build_dataset(
        corpus_path,
        out,
        config=config,
        workers=workers,
        strict=strict,
        force=force,
        progress=True,
        warn=lambda m: click.echo(m, err=True),
    )
    summary = dataset_summary(Dataset(out))
    click.echo(format_dataset_summary(summary))
    click.echo(f"built in {time.perf_counter() - started:.0f} s", err=True)
    if summary["problems"]:
        sys.exit(1)


@dataset.command("info")
@click.argument("path", metavar="DATASET", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON.")
def dataset_info(path: Path, as_json: bool) -> None:
    """Tuples, trajectories, each kind's share of steps and onsets, rewards, the 200-step return, folds."""
    import json

    from backchannel.dataset import Dataset, dataset_summary, format_dataset_summary

    summary = dataset_summary(Dataset(path))
    click.echo(json.dumps(summary, indent=2) if as_json else format_dataset_summary(summary))


@dataset.command("plot")
@click.argument("path", metavar="DATASET", type=click.Path(path_type=Path))
@click.argument("trajectory", type=int)
@click.option("--out", required=True, type=click.Path(path_type=Path), help="FIG.png")
def dataset_plot(path: Path, trajectory: int, out: Path) -> None:
    """Draw trajectory TRAJECTORY: a few state features, the actions and the reward over time."""
    from backchannel.dataset import Dataset, plot_trajectory

    plot_trajectory(Dataset(path), trajectory, out)
    click.echo(f"wrote {out}", err=True)


@dataset.command("export")
@click.argument("path", metavar="DATASET", type=click.Path(path_type=Path))
@click.option("--to", "fmt", type=click.Choice(["minari", "d3rlpy"]), required=True, help="The format.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="minari: DIR; d3rlpy: FILE.h5.")
@click.option("--id", "dataset_id", default="backchannel/laughs-v0", show_default=True, help="Minari dataset id.")
def dataset_export(path: Path, fmt: str, out: Path, dataset_id: str) -> None:
    """Export DATASET as a Minari dataset or a d3rlpy MDPDataset file (timeouts at dialog ends)."""
    from backchannel.dataset import Dataset, export_d3rlpy, export_minari

    if fmt == "minari":
        target = export_minari(Dataset(path), out, dataset_id=dataset_id)
        click.echo(f"wrote {target} (MINARI_DATASETS_PATH={out} minari.load_dataset({dataset_id!r}))", err=True)
    else:
        target = export_d3rlpy(Dataset(path), out)
        click.echo(f"wrote {target} (d3rlpy.dataset.ReplayBuffer.load(open(..., 'rb'), InfiniteBuffer()))", err=True)


_MODELS = ("mlp", "fc-lstm", "lstm2", "linear", "supervised")
_LEARNERS = ("dqn", "double-dqn", "cql", "bcq")


def _values(choices: tuple[str, ...] | None = None) -> Any:
    """A click callback for an option that takes one value or a comma-separated list (kept as typed).

    Each item must be one of ``choices`` (or, without choices, a whole number), and no item may repeat;
    the option's value stays the string the user typed, so error messages quote it as typed.
    """

    def check(ctx: click.Context, param: click.Parameter, value: str) -> str:
        items = [item.strip() for item in str(value).split(",")]
        for item in items:
            if choices is not None and item not in choices:
                raise click.BadParameter(f"{item!r} is not one of {', '.join(map(repr, choices))}.")
            if choices is None and not re.fullmatch(r"[+-]?\d+", item):
                raise click.BadParameter(f"{item!r} is not a valid integer.")
        if len(set(items)) != len(items):
            raise click.BadParameter(f"{value!r} repeats a value.")
        return ",".join(items)

    return check


@cli.command("train")
@click.argument("dataset_path", metavar="DATASET", type=click.Path(path_type=Path))
@click.option(
    "--model",
    default="mlp",
    show_default=True,
    callback=_values(_MODELS),
    help=f"{'|'.join(_MODELS)}, or several, comma-separated.",
)
@click.option(
    "--learner",
    default="double-dqn",
    show_default=True,
    callback=_values(_LEARNERS),
    help=f"{'|'.join(_LEARNERS)}, or several, comma-separated.",
)
@click.option("--fold", default="0", show_default=True, callback=_values(), help="A fold, or several: 0,1,2.")
@click.option("--samples", type=int, default=1_000_000, show_default=True, help="Training transitions.")
@click.option(
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="RUN folder; with several models, learners, folds or seeds, the RUNS folder that holds one "
    "MODEL-LEARNER-foldK-seedS RUN per combination.",
)
@click.option("--seq-len", type=int, default=80, show_default=True, help="L, steps per window (recurrent models).")
@click.option("--burn-in", type=int, default=0, show_default=True)
@click.option("--lr", type=float, default=3e-4, show_default=True)
@click.option("--eval-every", type=int, default=100_000, show_default=True, help="Samples between metric rows.")
@click.option("--batch", type=int, default=256, show_default=True, help="Tuples per update (feed-forward).")
@click.option("--sequences", type=int, default=32, show_default=True, help="Windows per update (recurrent).")
@click.option("--target-update", type=int, default=100, show_default=True, help="Updates between target syncs.")
@click.option("--polyak", type=float, default=0.0, show_default=True, help="Soft target rate tau (0: hard syncs).")
@click.option("--td-loss", type=click.Choice(["huber", "mse"]), default="huber", show_default=True)
@click.option("--gamma", type=float, default=0.99, show_default=True)
@click.option("--cql-alpha", type=float, default=1.0, show_default=True)
@click.option("--bcq-threshold", type=float, default=0.3, show_default=True)
@click.option("--laugh-weight", type=float, default=1.0, show_default=True, help="Supervised: laugh-class weight.")
@click.option("--seed", default="0", show_default=True, callback=_values(), help="A seed, or several: 0,1.")
@click.option("--device", default="auto", show_default=True, help="auto (a GPU when present), cpu or cuda[:N].")
@click.option(
    "--tensorboard/--no-tensorboard", default=True, show_default=True, help="Mirror metrics to RUN/tensorboard."
)
@click.option("--threads", type=int, default=1, show_default=True, help="PyTorch CPU threads (per process).")
@click.option(
    "--workers",
    type=int,
    default=None,
    help="Processes for a product of runs (default: all cores); the RUN folders do not depend on it.",
)
@click.option("--resume", is_flag=True, help="Continue RUN from its last checkpoint.")
@_ray_option
def train_command(
    dataset_path: Path,
    model: str,
    learner: str,
    fold: str,
    samples: int,
    out: Path,
    seq_len: int,
    burn_in: int,
    lr: float,
    eval_every: int,
    batch: int,
    sequences: int,
    target_update: int,
    polyak: float,
    td_loss: str,
    gamma: float,
    cql_alpha: float,
    bcq_threshold: float,
    laugh_weight: float,
    seed: str,
    device: str,
    tensorboard: bool,
    threads: int,
    workers: int | None,
    resume: bool,
) -> None:
    """Learn a Q-function (or the supervised baseline) on one fold of DATASET; curves in RUN/metrics.csv.

    Several models, learners, folds or seeds (comma-separated) train every combination, one RUN each
    under --out; the runs of one network shape train as one stacked model (docs/learning.md).
    """
    import itertools

    from backchannel.learn import LearnerConfig, TrainConfig, run_name, train, train_many

    combinations = list(
        itertools.product(model.split(","), learner.split(","), map(int, fold.split(",")), map(int, seed.split(",")))
    )
    configs = []
    for m, lk, k, sd in combinations:
        try:
            configs.append(
                TrainConfig(
                    model=m,  # type: ignore[arg-type]
                    learner=LearnerConfig(
                        kind=lk,  # type: ignore[arg-type]
                        gamma=gamma,
                        td_loss=td_loss,  # type: ignore[arg-type]
                        cql_alpha=cql_alpha,
                        bcq_threshold=bcq_threshold,
                    ),
                    fold=k,
                    batch=batch,
                    sequences=sequences,
                    target_update=target_update,
                    polyak=polyak,
                    laugh_weight=laugh_weight,
                    samples=samples,
                    seq_len=seq_len,
                    burn_in=burn_in,
                    lr=lr,
                    eval_every=eval_every,
                    seed=sd,
                )
            )
        except ParameterError as exc:
            raise _option_error(exc) from None
    options: dict[str, Any] = {"progress": True, "device": device, "tensorboard": tensorboard, "threads": threads}
    from backchannel.cluster import active

    if len(configs) == 1 and not active():  # one run: --out is the RUN itself
        runs, results = [(out, configs[0])], [train(dataset_path, out, configs[0], resume=resume, **options)]
    else:  # a product (one RUN per combination under --out), or one run as a task of a Ray cluster
        _check_workers(workers)
        if len(configs) == 1:
            if resume and not out.exists():  # train_many starts a missing RUN of a product afresh; train refuses
                raise CheckpointError(
                    f"{out / 'checkpoint' / 'state.json'}: expected a checkpoint to resume, found none; "
                    "run without --resume to start afresh"
                )
            runs = [(out, configs[0])]
        else:
            runs = [(out / run_name(*c), config) for c, config in zip(combinations, configs, strict=True)]
        # a single run trains alone, as without Ray (a stack of one would equal it only to rounding)
        results = train_many(dataset_path, runs, resume=resume, stack=len(runs) > 1, workers=workers, **options)
    for (run, _), result in zip(runs, results, strict=True):
        click.echo(
            f"{run}: {result['status']} after {result['samples']:,} samples ({result['updates']:,} updates)", err=True
        )


@cli.command("evaluate")
@click.argument("runs", metavar="RUN...", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--dataset", "dataset_path", required=True, type=click.Path(path_type=Path), help="The DATASET.")
@click.option("--fold", type=int, default=0, show_default=True, help="Its test split is evaluated.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="EVAL folder.")
@click.option(
    "--truth",
    is_flag=True,
    help="Also the true values (simulated corpus): branch rollouts of the same windows, and the greedy "
    "policies deployed over whole new dialogs.",
)
@click.option(
    "--deployed",
    "deployed_dialogs",
    type=click.IntRange(min=0),
    default=4,
    show_default=True,
    help="With --truth: new dialogs per test session and role for each deployed greedy policy (0: none).",
)
@click.option("--horizon", type=int, default=200, show_default=True, help="H, steps per window.")
@click.option(
    "--k", "neighbours", type=int, default=None, help="Neighbours of the behaviour policy (default: its config)."
)
@click.option("--fractions", default=None, help="Laugh-rate sweep, comma-separated (e.g. 0.005,0.015,0.05).")
@click.option("--bootstrap", type=int, default=200, show_default=True, help="Bootstrap resamples (0: no intervals).")
@click.option(
    "--fqe-updates", type=int, default=3000, show_default=True, help="FQE updates for the DR estimator (0: no DR)."
)
@click.option(
    "--action-model",
    type=click.Choice(["bout", "step"]),
    default="bout",
    show_default=True,
    help="bout: policies decide laugh onsets, laughs of human lengths; step: the paper's per-step 0.95 / 0.05.",
)
@click.option(
    "--allow-other-fold",
    is_flag=True,
    help="Evaluate runs trained on another fold or dataset (their training data scored as test data; marked).",
)
@click.option(
    "--behavior",
    "behavior_source",
    type=click.Choice(["bout", "knn", "oracle"]),
    default="bout",
    show_default=True,
    help="pi_b: kNN onset hazard + laugh continuation (bout), the paper's per-step kNN, or the simulator's truth.",
)
@click.option(
    "--onset-model",
    type=click.Choice(["auto", "logistic", "mlp", "constant", "knn"]),
    default="auto",
    show_default=True,
    help="--behavior bout: the onset hazard; auto picks the lowest held-out log-loss of constant, logistic, mlp.",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path, dir_okay=False),
    default=None,
    help="The settings as TOML (every evaluation writes its own: EVAL/evaluate.toml); then none of the "
    "options from --deployed to --onset-model.",
)
@_ray_option
def evaluate_command(
    runs: tuple[Path, ...],
    dataset_path: Path,
    fold: int,
    out: Path,
    truth: bool,
    config_file: Path | None,
    **settings: Any,
) -> None:
    """Off-policy evaluation of trained RUNs on a fold's test split (and, with --truth, the true values)."""
    from backchannel.evaluate import EvaluateConfig, evaluate_runs, recommendation

    log = functools.partial(click.echo, err=True)
    if config_file is None:
        evaluation = _evaluate_config(**settings)
    else:
        ctx = click.get_current_context()
        given = [name for name in settings if ctx.get_parameter_source(name) is ParameterSource.COMMANDLINE]
        if given:
            option = next(p.opts[0] for p in ctx.command.params if p.name == given[0])
            raise ParameterError(f"--config {config_file}: its file holds the settings; give {option} there")
        evaluation = EvaluateConfig.from_toml(config_file)
    results = evaluate_runs(runs, dataset_path, fold, out, evaluation, truth=truth, log=log)
    click.echo(results.table())
    click.echo("\n".join(["", *recommendation(results)]))
    click.echo(f"wrote {out}/results.json, results.csv, steps.csv.gz, ope.png, calibration.png", err=True)


def _evaluate_config(
    *,
    deployed_dialogs: int,
    horizon: int,
    neighbours: int | None,
    fractions: str | None,
    bootstrap: int,
    fqe_updates: int,
    action_model: str,
    behavior_source: str,
    allow_other_fold: bool,
    onset_model: str,
) -> Any:
    """The EvaluateConfig the settings options say."""
    from backchannel.actions import ActionsConfig
    from backchannel.evaluate import BehaviorConfig, EvaluateConfig, FQEConfig, OnsetConfig, OPEConfig

    if bootstrap < 0:
        raise ParameterError(f"--bootstrap {bootstrap}: expected a number of resamples >= 0")
    behavior = BehaviorConfig() if neighbours is None else dataclasses.replace(BehaviorConfig(), k=neighbours)
    try:
        sweep = tuple(float(f) for f in fractions.split(",")) if fractions else None
    except ValueError:
        raise click.BadParameter(
            f"{fractions!r}: expected numbers separated by commas", param_hint="--fractions"
        ) from None
    kwargs: dict[str, Any] = {
        "ope": OPEConfig(horizon=horizon, n_bootstrap=bootstrap),
        "behavior": behavior,
        "deployed_dialogs": deployed_dialogs,
        "action_model": ActionsConfig(model=action_model),  # type: ignore[arg-type]
        "behavior_source": behavior_source,
        "onset": OnsetConfig(model=onset_model),  # type: ignore[arg-type]
        "allow_other_fold": allow_other_fold,
    }
    if fqe_updates > 0:
        kwargs["fqe"] = FQEConfig(updates=fqe_updates)
    else:
        kwargs["estimators"] = tuple(e for e in EvaluateConfig().estimators if not e.endswith("_dr"))
        kwargs["headline"] = "causal_wis"
    if sweep is not None:
        kwargs["fractions"] = sweep
        kwargs["truth_fractions"] = tuple(f for f in EvaluateConfig().truth_fractions if f in sweep)
    return EvaluateConfig(**kwargs)


@cli.group()
def agent() -> None:
    """The live agent: a learned policy listening to the user's audio, a decision every 25 ms."""


@agent.command("run")
@click.argument("model", metavar="RUN|MODEL.onnx", type=click.Path(path_type=Path))
@click.option("--audio", required=True, type=click.Path(path_type=Path), help="WAV/FLAC of the user.")
@click.option("--channel", type=int, default=None, help="The user's channel (needed for a stereo file).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="DECISIONS.csv to write.")
@click.option(
    "--mix",
    type=click.Path(path_type=Path),
    default=None,
    help="Also a stereo WAV: user | the agent's laughs and mm-hmms.",
)
@click.option("--realtime", is_flag=True, help="Pace the recording at 1x, as a live microphone would.")
@click.option(
    "--threshold",
    type=float,
    default=0.5,
    show_default=True,
    help="Score to choose to act: sigmoid(Q(laugh) - Q(none)); several kinds: of the best kind's advantage.",
)
@click.option("--min-gap", "min_gap_s", type=float, default=None, help="Seconds after a laugh (default: model's).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the onset and length draws.")
@click.option(
    "--backend", type=click.Choice(["auto", "torch", "onnx"]), default="auto", show_default=True, help="Run-time."
)
def agent_run_command(
    model: Path,
    audio: Path,
    channel: int | None,
    out: Path,
    mix: Path | None,
    realtime: bool,
    threshold: float,
    min_gap_s: float | None,
    seed: int,
    backend: str,
) -> None:
    """Process a recording as if live: one decision per 25 ms step, written to --out (CSV)."""
    from backchannel.agent import Agent
    from backchannel.agent._run import run_recording

    live = Agent(model, threshold=threshold, min_gap_s=min_gap_s, seed=seed, backend=backend)
    summary = run_recording(live, audio, out, channel=channel, realtime=realtime, mix=mix, progress=True)
    kinds = summary.get("onsets_by_kind") or {}
    several = len(kinds) > 1
    click.echo(
        f"{out}: {summary['steps']:,} decisions over {summary['seconds']:.1f} s, laughing "
        f"{100 * summary['laughing_fraction']:.1f} % of the steps in {summary['onsets']} laughs"
        + (" (onsets by kind: " + ", ".join(f"{k} {v}" for k, v in kinds.items()) + ")" if several else "")
        + f"; p99 compute per 10 ms chunk {summary['compute_per_chunk_ms_p99']:.2f} ms",
        err=True,
    )


@agent.command("serve")
@click.argument("model", metavar="RUN|MODEL.onnx", type=click.Path(path_type=Path))
@click.option("--host", default="127.0.0.1", show_default=True, help="Interface (beyond loopback needs --token).")
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True, help="TCP port (0: any free).")
@click.option("--token", default=None, help="Secret every client must present (?token= or Authorization: Bearer).")
@click.option("--max-sessions", type=click.IntRange(min=1), default=1000, show_default=True, help="Sessions at once.")
@click.option("--lifetime", "lifetime_s", type=float, default=None, help="Stop after this many seconds.")
@click.option(
    "--backend", type=click.Choice(["auto", "torch", "onnx"]), default="auto", show_default=True, help="Run-time."
)
@click.option(
    "--demo",
    is_flag=True,
    help="Also serve the browser demo at / (microphone in, laughs / nods / smiles / mm-hmm out).",
)
@click.option(
    "--port-file",
    type=click.Path(path_type=Path),
    default=None,
    help="Write the bound port here once listening (for scripts that start it on --port 0).",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Server processes on one socket (each with its own sessions and metrics).",
)
def agent_serve_command(
    model: Path,
    host: str,
    port: int,
    token: str | None,
    max_sessions: int,
    lifetime_s: float | None,
    backend: str,
    demo: bool,
    port_file: Path | None,
    workers: int,
) -> None:
    """Serve the agent over WebSocket, protocol bc/1 (docs/agent.md): /ws, /health, /metrics (and, --demo, /)."""
    from backchannel.agent import ServerConfig, load_agent_model, serve

    loaded = load_agent_model(model, backend=backend)

    def ready(bound: int, stop: object) -> None:
        click.echo(f"serving {model} on ws://{host}:{bound}/ws (bc/1); /health, /metrics", err=True)
        if demo:
            click.echo(f"the browser demo: http://{host}:{bound}/", err=True)
        if port_file is not None:
            from backchannel._io import atomic_write_text

            atomic_write_text(port_file, str(bound))

    serve(
        loaded,
        host=host,
        port=port,
        config=ServerConfig(token=token, max_sessions=max_sessions, demo=demo),
        lifetime_s=lifetime_s,
        ready=ready,
        workers=workers,
    )


@cli.command("export")
@click.argument("run", metavar="RUN", type=click.Path(path_type=Path))
@click.option("--to", "fmt", type=click.Choice(["onnx"]), default="onnx", show_default=True, help="Format.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="MODEL.onnx to write.")
def export_command(run: Path, fmt: str, out: Path) -> None:
    """Export RUN's network for a run-time: ONNX with explicit state, normalisation and the agent spec inside."""
    from backchannel.agent import export_onnx

    report = export_onnx(run, out)
    click.echo(
        f"wrote {out} ({'recurrent, state in / state out' if report['recurrent'] else 'feed-forward'}); "
        f"equal to PyTorch within {report['max_abs_difference']:.1e} over {report['checked_steps']:,} steps",
        err=True,
    )


@cli.command("reproduce")
@click.option(
    "--corpus", default="sim", show_default=True, help="sim (the built-in simulated corpus) or a corpus PATH."
)
@click.option("--quick", is_flag=True, help="A small simulated corpus and short runs: every figure in minutes.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="REPORT folder (rerun to resume).")
@click.option(
    "--workers", type=int, default=None, help="Processes (default: all cores); the report does not depend on it."
)
@click.option("--kinds", is_flag=True, help="Add the experiment of five backchannel kinds (beyond laughs).")
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path, dir_okay=False),
    default=None,
    help="The experiment's size as TOML (each REPORT keeps its own: REPORT/work/reproduce.toml).",
)
@_ray_option
def reproduce_command(
    corpus: str, quick: bool, out: Path, workers: int | None, kinds: bool, config_file: Path | None
) -> None:
    """The paper's whole experiment: dataset, 5 folds x every model, evaluation, ground truth, the report."""
    from backchannel.report import ReproduceConfig, reproduce

    if config_file is not None and quick:
        raise ParameterError(f"--config {config_file}: its file sets the size; leave out --quick")
    if config_file is not None:
        config = ReproduceConfig.from_toml(config_file)
    else:
        config = ReproduceConfig.quick(corpus) if quick else ReproduceConfig.full()
    _check_workers(workers)
    index = reproduce(
        out,
        corpus=corpus,
        config=config,
        log=lambda m: click.echo(m, err=True),
        progress=True,
        workers=workers,
        kinds=kinds,
    )
    click.echo(f"wrote {index} and {out / 'report.md'}", err=True)


@cli.command("beyond-laughs")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder (rerun to resume).")
@click.option("--quick", is_flag=True, help="A small world and short runs, 2 folds: the whole section in minutes.")
@click.option("--workers", type=int, default=None, help="Processes (default: all cores).")
@_ray_option
def beyond_laughs_command(out: Path, quick: bool, workers: int | None) -> None:
    """More than laughs: policies choosing among laugh, nod, head shake, smile and "mm-hmm", end to end.

    The simulated world of five kinds, datasets of five kinds and of laughs alone, the same learners on
    both, every K-kind policy estimated off-policy with its truth on the same windows beside the
    laugh-only policies and the oracles, the headline policies deployed; writes OUT/beyond_laughs.md.
    """
    import dataclasses

    from backchannel.report._kinds import QUICK_KINDS, BeyondLaughsConfig, beyond_laughs

    _check_workers(workers)
    config = dataclasses.replace(QUICK_KINDS if quick else BeyondLaughsConfig(), workers=workers)
    path = beyond_laughs(out, config, log=lambda m: click.echo(m, err=True), progress=True)
    click.echo(f"wrote {path}", err=True)


@cli.command("report")
@click.argument("report", metavar="REPORT", type=click.Path(path_type=Path))
def report_command(report: Path) -> None:
    """Redraw REPORT's figures and tables from what reproduce wrote (nothing is recomputed)."""
    from backchannel.report import render_report

    click.echo(f"wrote {render_report(report)}", err=True)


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
