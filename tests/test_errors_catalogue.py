"""Every bad input of docs/errors.md, tried through the CLI as a user would.

Each case builds a small broken input in its own folder (from a tiny simulated corpus, its dataset
and a short training run, made once), runs one command, and checks what the catalogue promises: the
status (2 for an error, 1 where work finished with the problems listed), one line
``error: FILE[:LINE]: ...`` naming the file (or, for status 1, the dropped file and the reason in the
summary), no traceback, and nothing changed outside the command's output.

``python tests/test_errors_catalogue.py > docs/errors.md`` runs every case and writes the catalogue
with the messages the tool really gives (the temporary folders shown as ``…``).
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from backchannel.cli import main
from backchannel.dataset import ArrayTrajectory, DatasetConfig, StoreConfig, build_dataset, dataset_from_arrays
from backchannel.sim import SimConfig, simulate_corpus

from tree import snapshot

DOCS = Path(__file__).resolve().parent.parent / "docs" / "errors.md"


@dataclass(frozen=True)
class Materials:
    """Good inputs, made once: a corpus, its dataset, a trained run, a dataset built from arrays."""

    corpus: Path
    dataset: Path
    run: Path
    arrays: Path


def make_materials(root: Path) -> Materials:
    corpus = root / "corpus"
    simulate_corpus(corpus, config=SimConfig(dialogs=2, sessions=2, minutes=0.25), seed=1, workers=1)
    dataset = root / "dataset"
    build_dataset(corpus, dataset, workers=1, warn=lambda m: None)
    run = root / "run"
    code, _, err = run_cli(train_args(dataset, run))
    assert code == 0, err
    rng = np.random.default_rng(0)
    trajectories = [
        ArrayTrajectory(
            rng.standard_normal((50, 4)).astype(np.float32),
            (rng.random(50) < 0.2).astype(np.uint8),
            rng.random(50).astype(np.float32),
            session=f"s{i % 2}",
        )
        for i in range(4)
    ]
    arrays = dataset_from_arrays(root / "arrays", trajectories)
    return Materials(corpus, dataset, run, arrays)


@dataclass
class Setup:
    """What one case runs: the arguments, the file the error must name, the output it may change."""

    args: list[str]
    where: Path | str
    """the file (or, for an option, ``--option value``) the error line starts with"""
    out: Path | None = None


@dataclass(frozen=True)
class Case:
    id: str
    command: str
    bad: str
    """the bad input, in a user's words"""
    status: int
    message: str
    """a piece of the message that must appear"""
    make: Callable[[Materials, Path], Setup]


CASES: list[Case] = []


def case(id: str, command: str, bad: str, message: str, status: int = 2) -> Callable[..., Callable[..., Setup]]:
    def register(make: Callable[[Materials, Path], Setup]) -> Callable[[Materials, Path], Setup]:
        CASES.append(Case(id, command, bad, status, message, make))
        return make

    return register


# ------------------------------------------------------------------------------------------ helpers


def copy(source: Path, tmp: Path, name: str | None = None) -> Path:
    target = tmp / (name or source.name)
    if source.is_dir():
        shutil.copytree(source, target)
    else:
        shutil.copy2(source, target)
    return target


def wav(tmp: Path, name: str = "a.wav", seconds: float = 2.0, **kwargs: object) -> Path:
    y = (0.1 * np.random.default_rng(0).standard_normal(int(16000 * seconds))).astype(np.float32)
    path = tmp / name
    sf.write(path, y, 16000, **kwargs)  # type: ignore[arg-type]
    return path


def toml(tmp: Path, text: str, name: str = "cfg.toml") -> Path:
    path = tmp / name
    path.write_text(text)
    return path


def corpus_toml(corpus: Path) -> str:
    return (corpus / "corpus.toml").read_text()


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def nan_wav(path: Path) -> None:
    y, rate = sf.read(path, dtype="float32")
    y[len(y) // 3] = np.nan
    sf.write(path, y, rate, subtype="FLOAT")


def events(corpus: Path, dialog: str = "sim1_000") -> Path:
    return corpus / dialog / "events.csv"


def append_line(path: Path, line: str) -> None:
    path.write_text(path.read_text() + line + "\n")


def build(m: Materials, tmp: Path, *extra: str, corpus: Path | None = None, out: Path | None = None) -> list[str]:
    target = out or tmp / "ds"
    return ["dataset", "build", str(corpus or m.corpus), "--out", str(target), "--workers", "1", *extra]


def train_args(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["train", str(dataset), "--samples", "256", "--batch", "64", "--eval-every", "128", "--out", str(out),
            "--no-tensorboard", *extra]  # fmt: skip


# --------------------------------------------------------------------------------- features extract


@case("extract-missing-audio", "features extract", "the audio file does not exist", "no such file")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["features", "extract", str(tmp / "none.wav"), "--out", str(tmp / "o.npy")], tmp / "none.wav")


@case("extract-empty-audio", "features extract", "an audio file with no samples", "found none (empty file)")
def _(m: Materials, tmp: Path) -> Setup:
    path = tmp / "empty.wav"
    sf.write(path, np.zeros(0, np.float32), 16000)
    return Setup(["features", "extract", str(path), "--out", str(tmp / "o.npy")], path)


@case("extract-truncated-wav", "features extract", "a WAV cut short (its header promises more)", "truncated WAV")
def _(m: Materials, tmp: Path) -> Setup:
    path = wav(tmp, subtype="PCM_16")
    truncate(path)
    return Setup(["features", "extract", str(path), "--out", str(tmp / "o.npy")], path)


@case("extract-not-audio", "features extract", "a text file named .wav", "expected WAV or FLAC audio")
def _(m: Materials, tmp: Path) -> Setup:
    path = tmp / "notes.wav"
    path.write_text("not audio\n" * 50)
    return Setup(["features", "extract", str(path), "--out", str(tmp / "o.npy")], path)


@case("extract-nan", "features extract", "a float WAV with a NaN sample", "is nan; audio must be finite")
def _(m: Materials, tmp: Path) -> Setup:
    path = wav(tmp)
    nan_wav(path)
    return Setup(["features", "extract", str(path), "--out", str(tmp / "o.npy")], path)


@case("extract-inf", "features extract", "a float WAV with an infinite sample", "is inf; audio must be finite")
def _(m: Materials, tmp: Path) -> Setup:
    path = wav(tmp)
    y, rate = sf.read(path, dtype="float32")
    y[100] = np.inf
    sf.write(path, y, rate, subtype="FLOAT")
    return Setup(["features", "extract", str(path), "--out", str(tmp / "o.npy")], path)


@case("extract-too-short", "features extract", "audio shorter than the 1 s a state needs", "a state needs at least")
def _(m: Materials, tmp: Path) -> Setup:
    path = wav(tmp, seconds=0.5)
    return Setup(["features", "extract", str(path), "--out", str(tmp / "o.npy")], path)


@case("extract-stereo-no-channel", "features extract", "a two-channel file without --channel", "choose one")
def _(m: Materials, tmp: Path) -> Setup:
    path = tmp / "stereo.wav"
    sf.write(path, np.zeros((32000, 2), np.float32), 16000)
    return Setup(["features", "extract", str(path), "--out", str(tmp / "o.npy")], path)


@case("extract-bad-channel", "features extract", "--channel beyond the file's channels", "channel 3 does not exist")
def _(m: Materials, tmp: Path) -> Setup:
    path = wav(tmp)
    return Setup(["features", "extract", str(path), "--channel", "3", "--out", str(tmp / "o.npy")], path)


@case("extract-negative-channel", "features extract", "--channel -1", "channel -1 does not exist")
def _(m: Materials, tmp: Path) -> Setup:
    path = wav(tmp)
    return Setup(["features", "extract", str(path), "--channel", "-1", "--out", str(tmp / "o.npy")], path)


@case("extract-audio-is-folder", "features extract", "AUDIO is a folder", "expected an audio file, found a directory")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "d").mkdir()
    return Setup(["features", "extract", str(tmp / "d"), "--out", str(tmp / "o.npy")], tmp / "d")


@case("extract-out-is-folder", "features extract", "--out is a folder", "output must end in .npy or .csv")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["features", "extract", str(wav(tmp)), "--out", str(tmp)], tmp)


@case("extract-bad-suffix", "features extract", "--out not ending in .npy or .csv", "must end in .npy or .csv")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["features", "extract", str(wav(tmp)), "--out", str(tmp / "o.txt")], tmp / "o.txt")


@case("extract-out-folder-missing", "features extract", "--out in a folder that does not exist", "does not exist")
def _(m: Materials, tmp: Path) -> Setup:
    out = tmp / "no" / "o.npy"
    return Setup(["features", "extract", str(wav(tmp)), "--out", str(out)], out)


@case("extract-config-missing", "features extract", "--config names no file", "not a readable TOML file")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = tmp / "none.toml"
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-not-toml", "features extract", "--config is not TOML", "not a readable TOML file")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[features\nn_mels = 3\n")
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-not-a-table", "features extract", "features = 3 instead of a table", "must be a table")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "features = 3\n")
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-unknown-key", "features extract", "an unknown key in [features]", "no field(s) bogus")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[features]\nbogus = 1\n")
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-unknown-table", "features extract", "a misspelt table ([feature])", "unknown key(s) feature")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[feature]\nn_mels = 26\n")
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-impossible", "features extract", "an impossible value (f0_min = -1)", "FeatureConfig.f0_max")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[features]\nf0_min = -1.0\n")
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-wrong-type", "features extract", 'a value of the wrong type (n_mels = "40")', "n_mels='40'")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[features]\nn_mels = "40"\n')
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-bool-for-number", "features extract", "true where a number belongs", "expected a number")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[features]\nf0_min = true\n")
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


@case("extract-config-bad-choice", "features extract", "a choice outside its set (mel_scale)", "expected slaney|htk")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[features]\nmel_scale = "bark"\n')
    return Setup(["features", "extract", str(wav(tmp)), "--config", str(cfg), "--out", str(tmp / "o.npy")], cfg)


# ------------------------------------------------------------------------------------ corpus inspect


def inspect(path: Path, *extra: str) -> list[str]:
    return ["corpus", "inspect", str(path), *extra]


@case("inspect-missing", "corpus inspect", "the corpus folder does not exist", "")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(inspect(tmp / "none"), tmp / "none")


@case("inspect-not-a-corpus", "corpus inspect", "a folder that is no corpus", "")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "junk").mkdir()
    (tmp / "junk" / "x.txt").write_text("x\n")
    return Setup(inspect(tmp / "junk"), tmp / "junk")


@case("inspect-toml-broken", "corpus inspect", "corpus.toml is not TOML", "expected TOML")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "corpus.toml").write_text("name = \n")
    return Setup(inspect(c, "--format", "folder"), c / "corpus.toml")


@case("inspect-format-foreign", "corpus inspect", "corpus.toml of another format", "expected 'backchannel-folder'")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "corpus.toml").write_text(corpus_toml(c).replace('format = "backchannel-folder"', 'format = "other"'))
    return Setup(inspect(c), c / "corpus.toml")


@case("inspect-version-future", "corpus inspect", "corpus.toml of a future version", "this toolkit reads version 1")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "corpus.toml").write_text(corpus_toml(c).replace("version = 1", "version = 99"))
    return Setup(inspect(c), c / "corpus.toml")


@case("inspect-dialogs-not-table", "corpus inspect", "dialogs = 3 in corpus.toml", "[dialogs] must be a table")
def _(m: Materials, tmp: Path) -> Setup:
    c = tmp / "c"
    c.mkdir()
    (c / "corpus.toml").write_text('format = "backchannel-folder"\nversion = 1\ndialogs = 3\n')
    return Setup(inspect(c), c / "corpus.toml")


@case("inspect-strict", "corpus inspect --strict", "any problem, with --strict", "end")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,laugh,5.0,4.0,")
    return Setup(inspect(c, "--strict"), events(c))


def problem(id: str, bad: str, message: str) -> Callable[..., Callable[..., Setup]]:
    """A corpus problem: inspect lists it (status 1), naming the file."""
    return case(id, "corpus inspect", bad, message, status=1)


@problem("inspect-audio-missing", "a dialog's audio file is missing", "no such file")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "sim1_000" / "S1_A.wav").unlink()
    return Setup(inspect(c), c / "sim1_000" / "S1_A.wav")


@problem("inspect-truncated-wav", "a truncated WAV inside the corpus", "truncated WAV")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    truncate(c / "sim1_000" / "S1_A.wav")
    return Setup(inspect(c), c / "sim1_000" / "S1_A.wav")


@problem("inspect-nan-wav", "NaN samples in a corpus WAV", "audio must be finite")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    nan_wav(c / "sim1_000" / "S1_A.wav")
    return Setup(inspect(c), c / "sim1_000" / "S1_A.wav")


@problem("inspect-audio-not-audio", "a corpus WAV that is not audio", "expected readable WAV/FLAC audio")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "sim1_000" / "S1_A.wav").write_text("not audio\n" * 100)
    return Setup(inspect(c), c / "sim1_000" / "S1_A.wav")


@problem("inspect-dialog-folder-missing", "a listed dialog folder is missing", "no dialog folder")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    shutil.rmtree(c / "sim2_001")
    return Setup(inspect(c), c / "sim2_001")


@problem("inspect-speakers-wrong", "a dialog with one speaker listed", "speakers must be a list of two")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "corpus.toml").write_text(corpus_toml(c).replace('"S1_A",\n    "S1_B",', '"S1_A",', 1))
    return Setup(inspect(c), c / "corpus.toml")


@problem("inspect-channel-missing", "a channel the file does not have", "channel 5 of S1_A.wav does not exist")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    text = corpus_toml(c).replace('S1_A = "S1_A.wav"', 'S1_A = { file = "S1_A.wav", channel = 5 }', 1)
    (c / "corpus.toml").write_text(text)
    return Setup(inspect(c), c / "corpus.toml")


@problem("inspect-events-header", "events.csv with the wrong header", "expected the header speaker,kind,start,end")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    path = events(c)
    path.write_text("who,what,from,to\n" + "\n".join(path.read_text().splitlines()[1:]) + "\n")
    return Setup(inspect(c), path)


@problem("inspect-events-end-before-start", "an event whose end precedes its start", "end 4.0 is before start 5.0")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,laugh,5.0,4.0,")
    return Setup(inspect(c), events(c))


@problem("inspect-events-unknown-speaker", "an event of a speaker not in the dialog", "unknown speaker 'S9_Z'")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S9_Z,laugh,1.0,2.0,")
    return Setup(inspect(c), events(c))


@problem("inspect-events-unknown-kind", "an event of an unknown kind", "unknown event kind 'giggle'")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,giggle,1.0,2.0,")
    return Setup(inspect(c), events(c))


@problem("inspect-events-not-a-number", "an event time that is not a number", "expected start and end in seconds")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,laugh,soon,2.0,")
    return Setup(inspect(c), events(c))


@problem("inspect-events-not-finite", "an event time that is inf", "times must be finite")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,laugh,1.0,inf,")
    return Setup(inspect(c), events(c))


@problem("inspect-events-short-line", "an events line with too few cells", "expected speaker,kind,start,end")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,laugh")
    return Setup(inspect(c), events(c))


@problem("inspect-events-after-audio", "an event that starts after the audio ends", "starts after the audio ends")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,laugh,900.0,901.0,")
    return Setup(inspect(c), events(c))


@problem("inspect-events-not-utf8", "events.csv that is not UTF-8", "expected UTF-8 text")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    events(c).write_bytes(b"speaker,kind,start,end,text\nS1_A,laugh,1.0,2.0,\xff\xfe\n")
    return Setup(inspect(c), events(c))


@problem("inspect-channel-not-a-number", 'channel = "x" in corpus.toml', "expected a channel number")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    text = corpus_toml(c).replace('S1_A = "S1_A.wav"', 'S1_A = { file = "S1_A.wav", channel = "x" }', 1)
    (c / "corpus.toml").write_text(text)
    return Setup(inspect(c), c / "corpus.toml")


def annotated(m: Materials, tmp: Path, name: str, text: str | None) -> Path:
    """A copy of the corpus whose first dialog lists the annotation file ``name`` (written unless None)."""
    c = copy(m.corpus, tmp)
    if text is not None:
        (c / "sim1_000" / name).write_text(text)
    (c / "corpus.toml").write_text(
        corpus_toml(c).replace('session = "S1"', f'session = "S1"\nannotations = ["{name}"]', 1)
    )
    return c


@problem("inspect-annotation-missing", "an annotation file listed but absent", "no such annotation file; file skipped")
def _(m: Materials, tmp: Path) -> Setup:
    c = annotated(m, tmp, "gaze.eaf", None)
    return Setup(inspect(c), c / "sim1_000" / "gaze.eaf")


@problem("inspect-textgrid-broken", "a TextGrid that is not one", "expected a Praat TextGrid")
def _(m: Materials, tmp: Path) -> Setup:
    c = annotated(m, tmp, "x.TextGrid", "File type = garbage\n")
    return Setup(inspect(c), c / "sim1_000" / "x.TextGrid")


@problem("inspect-eaf-broken", "an ELAN file that does not parse", "expected an ELAN .eaf file")
def _(m: Materials, tmp: Path) -> Setup:
    c = annotated(m, tmp, "x.eaf", "<ANNOTATION_DOCUMENT><broken")
    return Setup(inspect(c), c / "sim1_000" / "x.eaf")


@problem("inspect-overlay-header", "an overlay CSV with the wrong header", "expected the header")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "ov").mkdir()
    (tmp / "ov" / "sim1_000.csv").write_text("garbage,,\n1,2\n")
    return Setup(inspect(m.corpus, "--overlay", str(tmp / "ov")), tmp / "ov" / "sim1_000.csv")


@problem("inspect-overlay-unknown-dialog", "an overlay file naming no dialog", "names no dialog of the corpus")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "ov").mkdir()
    (tmp / "ov" / "sim9_999.csv").write_text("speaker,kind,start,end\n")
    return Setup(inspect(m.corpus, "--overlay", str(tmp / "ov")), tmp / "ov" / "sim9_999.csv")


@case("inspect-overlay-missing", "corpus inspect --overlay", "an overlay folder that does not exist", "no such overlay")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(inspect(m.corpus, "--overlay", str(tmp / "nope")), tmp / "nope")


@case("inspect-tolerance-type", "corpus inspect", 'tolerance_s = "abc" in corpus.toml', "expected seconds >= 0")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "corpus.toml").write_text(corpus_toml(c).replace("tolerance_s = 0.5", 'tolerance_s = "abc"'))
    return Setup(inspect(c), c / "corpus.toml")


@case("inspect-a-file", "corpus inspect", "PATH is a file, not a corpus folder", "found neither")
def _(m: Materials, tmp: Path) -> Setup:
    path = copy(m.corpus / "corpus.toml", tmp)
    return Setup(inspect(path), path)


# ------------------------------------------------------------------------------------- corpus plot


@case("plot-unknown-dialog", "corpus plot", "a dialog id the corpus does not have", "nope")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["corpus", "plot", str(m.corpus), "nope", "--out", str(tmp / "p.png")], m.corpus)


@case("plot-out-folder-missing", "corpus plot", "--out in a folder that does not exist", "does not exist")
def _(m: Materials, tmp: Path) -> Setup:
    out = tmp / "no" / "p.png"
    return Setup(["corpus", "plot", str(m.corpus), "sim1_000", "--out", str(out)], out)


@case("plot-window-reversed", "corpus plot", "--start after --end", "must satisfy 0 <= start < end")
def _(m: Materials, tmp: Path) -> Setup:
    args = ["corpus", "plot", str(m.corpus), "sim1_000", "--start", "10", "--end", "2", "--out", str(tmp / "p.png")]
    return Setup(args, "--start 10.0 / --end 2.0")


@case("plot-window-outside", "corpus plot", "--start beyond the dialog's end", "must satisfy 0 <= start < end")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["corpus", "plot", str(m.corpus), "sim1_000", "--start", "500", "--out", str(tmp / "p.png")],
                 "--start 500.0")  # fmt: skip


# --------------------------------------------------------------------------------- simulate corpus


def simulate(out: Path, *extra: str) -> list[str]:
    return ["simulate", "corpus", str(out), "--dialogs", "2", "--sessions", "1", "--minutes", "0.2", *extra]


@case("simulate-out-is-file", "simulate corpus", "OUT is a file", "found a file")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "f").write_text("keep\n")
    return Setup(simulate(tmp / "f"), tmp / "f")


@case("simulate-unrelated-folder", "simulate corpus", "OUT is someone's folder", "is not a corpus")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "mine").mkdir()
    (tmp / "mine" / "thesis.tex").write_text("years of work\n")
    return Setup(simulate(tmp / "mine"), tmp / "mine")


@case("simulate-overwrite-unrelated", "simulate corpus --overwrite", "--overwrite of someone's folder", "not a corpus")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "mine").mkdir()
    (tmp / "mine" / "thesis.tex").write_text("years of work\n")
    return Setup(simulate(tmp / "mine", "--overwrite"), tmp / "mine")


@case(
    "simulate-overwrite-recorded", "simulate corpus --overwrite", "--overwrite of a recorded corpus", "backchannel.sim"
)
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "corpus.toml").write_text(corpus_toml(c).replace('generator = "backchannel.sim"', 'generator = "studio"'))
    return Setup(simulate(c, "--overwrite"), c / "corpus.toml")


@case(
    "simulate-overwrite-mixed", "simulate corpus --overwrite", "--overwrite of a corpus holding a user's file", "notes"
)
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "notes.txt").write_text("mine\n")
    return Setup(simulate(c, "--overwrite"), c)


@case("simulate-complete", "simulate corpus", "OUT is a complete corpus (no --overwrite)", "exists and is complete")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    return Setup(["simulate", "corpus", str(c), "--dialogs", "2", "--sessions", "2", "--minutes", "0.25",
                  "--seed", "1"], c)  # fmt: skip


@case("simulate-other-settings", "simulate corpus", "OUT holds a corpus of other settings", "holds another corpus")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    return Setup(simulate(c), c)


@case("simulate-toml-broken", "simulate corpus", "OUT's corpus.toml is not TOML", "expected the TOML")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "corpus.toml").write_text("[[[\n")
    return Setup(simulate(c), c / "corpus.toml")


@case("simulate-no-dialogs", "simulate corpus", "--dialogs 0", "must be >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["simulate", "corpus", str(tmp / "c"), "--dialogs", "0"], "--dialogs 0")


@case("simulate-negative-minutes", "simulate corpus", "--minutes -1", "must be >= 0")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["simulate", "corpus", str(tmp / "c"), "--minutes", "-1"], "--minutes -1.0")


@case("simulate-too-short", "simulate corpus", "--minutes too short for a dialog", "too short for a dialog")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["simulate", "corpus", str(tmp / "c"), "--minutes", "0.001"], "--minutes 0.001")


@case("simulate-workers-zero", "simulate corpus", "--workers 0", "expected a number of processes >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(simulate(tmp / "c", "--workers", "0"), "--workers 0")


# ----------------------------------------------------------------------------------- dataset build


@case("build-corpus-missing", "dataset build", "CORPUS does not exist", "")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(build(m, tmp, corpus=tmp / "none"), tmp / "none")


@case("build-out-unrelated", "dataset build", "--out is someone's folder", "is not a dataset")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "mine").mkdir()
    (tmp / "mine" / "thesis.tex").write_text("years of work\n")
    return Setup(build(m, tmp, out=tmp / "mine"), tmp / "mine")


@case("build-force-unrelated", "dataset build --force", "--force on someone's folder", "nothing was changed")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "mine").mkdir()
    (tmp / "mine" / "thesis.tex").write_text("years of work\n")
    return Setup(build(m, tmp, "--force", out=tmp / "mine"), tmp / "mine")


@case("build-force-corpus", "dataset build --force", "--out is the corpus itself, with --force", "corpus.toml")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    return Setup(build(m, tmp, "--force", corpus=c, out=c), c)


@case(
    "build-force-foreign-manifest",
    "dataset build --force",
    "--out has a manifest.json of another tool",
    "not a dataset",
)
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "other").mkdir()
    (tmp / "other" / "manifest.json").write_text('{"format": "someone-else"}\n')
    return Setup(build(m, tmp, "--force", out=tmp / "other"), tmp / "other")


@case("build-out-is-file", "dataset build", "--out is a file", "must be a folder")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "f").write_text("keep\n")
    return Setup(build(m, tmp, out=tmp / "f"), tmp / "f")


@case("build-config-not-toml", "dataset build", "--config is not TOML", "not a readable TOML file")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "folds = \n")
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-unknown-key", "dataset build", "an unknown top-level key (fold = ...)", "unknown key(s) fold")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, 'fold = "speaker"\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-reward-type", "dataset build", 'window_s = "ten" in [reward]', "[reward]: RewardConfig.window_s")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[reward]\nwindow_s = "ten"\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-reward-unknown", "dataset build", "an unknown key in [reward]", "RewardConfig has no field(s)")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[reward]\nwindow = 10\n")
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-shard-rows-zero", "dataset build", "--shard-rows 0", "expected rows >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(build(m, tmp, "--shard-rows", "0"), "--shard-rows 0")


@case("build-config-store-states", "dataset build", 'states = "int8" in [store]', "[store]: StoreConfig.states")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[store]\nstates = "int8"\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-ray-address", "dataset build", "--ray that is no address", "expected auto, local or HOST:PORT")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(build(m, tmp, "--ray", "my-cluster"), "--ray 'my-cluster'")


@case("build-config-reward-kinds", "dataset build", "an unknown connection-event kind", "RewardConfig.kinds")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[reward]\nkinds = ["laugh", "wink"]\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-reward-kinds-type", "dataset build", "kinds = a string, not a list", "expected a list of str")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[reward]\nkinds = "laugh"\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-kinds-unknown", "dataset build", "an unknown backchannel kind in [kinds]", "[kinds]: ActionsConfig")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[kinds]\nactions = ["laugh", "wink"]\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-kinds-gaps", "dataset build", "one gap for two kinds in [kinds]", "one value per action")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, '[kinds]\nactions = ["laugh", "nod"]\nmin_gap_s = [0.5]\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-reward-window", "dataset build", "window_s = 0", "RewardConfig.window_s=0.0 must be > 0")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[reward]\nwindow_s = 0\n")
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-folds", "dataset build", 'folds = "dialog"', "expected session|speaker")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, 'folds = "dialog"\n')
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-features-type", "dataset build", "hop_length = 1.5 in [features]", "expected a whole number")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "[features]\nhop_length = 1.5\n")
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-config-reward-not-table", "dataset build", "reward = 3 instead of a table", "[reward] must be a table")
def _(m: Materials, tmp: Path) -> Setup:
    cfg = toml(tmp, "reward = 3\n")
    return Setup(build(m, tmp, "--config", str(cfg)), cfg)


@case("build-other-config", "dataset build", "--out was built from another config", "another config")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    cfg = toml(tmp, "[reward]\nwindow_s = 10\n")
    return Setup(build(m, tmp, "--config", str(cfg), out=ds), ds)


@case("build-manifest-broken", "dataset build", "--out's manifest.json is corrupt", "expected a JSON object")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "manifest.json").write_text('{"format": "backchannel-dataset", ')
    return Setup(build(m, tmp, out=ds), ds / "manifest.json")


@case("build-strict-missing-kind", "dataset build --strict", "--strict and a CE kind no dialog has", "lack")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    path = events(c)
    path.write_text("\n".join(r for r in path.read_text().splitlines() if ",nod," not in r) + "\n")
    path = events(c, "sim2_001")
    path.write_text("\n".join(r for r in path.read_text().splitlines() if ",nod," not in r) + "\n")
    return Setup(build(m, tmp, "--strict", corpus=c), c)


@case("build-every-dialog-broken", "dataset build", "no dialog of the corpus is readable", "no readable dialogs")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    for d in ("sim1_000", "sim2_001"):
        truncate(c / d / f"S{d[3]}_A.wav")
    return Setup(build(m, tmp, corpus=c), c)


@case("build-workers-zero", "dataset build", "--workers 0", "expected a number of processes >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["dataset", "build", str(m.corpus), "--out", str(tmp / "ds"), "--workers", "0"], "--workers 0")


@case(
    "build-every-trajectory-fails",
    "dataset build",
    "every dialog shorter than a state's 1 s",
    "every trajectory failed",
)
def _(m: Materials, tmp: Path) -> Setup:
    from backchannel.corpus import DialogRecord, FolderCorpusWriter

    c = tmp / "short"
    y = (0.05 * np.random.default_rng(1).standard_normal(8000)).astype(np.float32)
    writer = FolderCorpusWriter(c, name="short")
    for dialog, session in (("d1", "s1"), ("d2", "s2")):  # two sessions: folds could exist
        writer.write(DialogRecord(dialog, session, ("A", "B"), {"A": y, "B": y}, 16000))
    return Setup(build(m, tmp, corpus=c), c)


def dropped(id: str, bad: str, message: str) -> Callable[..., Callable[..., Setup]]:
    """Data dropped by a build: it finishes (status 1) and its summary lists the file and the reason."""
    return case(id, "dataset build", bad, message, status=1)


@dropped("build-audio-missing", "a dialog's audio is missing", "no such file")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    (c / "sim1_000" / "S1_A.wav").unlink()
    return Setup(build(m, tmp, corpus=c), c / "sim1_000" / "S1_A.wav", out=tmp / "ds")


@dropped("build-truncated-wav", "a truncated WAV in the corpus", "truncated WAV")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    truncate(c / "sim1_000" / "S1_A.wav")
    return Setup(build(m, tmp, corpus=c), c / "sim1_000" / "S1_A.wav", out=tmp / "ds")


@dropped("build-nan-wav", "NaN samples in a corpus WAV", "audio must be finite")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    nan_wav(c / "sim1_000" / "S1_A.wav")
    return Setup(build(m, tmp, corpus=c), c / "sim1_000" / "S1_A.wav", out=tmp / "ds")


@dropped("build-events-end-before-start", "an events line whose end precedes its start", "is before start")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,laugh,5.0,4.0,")
    return Setup(build(m, tmp, corpus=c), events(c), out=tmp / "ds")


@dropped("build-events-unknown-kind", "an events line of an unknown kind", "unknown event kind")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    append_line(events(c), "S1_A,giggle,1.0,2.0,")
    return Setup(build(m, tmp, corpus=c), events(c), out=tmp / "ds")


@case("build-corpus-is-file", "dataset build", "CORPUS is a file", "found neither")
def _(m: Materials, tmp: Path) -> Setup:
    path = copy(m.corpus / "corpus.toml", tmp)
    return Setup(build(m, tmp, corpus=path), path)


# ------------------------------------------------------------------------------------ dataset info


def info(ds: Path) -> list[str]:
    return ["dataset", "info", str(ds)]


@case("info-not-a-dataset", "dataset info", "a folder that is no dataset", "no manifest")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(info(tmp), tmp / "manifest.json")


@case("info-manifest-broken", "dataset info", "manifest.json is not JSON", "expected a JSON object")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "manifest.json").write_text("{")
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-list", "dataset info", "manifest.json holds a list", "expected a JSON object, found list")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "manifest.json").write_text("[]")
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-format", "dataset info", "manifest.json of another format", "expected 'backchannel-dataset'")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    (ds / "manifest.json").write_text(json.dumps({**data, "format": "other"}))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-version", "dataset info", "manifest.json of a future version", "version 99")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    (ds / "manifest.json").write_text(json.dumps({**data, "version": 99}))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-no-trajectories", "dataset info", "manifest.json without trajectories", "expected trajectories")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    del data["trajectories"]
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-bad-trajectory", "dataset info", "a trajectory entry with a foreign key", "expected trajectories")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["trajectories"][0]["colour"] = "red"
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-states-truncated", "dataset info", "states.npy cut short", "states.npy")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    truncate(ds / "states.npy")
    return Setup(info(ds), ds / "states.npy")


@case("info-states-missing", "dataset info", "states.npy is missing", "unreadable")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "states.npy").unlink()
    return Setup(info(ds), ds / "states.npy")


@case("info-actions-dtype", "dataset info", "actions.npy of another dtype", "expected uint8")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    np.save(ds / "actions.npy", np.load(ds / "actions.npy").astype(np.int64))
    return Setup(info(ds), ds / "actions.npy")


@case("info-rewards-shape", "dataset info", "rewards.npy of another length", "expected float32")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    np.save(ds / "rewards.npy", np.load(ds / "rewards.npy")[:-3])
    return Setup(info(ds), ds / "rewards.npy")


@case("info-states-empty", "dataset info", "states.npy of zero bytes", "unreadable")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "states.npy").write_bytes(b"")
    return Setup(info(ds), ds / "states.npy")


@case("info-actions-value", "dataset info", "an action other than 0 or 1 in actions.npy", "expected actions 0 or 1")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    actions = np.load(ds / "actions.npy")
    actions[7] = 2
    np.save(ds / "actions.npy", actions)
    return Setup(info(ds), ds / "actions.npy")


@case("info-rewards-nan", "dataset info", "a NaN reward in rewards.npy", "expected finite rewards, found nan at row 5")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    rewards = np.load(ds / "rewards.npy")
    rewards[5] = np.nan
    np.save(ds / "rewards.npy", rewards)
    return Setup(info(ds), ds / "rewards.npy")


@case("info-manifest-offset-type", "dataset info", "a trajectory offset that is not a number", "trajectory 1: expected")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["trajectories"][1]["offset"] = None
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-rows-outside", "dataset info", "a trajectory reaching past the arrays", "rows inside the")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["trajectories"][-1]["length"] += 10
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-counts", "dataset info", "a negative tuple count", "expected counts.tuples and state_dim >= 0")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["counts"]["tuples"] = -1
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-problems-type", "dataset info", "problems that are not a list of records", "problems")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["problems"] = "none"
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-config-type", "dataset info", "a config that is not a table", "config")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["config"] = True
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-manifest-config-reward-type", "dataset info", "a config.reward that is not a table", "config")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["config"]["reward"] = [1]
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-shard-missing", "dataset info", "a sharded store missing a shard's states", "unreadable")
def _(m: Materials, tmp: Path) -> Setup:
    ds = tmp / "ds"
    build_dataset(m.corpus, ds, config=DatasetConfig(store=StoreConfig(shard_rows=500)), workers=1, warn=lambda m: None)
    (ds / "shards" / "00001" / "states.npy").unlink()
    return Setup(info(ds), ds / "shards" / "00001" / "states.npy")


@case("info-manifest-kinds-type", "dataset info", "missing_ce_kinds that is not a table", "missing_ce_kinds")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    data = json.loads((ds / "manifest.json").read_text())
    data["missing_ce_kinds"] = True
    (ds / "manifest.json").write_text(json.dumps(data))
    return Setup(info(ds), ds / "manifest.json")


@case("info-folds-held-out", "dataset info", "a fold whose held_out is not a name", "held_out")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    folds = json.loads((ds / "folds.json").read_text())
    folds[1]["held_out"] = 7
    (ds / "folds.json").write_text(json.dumps(folds))
    return Setup(info(ds), ds / "folds.json")


@case("info-events-shape", "dataset info", "events.npy of another shape", "expected uint8")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    np.save(ds / "events.npy", np.load(ds / "events.npy")[:, :3])
    return Setup(info(ds), ds / "events.npy")


@case("info-folds-missing", "dataset info", "folds.json is missing", "found no file")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "folds.json").unlink()
    return Setup(info(ds), ds / "folds.json")


@case("info-folds-broken", "dataset info", "folds.json is not JSON", "expected the folds as JSON")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "folds.json").write_text("[{")
    return Setup(info(ds), ds / "folds.json")


@case("info-folds-index", "dataset info", "folds.json names a trajectory that does not exist", "fold 0: expected")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    folds = json.loads((ds / "folds.json").read_text())
    folds[0]["train"].append(999)
    (ds / "folds.json").write_text(json.dumps(folds))
    return Setup(info(ds), ds / "folds.json")


@case("info-folds-empty", "dataset info", "folds.json holds no fold", "expected a non-empty list of folds")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "folds.json").write_text("[]")
    return Setup(info(ds), ds / "folds.json")


@case("info-normalization-missing", "dataset info", "normalization.npz is missing", "found no file")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "normalization.npz").unlink()
    return Setup(info(ds), ds / "normalization.npz")


@case("info-normalization-broken", "dataset info", "normalization.npz is not an npz", "unreadable file")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    (ds / "normalization.npz").write_bytes(b"PK\x03\x04 broken")
    return Setup(info(ds), ds / "normalization.npz")


@case("info-normalization-truncated", "dataset info", "normalization.npz cut short", "unreadable file")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    truncate(ds / "normalization.npz")
    return Setup(info(ds), ds / "normalization.npz")


@case("info-normalization-key", "dataset info", "normalization.npz lacks a fold's mean", "expected mean_1")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    with np.load(ds / "normalization.npz") as data:
        stats = {k: data[k] for k in data.files if k != "mean_1"}
    np.savez(ds / "normalization.npz", **stats)
    return Setup(info(ds), ds / "normalization.npz")


@case("info-normalization-nan", "dataset info", "a NaN in normalization.npz", "finite")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    with np.load(ds / "normalization.npz") as data:
        stats = {k: data[k].copy() for k in data.files}
    stats["std_0"][3] = np.nan
    np.savez(ds / "normalization.npz", **stats)
    return Setup(info(ds), ds / "normalization.npz")


@case("info-normalization-zero-std", "dataset info", "a zero standard deviation", "std_0 has entries <= 0")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    with np.load(ds / "normalization.npz") as data:
        stats = {k: data[k].copy() for k in data.files}
    stats["std_0"][3] = 0.0
    np.savez(ds / "normalization.npz", **stats)
    return Setup(info(ds), ds / "normalization.npz")


# ------------------------------------------------------------------------------- dataset plot, export


@case(
    "dataset-plot-trajectory", "dataset plot", "a trajectory number beyond the dataset", "trajectory 99 does not exist"
)
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["dataset", "plot", str(m.dataset), "99", "--out", str(tmp / "t.png")], m.dataset)


@case("dataset-plot-out-folder", "dataset plot", "--out in a folder that does not exist", "does not exist")
def _(m: Materials, tmp: Path) -> Setup:
    out = tmp / "no" / "t.png"
    return Setup(["dataset", "plot", str(m.dataset), "1", "--out", str(out)], out)


@case("export-d3rlpy-suffix", "dataset export", "--to d3rlpy with --out not .h5", "name it FILE.h5")
def _(m: Materials, tmp: Path) -> Setup:
    out = tmp / "d.txt"
    return Setup(["dataset", "export", str(m.dataset), "--to", "d3rlpy", "--out", str(out)], out)


@case("export-d3rlpy-folder", "dataset export", "--to d3rlpy into a folder that does not exist", "does not exist")
def _(m: Materials, tmp: Path) -> Setup:
    out = tmp / "no" / "d.h5"
    return Setup(["dataset", "export", str(m.dataset), "--to", "d3rlpy", "--out", str(out)], out)


@case("export-minari-exists", "dataset export", "--to minari where that id exists", "choose another --id")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "m" / "backchannel" / "laughs-v0").mkdir(parents=True)
    return Setup(["dataset", "export", str(m.dataset), "--to", "minari", "--out", str(tmp / "m")],
                 tmp / "m" / "backchannel" / "laughs-v0", out=tmp / "m")  # fmt: skip


@case("dataset-plot-arrays", "dataset plot", "a dataset of other states than the 209 named", "named states to plot")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["dataset", "plot", str(m.arrays), "1", "--out", str(tmp / "t.png")], m.arrays)


@case("export-minari-out-file", "dataset export", "--to minari with --out a file", "is a folder")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "f").write_text("keep\n")
    return Setup(["dataset", "export", str(m.dataset), "--to", "minari", "--out", str(tmp / "f")], tmp / "f")


@case("export-not-a-dataset", "dataset export", "DATASET is no dataset", "no manifest")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["dataset", "export", str(tmp), "--to", "d3rlpy", "--out", str(tmp / "d.h5")], tmp / "manifest.json")


# ------------------------------------------------------------------------------------------- train


@case("train-dataset-missing", "train", "DATASET does not exist", "no manifest")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(tmp / "none", tmp / "run"), tmp / "none" / "manifest.json")


@case("train-fold-missing", "train", "--fold beyond the dataset's folds", "no fold 7")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--fold", "7"), m.dataset)


@case("train-fold-negative", "train", "--fold -1", "TrainConfig.fold=-1 must be >= 0")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--fold", "-1"), "--fold -1")


@case("train-seq-len-too-long", "train", "--seq-len longer than every trajectory", "choose a shorter --seq-len")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--model", "fc-lstm", "--seq-len", "5000"), m.dataset)


@case(
    "train-product-seq-len",
    "train",
    "several models, one whose --seq-len fits no trajectory: refused before any run trains",
    "choose a shorter --seq-len",
)
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "runs", "--model", "mlp,fc-lstm", "--seq-len", "5000"), m.dataset)


@case("train-burn-in", "train", "--burn-in not below --seq-len", "TrainConfig.burn_in=80 must be in [0, seq_len)")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--burn-in", "80"), "--burn-in 80")


@case("train-samples-zero", "train", "--samples 0", "TrainConfig.samples=0 must be >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--samples", "0"), "--samples 0")


@case("train-lr-negative", "train", "--lr -0.1", "TrainConfig.lr=-0.1 must be a finite number > 0")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--lr", "-0.1"), "--lr -0.1")


@case("train-polyak", "train", "--polyak 2", "TrainConfig.polyak=2.0 must be in [0, 1]")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--polyak", "2"), "--polyak 2.0")


@case("train-gamma", "train", "--gamma 1", "LearnerConfig.gamma=1.0 must be in [0, 1)")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--gamma", "1"), "--gamma 1.0")


@case("train-target-update", "train", "--target-update 0", "TrainConfig.target_update=0 must be >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--target-update", "0"), "--target-update 0")


@case("train-eval-every", "train", "--eval-every 0", "TrainConfig.eval_every=0 must be >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--eval-every", "0"), "--eval-every 0")


@case("train-batch", "train", "--batch 0", "TrainConfig.batch=0 must be >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--batch", "0"), "--batch 0")


@case("train-sequences", "train", "--sequences 0", "TrainConfig.sequences=0 must be >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--sequences", "0"), "--sequences 0")


@case("train-laugh-weight", "train", "--laugh-weight 0", "TrainConfig.laugh_weight=0.0 must be a finite number > 0")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--laugh-weight", "0"), "--laugh-weight 0.0")


@case("train-cql-alpha", "train", "--cql-alpha -1", "LearnerConfig.cql_alpha=-1.0 must be >= 0")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--learner", "cql", "--cql-alpha", "-1"), "--cql-alpha -1.0")


@case("train-bcq-threshold", "train", "--bcq-threshold 2", "LearnerConfig.bcq_threshold=2.0 must be in [0, 1]")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--learner", "bcq", "--bcq-threshold", "2"), "--bcq-threshold 2.0")


@case("train-threads", "train", "--threads 0", "expected a number of CPU threads >= 1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--threads", "0"), "threads=0")


@case("train-dataset-is-corpus", "train", "DATASET is a corpus", "no manifest; not a dataset")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.corpus, tmp / "run"), m.corpus / "manifest.json")


@case("train-device", "train", "--device tpu", "expected auto, cpu or cuda")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "run", "--device", "tpu"), "device 'tpu'")


@case("train-run-exists", "train", "RUN exists, without --resume", "pass --resume to continue it")
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    return Setup(train_args(m.dataset, run), run)


@case("train-resume-nothing", "train --resume", "--resume of a RUN that does not exist", "expected a checkpoint")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(train_args(m.dataset, tmp / "typo", "--resume"), tmp / "typo" / "checkpoint" / "state.json")


@case("train-resume-foreign", "train --resume", "--resume of a folder with no checkpoint", "expected a checkpoint")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "run").mkdir()
    (tmp / "run" / "notes.txt").write_text("x\n")
    return Setup(train_args(m.dataset, tmp / "run", "--resume"), tmp / "run" / "checkpoint" / "state.json")


@case(
    "train-resume-state-broken", "train --resume", "a corrupt checkpoint/state.json", "expected the checkpoint's JSON"
)
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    (run / "checkpoint" / "state.json").write_text('{"samples": ')
    return Setup(train_args(m.dataset, run, "--resume"), run / "checkpoint" / "state.json")


@case("train-resume-state-keys", "train --resume", "state.json without its keys", "missing or wrong")
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    (run / "checkpoint" / "state.json").write_text('{"samples": "many"}')
    return Setup(train_args(m.dataset, run, "--resume"), run / "checkpoint" / "state.json")


@case("train-resume-rng-state", "train --resume", "a numpy_rng that is no generator's state", "PCG64")
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    where = run / "checkpoint" / "state.json"
    data = json.loads(where.read_text())
    data["numpy_rng"]["state"] = {"state": "x", "inc": 1}
    where.write_text(json.dumps(data))
    return Setup(train_args(m.dataset, run, "--resume"), where)


@case(
    "train-resume-weights-broken",
    "train --resume",
    "a corrupt checkpoint/state.safetensors",
    "unreadable or mismatched",
)
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    truncate(run / "checkpoint" / "state.safetensors")
    return Setup(train_args(m.dataset, run, "--resume"), run / "checkpoint" / "state.safetensors")


@case("train-resume-other-config", "train --resume", "--resume with other settings", "was trained with another config")
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    return Setup(train_args(m.dataset, run, "--resume", "--lr", "0.01"), run)


@case("train-resume-metrics-broken", "train --resume", "a corrupt metrics.csv", "expected the columns")
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    (run / "metrics.csv").write_text("garbage\n1,2\n")
    return Setup(train_args(m.dataset, run, "--resume"), run / "metrics.csv")


@case("train-resume-metrics-row", "train --resume", "a metrics.csv row with a bad sample count", "metrics.csv:3")
def _(m: Materials, tmp: Path) -> Setup:
    run = copy(m.run, tmp)
    lines = (run / "metrics.csv").read_text().splitlines()
    lines[2] = "many" + lines[2][lines[2].index(",") :]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    return Setup(train_args(m.dataset, run, "--resume"), run / "metrics.csv:3")


@case("train-empty-test-split", "train", "a fold whose test split is empty", "expected trajectories in its test split")
def _(m: Materials, tmp: Path) -> Setup:
    ds = copy(m.dataset, tmp)
    folds = json.loads((ds / "folds.json").read_text())
    folds[0]["train"] += folds[0]["test"]
    folds[0]["test"] = []
    (ds / "folds.json").write_text(json.dumps(folds))
    return Setup(train_args(ds, tmp / "run"), ds / "folds.json")


# ---------------------------------------------------------------------------------------- evaluate


@case(
    "evaluate-other-fold",
    "evaluate",
    "a run evaluated on a fold it was not trained on (its training data would be test data)",
    "trained on fold 0, evaluated on fold 1",
)
def _(m: Materials, tmp: Path) -> Setup:
    out = tmp / "eval"
    args = ["evaluate", str(m.run), "--dataset", str(m.dataset), "--fold", "1", "--out", str(out)]
    return Setup(args, m.run / "model" / "model.json", out)


@case("evaluate-negative-bootstrap", "evaluate", "a negative number of bootstrap resamples", "--bootstrap")
def _(m: Materials, tmp: Path) -> Setup:
    out = tmp / "eval"
    args = ["evaluate", str(m.run), "--dataset", str(m.dataset), "--bootstrap", "-1", "--out", str(out)]
    return Setup(args, "--bootstrap", out)


@case(
    "evaluate-config-unknown-setting",
    "evaluate",
    "an evaluation's settings file with a setting that does not exist (a typo)",
    "has no field(s) bootstraps",
)
def _(m: Materials, tmp: Path) -> Setup:
    settings = toml(tmp, "[ope]\nhorizon = 100\nbootstraps = 20\n", "evaluate.toml")
    out = tmp / "eval"
    args = ["evaluate", str(m.run), "--dataset", str(m.dataset), "--config", str(settings), "--out", str(out)]
    return Setup(args, settings, out)


@case(
    "evaluate-config-and-an-option",
    "evaluate",
    "a settings file and a settings option on the same line (which one holds?)",
    "--horizon",
)
def _(m: Materials, tmp: Path) -> Setup:
    settings = toml(tmp, "[ope]\nhorizon = 100\n", "evaluate.toml")
    out = tmp / "eval"
    args = ["evaluate", str(m.run), "--dataset", str(m.dataset), "--config", str(settings), "--horizon", "50"]
    return Setup([*args, "--out", str(out)], f"--config {settings}", out)


# ------------------------------------------------------------------------------------------- agent


def _damaged_model(m: Materials, tmp: Path, change: Callable[[dict[str, object]], None]) -> Path:
    """A copy of the trained run whose model.json's agent spec ``change`` edits."""
    run = tmp / "run"
    shutil.copytree(m.run / "model", run / "model")
    meta = json.loads((run / "model" / "model.json").read_text())
    change(meta["agent"])
    (run / "model" / "model.json").write_text(json.dumps(meta))
    return run


def _agent_run(m: Materials, run: Path, tmp: Path) -> list[str]:
    audio = next(m.corpus.glob("*/*.wav"))
    return ["agent", "run", str(run), "--audio", str(audio), "--out", str(tmp / "decisions.csv")]


@case("agent-kind-model-for-two-outputs", "agent run", "a kind model of 5 kinds beside a 2-output network", "outputs")
def _(m: Materials, tmp: Path) -> Setup:
    from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig

    def change(spec: dict[str, object]) -> None:
        spec["kind_model"] = ActionModel(ActionsConfig(actions=ACTION_KINDS)).to_dict()
        spec["actions"] = ["none", *ACTION_KINDS]

    run = _damaged_model(m, tmp, change)
    return Setup(_agent_run(m, run, tmp), run / "model" / "model.json", tmp / "decisions.csv")


@case("agent-kind-model-damaged", "agent run", "an unknown kind in the agent spec's kind_model", "kind_model")
def _(m: Materials, tmp: Path) -> Setup:
    def change(spec: dict[str, object]) -> None:
        spec["kind_model"] = {"kinds": {"actions": ["wink"]}, "config": {}, "step_s": 0.025, "lengths": []}

    run = _damaged_model(m, tmp, change)
    return Setup(_agent_run(m, run, tmp), run / "model" / "model.json", tmp / "decisions.csv")


# ---------------------------------------------------------------- what once slipped through (issue 31)


@case("agent-run-negative-seed", "agent run", "--seed -1 (a seed is an integer >= 0)", "expected an integer 0..2**64-1")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup([*_agent_run(m, m.run, tmp), "--seed", "-1"], "--seed -1", tmp / "decisions.csv")


@case("agent-run-out-is-folder", "agent run", "--out is a folder", "must be a file to write, found a folder")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "d").mkdir()
    args = _agent_run(m, m.run, tmp)
    return Setup([*args[:-1], str(tmp / "d")], tmp / "d")


@case("agent-run-mix-is-folder", "agent run", "--mix is a folder", "must be a file to write, found a folder")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "d").mkdir()
    return Setup([*_agent_run(m, m.run, tmp), "--mix", str(tmp / "d")], tmp / "d", tmp / "decisions.csv")


@case("agent-run-audio-too-short", "agent run", "audio shorter than one 25 ms step", "a decision needs one step")
def _(m: Materials, tmp: Path) -> Setup:
    short = wav(tmp, "short.wav", seconds=0.01)
    return Setup(["agent", "run", str(m.run), "--audio", str(short), "--out", str(tmp / "d.csv")], short, tmp / "d.csv")


@case("agent-run-empty-onnx", "agent run", "an empty .onnx file", "an empty file (0 bytes), not an ONNX model")
def _(m: Materials, tmp: Path) -> Setup:
    empty = tmp / "model.onnx"
    empty.write_bytes(b"")
    return Setup(_agent_run(m, empty, tmp), empty, tmp / "decisions.csv")


@case("export-out-is-folder", "export", "--out names a folder", "must be a file to write, found a folder")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "model.onnx").mkdir()
    return Setup(["export", str(m.run), "--out", str(tmp / "model.onnx")], tmp / "model.onnx")


@case("reproduce-out-is-file", "reproduce", "--out is a file", "--out must be a folder, found a file")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "report").write_text("notes\n")
    return Setup(["reproduce", "--quick", "--out", str(tmp / "report")], tmp / "report")


@problem("inspect-stereo-speaker-file", "a speaker's own file is stereo, no channel given", "has 2 channels; say which")
def _(m: Materials, tmp: Path) -> Setup:
    c = copy(m.corpus, tmp)
    audio, rate = sf.read(c / "sim1_000" / "S1_A.wav", dtype="float32")
    sf.write(c / "sim1_000" / "S1_A.wav", np.stack([audio, audio], axis=1), rate, subtype="PCM_16")
    return Setup(inspect(c), c / "corpus.toml")


@case("build-one-session", "dataset build", "a corpus of one session", "leave-one-session-out folds need at least two")
def _(m: Materials, tmp: Path) -> Setup:
    corpus = tmp / "corpus"
    simulate_corpus(corpus, config=SimConfig(dialogs=1, sessions=1, minutes=0.25), seed=1, workers=1)
    return Setup(["dataset", "build", str(corpus), "--out", str(tmp / "ds"), "--workers", "1"], corpus, tmp / "ds")


# ------------------------------------------------------------------------------------------- report


@case("reproduce-out-other", "reproduce", "--out holds something else", "holds no reproduce experiment")
def _(m: Materials, tmp: Path) -> Setup:
    (tmp / "other").mkdir()
    (tmp / "other" / "notes.txt").write_text("keep\n")
    return Setup(["reproduce", "--experiment", "kinds", "--out", str(tmp / "other")], tmp / "other", tmp / "other")


@case(
    "reproduce-kinds-not-sim", "reproduce", "--experiment kinds with a corpus of files", "built-in simulated world only"
)
def _(m: Materials, tmp: Path) -> Setup:
    args = ["reproduce", "--corpus", str(m.corpus), "--experiment", "kinds", "--out", str(tmp / "r")]
    return Setup(args, "--experiment kinds", tmp / "r")


@case("report-not-a-report", "report", "REPORT is no report folder", "")
def _(m: Materials, tmp: Path) -> Setup:
    return Setup(["report", str(tmp / "none")], tmp / "none")


# ------------------------------------------------------------------------------------------ running


def run_cli(args: list[str]) -> tuple[int, str, str]:
    """Run the CLI in-process; (status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(args)
        except SystemExit as exc:
            code = exc.code
    return int(code or 0), out.getvalue(), err.getvalue()


def outside(tree: dict[str, str], out: str | None) -> dict[str, str]:
    """A snapshot without the command's own output (``out``, relative to the snapshot's root)."""
    if out is None:
        return tree
    return {k: v for k, v in tree.items() if k != out and not k.startswith(out + "/")}


def run_case(c: Case, m: Materials, tmp: Path) -> tuple[int, str, str, Setup]:
    """Run case ``c`` in ``tmp``: (status, stdout, stderr, setup), asserting that nothing outside its
    output changed (in its folder or among the shared materials) and that no traceback was printed."""
    setup = c.make(m, tmp)
    roots = [tmp, m.corpus.parent]
    before = [snapshot(r) for r in roots]
    code, out, err = run_cli(setup.args)
    assert "Traceback" not in out + err, err
    rel = str(setup.out.relative_to(tmp)) if setup.out is not None else None
    for root, old in zip(roots, before, strict=True):
        new = snapshot(root)
        changed = set(outside(new, rel).items()) ^ set(outside(old, rel).items())
        assert not changed, sorted(changed)[:5]
    return code, out, err, setup


def check_error(c: Case, m: Materials, tmp: Path) -> str:
    """A status-2 case: one line ``error: WHERE: ...`` on stderr, the last one, holding the message."""
    code, out, err, setup = run_case(c, m, tmp)
    assert code == 2, (code, out, err)
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and err.rstrip().endswith(errors[0]), err
    assert errors[0].startswith(f"error: {setup.where}") and c.message in errors[0], errors[0]
    return errors[0]


def check_problem(c: Case, m: Materials, tmp: Path) -> str:
    """A status-1 case: the work finished and its summary lists the file with the reason; no error line."""
    code, out, err, setup = run_case(c, m, tmp)
    assert code == 1, (code, out, err)
    assert not [line for line in err.splitlines() if line.startswith("error:")], err
    listed = [line.strip() for line in out.splitlines() if str(setup.where) in line and c.message in line]
    assert listed, out
    return listed[0]


def check(c: Case, m: Materials, tmp: Path) -> str:
    """The line the user sees for case ``c``, checked as its status says."""
    return (check_error if c.status == 2 else check_problem)(c, m, tmp)


@pytest.fixture(scope="module")
def materials(tmp_path_factory: pytest.TempPathFactory) -> Materials:
    return make_materials(tmp_path_factory.mktemp("materials"))


ERRORS = [c for c in CASES if c.status == 2]
PROBLEMS = [c for c in CASES if c.status == 1]


@pytest.mark.parametrize("c", ERRORS, ids=[c.id for c in ERRORS])
def test_bad_input_is_one_error_line(c: Case, materials: Materials, tmp_path: Path) -> None:
    check_error(c, materials, tmp_path)


@pytest.mark.parametrize("c", PROBLEMS, ids=[c.id for c in PROBLEMS])
def test_dropped_data_is_listed_with_status_1(c: Case, materials: Materials, tmp_path: Path) -> None:
    check_problem(c, materials, tmp_path)


def test_the_catalogue_lists_every_case_once() -> None:
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))
    rows = [line.split("|")[1].strip(" `") for line in DOCS.read_text().splitlines() if line.startswith("| `")]
    assert rows == ids


def catalogue(m: Materials, scratch: Path) -> str:
    """docs/errors.md: every case, with the message the tool gives (run here)."""
    lines = [
        "# Bad input and the messages it gives",
        "",
        "Every bad input the tool knows, by command: what was wrong, the exit status, and the message a user",
        "sees. A user error is one line on stderr, `error: FILE[:LINE]: what was expected, what was found`,",
        "with status 2, no traceback, and nothing written or deleted; where work finishes but data had to",
        "be dropped (`corpus inspect`, `dataset build`) the status is 1 and the summary lists each dropped",
        "file with the reason. Every row is a test (`tests/test_errors_catalogue.py`), which builds the",
        "broken input and checks the status, the line, and that nothing outside the output changed; this",
        "file is written by `python tests/test_errors_catalogue.py > docs/errors.md` (paths shown as `…`).",
        "",
        f"{len(CASES)} cases.",
        "",
        "| case | command | bad input | status | message |",
        "|---|---|---|---|---|",
    ]
    for k, c in enumerate(CASES):
        tmp = scratch / f"{k:03d}"
        tmp.mkdir()
        shown = check(c, m, tmp).replace(str(tmp), "…").replace(str(m.corpus.parent), "…")
        shown = shown.replace("|", "\\|")
        lines.append(f"| `{c.id}` | `{c.command}` | {c.bad} | {c.status} | `{shown}` |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as root:
        base = Path(root)
        materials_ = make_materials(base / "materials")
        (base / "cases").mkdir()
        sys.stdout.write(catalogue(materials_, base / "cases"))
