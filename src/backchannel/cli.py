"""The ``backchannel`` command: a thin layer that parses, calls the library, and reports.

Every user-facing failure is a :class:`~backchannel.errors.BackchannelError`; it is printed as one
line, ``error: <file>: <what was expected, what was found>``, and the exit status is 2. Where work
finishes but data had to be dropped (``corpus inspect``, ``dataset build``) the status is 1 and the
summary lists each problem. Anything else is a bug and keeps its traceback. ``docs/errors.md`` is the
catalogue of every bad input and its message.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from backchannel._options import SettingsCommand, field_options, option_error, settings_configs
from backchannel._version import __version__
from backchannel.config import FeatureConfig
from backchannel.errors import BackchannelError, CheckpointError, ParameterError

__all__ = ["cli", "main"]


def _file_to_write(path: Path | None, option: str) -> None:
    """``option`` names a file to write: a folder of that name is a one-line error, not a traceback."""
    if path is not None and path.is_dir():
        raise ParameterError(f"{path}: {option} must be a file to write, found a folder")


def _agent_model(model: Path) -> None:
    """An empty ``.onnx`` file says so (not that it lacks the agent's metadata)."""
    if model.suffix == ".onnx" and model.is_file() and model.stat().st_size == 0:
        raise CheckpointError(f"{model}: an empty file (0 bytes), not an ONNX model; backchannel export writes one")


def _check_workers(workers: int | None) -> None:
    """``--workers`` must name at least one process (None: all cores)."""
    if workers is not None and workers < 1:
        raise ParameterError(f"--workers {workers}: expected a number of processes >= 1 (or none: all cores)")


def _workers(what: str = "the output does", processes: str = "Processes") -> Callable[..., Any]:
    """``--workers``: processes (default: all cores), on which ``what`` does not depend."""
    return click.option(
        "--workers", type=int, default=None, help=f"{processes} (default: all cores); {what} not depend on it."
    )


def _config_file(help: str) -> Callable[..., Any]:
    """``--config FILE.toml``: the settings as TOML, instead of the options that spell them."""
    return click.option(
        "--config", "config_file", type=click.Path(path_type=Path, dir_okay=False), default=None, help=help
    )


_BACKEND = click.option(
    "--backend", type=click.Choice(["auto", "torch", "onnx"]), default="auto", show_default=True, help="Run-time."
)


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
    help="TOML file whose [features] table overrides FeatureConfig defaults (a dataset's config serves).",
)
def features_extract(audio: Path, out: Path, channel: int | None, frames: bool, config_path: Path | None) -> None:
    """Extract states (or frame features) of one channel of AUDIO (WAV/FLAC, any rate).

    Writes OUT (float32 .npy, or .csv with a time_s column and a header of names) and OUT.json with
    the names, the source and the feature config. Both appear atomically.
    """
    from backchannel.dataset import DatasetConfig
    from backchannel.features import check_output, extract_file, write_table

    check_output(out)
    config = DatasetConfig.from_toml(config_path).features if config_path else FeatureConfig()
    started = time.perf_counter()
    table = extract_file(audio, channel=channel, frames=frames, config=config)
    write_table(table, out)
    click.echo(f"wrote {out}: {table.summary(time.perf_counter() - started)}", err=True)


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


def _world_settings() -> list[click.Option]:
    """simulate corpus's settings options: the size of SimConfig's world."""
    from backchannel.sim import SimConfig

    return list(field_options(SimConfig(), only=("sessions", "dialogs", "minutes")))


@simulate.command("corpus", cls=SettingsCommand, settings=_world_settings)
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--seed", type=int, default=0, show_default=True)
@_workers()
@click.option("--overwrite", is_flag=True, help="Replace OUT if it is a simulated corpus (nothing else is deleted).")
@_ray_option
def simulate_corpus_command(out: Path, seed: int, workers: int | None, overwrite: bool, **settings: Any) -> None:
    """Write a simulated corpus to OUT in the folder format (hidden truth in OUT/_hidden/).

    An unfinished corpus of the same settings is resumed dialog by dialog; any other existing OUT is
    refused unless --overwrite.
    """
    from backchannel.sim import SimConfig, simulate_corpus

    _check_workers(workers)
    (config,) = settings_configs(SimConfig, None, settings)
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
@click.option(
    "--ceilings",
    is_flag=True,
    help="Also deploy the fold's ceilings (classifiers of the hidden opportunities; fitting takes minutes).",
)
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout instead of the text.")
def simulate_deploy_command(
    run: Path,
    policy: str,
    eval_folder: Path | None,
    threshold: float | None,
    dialogs: int,
    seed: int,
    minutes: float | None,
    ceilings: bool,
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
        ceilings=ceilings,
        progress=not as_json,
    )
    click.echo(json.dumps(found.to_dict(), indent=1) if as_json else found.text())


@cli.group()
def dataset() -> None:
    """The batch: tuples with the engagement reward, both roles of every dialog, folds, a resumable store."""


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
@_workers()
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
    from backchannel.dataset import Dataset, DatasetConfig, build_dataset, dataset_summary, format_dataset_summary

    _check_workers(workers)
    started = time.perf_counter()
    config = DatasetConfig.from_toml(config_path) if config_path else DatasetConfig()
    if shard_rows is not None or float16:
        import dataclasses

        from backchannel.dataset import StoreConfig

        try:
            store = StoreConfig(
                shard_rows=config.store.shard_rows if shard_rows is None else shard_rows,
                states="float16" if float16 else config.store.states,
            )
        except ParameterError as exc:
            raise option_error(exc) from None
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


def _train_settings() -> list[click.Option]:
    """train's settings options: TrainConfig's fields, then how ``train()`` runs (with its defaults)."""
    import inspect

    from backchannel.learn import TrainConfig, train

    runs = inspect.signature(train).parameters  # its defaults; click types each option by its default
    how = [
        ("--device", "device", "auto (a GPU when present), cpu or cuda[:N]."),
        ("--tensorboard/--no-tensorboard", "tensorboard", "Mirror metrics to RUN/tensorboard."),
        ("--threads", "threads", "PyTorch CPU threads (per process)."),
    ]
    return [
        *field_options(TrainConfig(), names={"learner.kind": "--learner"}, several=_PRODUCT),
        *(click.Option([decl], default=runs[name].default, show_default=True, help=help) for decl, name, help in how),
    ]


_PRODUCT = ("model", "learner.kind", "fold", "seed")
"""train's fields that take several values: every combination trains, one RUN each"""


@cli.command("train", cls=SettingsCommand, settings=_train_settings)
@click.argument("dataset_path", metavar="DATASET", type=click.Path(path_type=Path))
@click.option(
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="RUN folder; with several models, learners, folds or seeds, the RUNS folder that holds one "
    "MODEL-LEARNER-foldK-seedS RUN per combination.",
)
@_config_file(
    "One run's settings as TOML (TrainConfig.to_toml); then none of the options from --model to --transitions."
)
@_workers("the RUN folders do", "Processes for a product of runs")
@click.option("--resume", is_flag=True, help="Continue RUN from its last checkpoint.")
@_ray_option
def train_command(
    dataset_path: Path,
    out: Path,
    config_file: Path | None,
    workers: int | None,
    resume: bool,
    device: str,
    tensorboard: bool,
    threads: int,
    **settings: Any,
) -> None:
    """Learn a Q-function (or the supervised baseline) on one fold of DATASET; curves in RUN/metrics.csv.

    Several models, learners, folds or seeds (comma-separated) train every combination, one RUN each
    under --out; the runs of one network shape train as one stacked model (docs/learning.md).
    """
    from backchannel.cluster import active
    from backchannel.learn import TrainConfig, run_name, train, train_many

    configs = settings_configs(TrainConfig, config_file, settings)
    options: dict[str, Any] = {"progress": True, "device": device, "tensorboard": tensorboard, "threads": threads}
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
            runs = [(out / run_name(c.model, c.learner.kind, c.fold, c.seed), c) for c in configs]
        # a single run trains alone, as without Ray (a stack of one would equal it only to rounding)
        results = train_many(dataset_path, runs, resume=resume, stack=len(runs) > 1, workers=workers, **options)
    for (run, _), result in zip(runs, results, strict=True):
        click.echo(
            f"{run}: {result['status']} after {result['samples']:,} samples ({result['updates']:,} updates)", err=True
        )


def _evaluate_settings() -> list[click.Option]:
    """evaluate's settings options: the fields of EvaluateConfig named in ``_EVALUATE``."""
    from backchannel.evaluate import EvaluateConfig

    return list(field_options(EvaluateConfig(), names=_EVALUATE, only=_EVALUATE))


_EVALUATE = {
    "ope.horizon": "--horizon",
    "ope.n_bootstrap": "--bootstrap",
    "behavior.k": "--k",
    "fractions": "--fractions",
    "action_model.model": "--action-model",
    "behavior_source": "--behavior",
    "onset.model": "--onset-model",
    "allow_other_fold": "--allow-other-fold",
    "fqe.updates": "--fqe-updates",
    "deployed_dialogs": "--deployed",
    "selected_dialogs": "--deployed-selected",
}
"""EvaluateConfig's fields that evaluate takes as options, and their names (the rest: --config)"""


@cli.command("evaluate", cls=SettingsCommand, settings=_evaluate_settings)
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
@_config_file(
    "The settings as TOML (every evaluation writes its own: EVAL/evaluate.toml); then none of the "
    "options from --horizon to --deployed."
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
    (evaluation,) = settings_configs(EvaluateConfig, config_file, settings, _evaluate_rules)
    results = evaluate_runs(runs, dataset_path, fold, out, evaluation, truth=truth, log=log)
    click.echo(results.table())
    click.echo("\n".join(["", *recommendation(results)]))
    click.echo(f"wrote {out}/results.json, results.csv, steps.csv.gz, ope.png, calibration.png", err=True)


def _evaluate_rules(data: dict[str, Any]) -> dict[str, Any]:
    """evaluate's reading of its options: --fqe-updates 0 is no doubly robust estimator (the headline then the
    default one), and the truth replays the rate policies of EvaluateConfig's truth_fractions that --fractions keeps."""
    from backchannel.evaluate import EvaluateConfig

    default = EvaluateConfig()
    if data["fqe"]["updates"] == 0:
        del data["fqe"]
        data["estimators"] = tuple(e for e in default.estimators if not e.endswith("_dr"))
        data["headline"] = default.headline
    data["truth_fractions"] = tuple(f for f in default.truth_fractions if f in data["fractions"])
    return data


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
    help="Act on the best ready kind where sigmoid(Q(kind) - Q(none)) exceeds this (0.5: greedy).",
)
@click.option("--min-gap", "min_gap_s", type=float, default=None, help="Seconds after a bout (default: model's).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the onset and length draws.")
@_BACKEND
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
    from backchannel.agent import Agent, run_recording

    if not 0 <= seed < 2**64:  # the server's rule for policy.seed too
        raise ParameterError(f"--seed {seed}: expected an integer 0..2**64-1")
    _file_to_write(out, "--out")
    _file_to_write(mix, "--mix")
    _agent_model(model)
    live = Agent(model, threshold=threshold, min_gap_s=min_gap_s, seed=seed, backend=backend)
    replay = run_recording(live, audio, out, channel=channel, realtime=realtime, mix=mix, progress=True)
    click.echo(replay.text(), err=True)


def _server_settings() -> list[click.Option]:
    """agent serve's settings options: the limits of ServerConfig a command line sets (the rest: its defaults)."""
    from backchannel.agent import ServerConfig

    fields = ("token", "max_sessions", "start_timeout_s", "demo")
    return list(field_options(ServerConfig(), names={"start_timeout_s": "--start-timeout"}, only=fields))


@agent.command("serve", cls=SettingsCommand, settings=_server_settings)
@click.argument("model", metavar="RUN|MODEL.onnx", type=click.Path(path_type=Path))
@click.option("--host", default="127.0.0.1", show_default=True, help="Interface (beyond loopback needs --token).")
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True, help="TCP port (0: any free).")
@click.option("--lifetime", "lifetime_s", type=float, default=None, help="Stop after this many seconds.")
@_BACKEND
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
    lifetime_s: float | None,
    backend: str,
    port_file: Path | None,
    workers: int,
    **settings: Any,
) -> None:
    """Serve the agent over WebSocket, protocol bc/1 (docs/agent.md): /ws, /health, /metrics (and, --demo, /)."""
    from backchannel._threads import one_thread
    from backchannel.agent import ServerConfig, load_agent_model, serve

    _agent_model(model)
    (config,) = settings_configs(ServerConfig, None, settings)
    one_thread()  # the server's process: one compute thread per library (PyTorch's pool took a second core)
    loaded = load_agent_model(model, backend=backend)

    def ready(bound: int, stop: object) -> None:
        click.echo(f"serving {model} on ws://{host}:{bound}/ws (bc/1); /health, /metrics", err=True)
        if config.demo:
            click.echo(f"the browser demo: http://{host}:{bound}/", err=True)
        if port_file is not None:
            from backchannel._io import atomic_write_text

            atomic_write_text(port_file, str(bound))

    serve(
        loaded,
        host=host,
        port=port,
        config=config,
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

    _file_to_write(out, "--out")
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
@_workers("the report does")
@click.option(
    "--experiment",
    type=click.Choice(["paper", "kinds", "all"]),
    default=None,
    help="paper: laughs, the paper's models (the default); kinds: five backchannel kinds beside laughs alone; all.",
)
@_config_file("The experiment's size as TOML (each REPORT keeps its own: REPORT/work/reproduce.toml).")
@_ray_option
def reproduce_command(
    corpus: str, quick: bool, out: Path, workers: int | None, experiment: str | None, config_file: Path | None
) -> None:
    """The experiments, end to end: dataset, 5 folds x every model, evaluation, ground truth, the report."""
    import dataclasses

    from backchannel.report import EXPERIMENTS, ReproduceConfig, reproduce

    if config_file is not None and quick:
        raise ParameterError(f"--config {config_file}: its file sets the size; leave out --quick")
    if out.exists() and not out.is_dir():
        raise ParameterError(f"{out}: --out must be a folder, found a file")
    if config_file is not None:
        config = ReproduceConfig.from_toml(config_file)
    else:
        config = ReproduceConfig.quick(corpus) if quick else ReproduceConfig.full()
    if experiment is not None:
        config = dataclasses.replace(config, experiments=EXPERIMENTS[experiment])
    _check_workers(workers)
    index = reproduce(
        out, corpus=corpus, config=config, log=lambda m: click.echo(m, err=True), progress=True, workers=workers
    )
    click.echo(f"wrote {index} and {out / 'report.md'}", err=True)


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
