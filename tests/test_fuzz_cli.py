"""The CLI fuzzed: stores, corpora and configs corrupted at random, every command run on them.

Whatever the damage (a file truncated, bytes overwritten, a file deleted, a JSON or TOML value
replaced by one of another type), a command answers with a status of 0, 1 or 2, never a traceback;
an error is exactly one ``error:`` line and changes nothing at all (no partial output, nothing
deleted: ``simulate corpus --overwrite`` of a damaged corpus replaces it or leaves it as it was);
work that runs changes nothing outside its own output. Some
damage is harmless (a flipped byte inside the samples of a WAV is still audio), so status 0 is allowed.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from test_errors_catalogue import Materials, make_materials, run_cli, train_args
from tree import snapshot

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**40), 2**40) | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=6,
)


@st.composite
def damage(draw: st.DrawFn, files: list[str]) -> tuple[str, str, object]:
    """(file, how, detail): one corruption of one of ``files`` (relative paths)."""
    target = draw(st.sampled_from(files))
    typed = target.endswith((".json", ".toml"))  # a value of another type can only be put into a text config
    how = draw(st.sampled_from(["truncate", "overwrite", "delete", "garbage", *(["value"] if typed else [])]))
    if how == "truncate":
        return target, how, draw(st.floats(0.0, 0.99))
    if how == "overwrite":
        return target, how, (draw(st.floats(0.0, 1.0)), draw(st.binary(min_size=1, max_size=16)))
    if how == "garbage":
        return target, how, draw(st.binary(max_size=64))
    if how == "value":
        return target, how, (draw(st.integers(0, 10**6)), draw(JSON_VALUES))
    return target, how, None


def apply(root: Path, target: str, how: str, detail: object) -> None:
    """Corrupt ``root / target`` as ``damage`` drew it."""
    path = root / target
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: int(len(data) * float(detail))])  # type: ignore[arg-type]
    elif how == "overwrite":
        where, patch = detail  # type: ignore[misc]
        at = int(where * max(len(data) - 1, 0))
        path.write_bytes(data[:at] + patch + data[at + len(patch) :])
    elif how == "delete":
        path.unlink()
    elif how == "garbage":
        path.write_bytes(detail)  # type: ignore[arg-type]
    else:  # replace one value of a JSON file, or of a TOML key, by a value of any type
        pick, value = detail  # type: ignore[misc]
        if path.suffix == ".json":
            doc = json.loads(data)
            _replace(doc, pick, value)
            path.write_text(json.dumps(doc))
        else:
            lines = path.read_text().splitlines()
            keyed = [i for i, line in enumerate(lines) if " = " in line]
            if keyed:
                i = keyed[pick % len(keyed)]
                lines[i] = lines[i].split(" = ")[0] + " = " + json.dumps(value)
            path.write_text("\n".join(lines) + "\n")


def _replace(doc: object, pick: int, value: object) -> None:
    """Replace the ``pick``-th (mod count) value inside a JSON document, in place."""
    slots: list[tuple[dict | list, object]] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                slots.append((node, k))
                walk(v)
        elif isinstance(node, list):
            for i, v in enumerate(node):
                slots.append((node, i))
                walk(v)

    walk(doc)
    if slots:
        container, key = slots[pick % len(slots)]
        container[key] = value  # type: ignore[index]


def files_of(root: Path, *names: str) -> list[str]:
    return [str(p.relative_to(root)) for name in names for p in sorted(root.glob(name)) if p.is_file()]


def commands(m: Materials, work: Path) -> dict[str, tuple[list[str], Path | None]]:
    """Command name -> (arguments over the copies in ``work``, its output)."""
    ds, corpus, run = work / "dataset", work / "corpus", work / "run"
    return {
        "dataset info": (["dataset", "info", str(ds)], None),
        "dataset plot": (["dataset", "plot", str(ds), "1", "--out", str(work / "out" / "t.png")], work / "out"),
        "dataset export": (
            ["dataset", "export", str(ds), "--to", "d3rlpy", "--out", str(work / "out" / "d.h5")],
            work / "out",
        ),  # fmt: skip
        "corpus inspect": (["corpus", "inspect", str(corpus)], None),
        "dataset build": (
            ["dataset", "build", str(corpus), "--out", str(work / "out" / "ds"), "--workers", "1"],
            work / "out",
        ),  # fmt: skip
        "dataset build again": (["dataset", "build", str(corpus), "--out", str(ds), "--workers", "1"], ds),
        "train": (train_args(ds, work / "out" / "run"), work / "out"),
        "train --resume": (train_args(ds, run, "--resume"), run),
        "corpus plot": (
            ["corpus", "plot", str(corpus), "sim1_000", "--out", str(work / "out" / "p.png")],
            work / "out",
        ),
        "simulate corpus --overwrite": (
            [
                "simulate",
                "corpus",
                str(corpus),
                "--dialogs",
                "2",
                "--sessions",
                "2",
                "--minutes",
                "0.25",
                "--seed",
                "2",
                "--workers",
                "1",
                "--overwrite",
            ],
            corpus,
        ),  # fmt: skip
    }


STORE = ("dataset/*.json", "dataset/*.npy", "dataset/*.npz", "run/checkpoint/*", "run/*.csv", "run/*.json")
CORPUS = ("corpus/corpus.toml", "corpus/*/events.csv", "corpus/*/*.wav")


def fuzz_once(m: Materials, command: str, target: str, how: str, detail: object) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        work = Path(scratch)
        for source in (m.corpus, m.dataset, m.run):
            shutil.copytree(source, work / source.name)
        (work / "out").mkdir()
        apply(work, target, how, detail)
        args, out = commands(m, work)[command]
        before = snapshot(work)
        code, stdout, stderr = run_cli(args)
        assert "Traceback" not in stdout + stderr, stderr
        assert code in (0, 1, 2), (code, stderr)
        errors = [line for line in stderr.splitlines() if line.startswith("error:")]
        assert len(errors) == (1 if code == 2 else 0), stderr
        # a refusal (status 2) changes nothing at all; work that ran may change its own output only
        kept = str(out.relative_to(work)) if out is not None and code != 2 else None
        after = snapshot(work)
        changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
        assert {k for k in changed if kept is None or not (k == kept or k.startswith(kept + "/"))} == set()


@pytest.fixture(scope="module")
def materials(tmp_path_factory: pytest.TempPathFactory) -> Materials:
    return make_materials(tmp_path_factory.mktemp("fuzz"))


FUZZ = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
LONG = settings(FUZZ, max_examples=300)


@FUZZ
@given(data=st.data())
def test_fuzzed_store_commands(materials: Materials, data: st.DataObject) -> None:
    """A damaged dataset or run under the commands that read them."""
    files = files_of(materials.corpus.parent, *STORE)
    command = data.draw(st.sampled_from(["dataset info", "dataset plot", "dataset export", "train --resume"]))
    fuzz_once(materials, command, *data.draw(damage(files)))


@pytest.mark.slow
@LONG
@given(data=st.data())
def test_fuzzed_corpus_and_training_commands(materials: Materials, data: st.DataObject) -> None:
    """A damaged corpus under inspect and build, a damaged dataset under a rebuild and a fresh training run."""
    command = data.draw(
        st.sampled_from(
            [
                "corpus inspect",
                "corpus plot",
                "dataset build",
                "dataset build again",
                "train",
                "simulate corpus --overwrite",
            ]
        )  # fmt: skip
    )
    patterns = STORE if command in ("dataset build again", "train") else CORPUS
    fuzz_once(materials, command, *data.draw(damage(files_of(materials.corpus.parent, *patterns))))
