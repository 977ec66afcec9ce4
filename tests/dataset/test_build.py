"""Building and opening the dataset: numbers from their definitions, folds, resumability, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from backchannel import CheckpointError, DataError, extract_states
from backchannel.corpus import read_corpus
from backchannel.dataset import (
    Dataset,
    DatasetConfig,
    RewardConfig,
    actions_of,
    build_dataset,
    ce_per_step,
    connection_events,
    pace,
)
from backchannel.sim import SimConfig, simulate_corpus

from cli_runner import run
from tree import kill_when, python, snapshot

CONFIG = SimConfig(dialogs=6, sessions=3, minutes=1.0)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dscorpus") / "corpus"
    simulate_corpus(out, config=CONFIG, seed=3, workers=2)
    return out


@pytest.fixture(scope="module")
def built(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "dataset"
    build_dataset(corpus, out, workers=1, warn=lambda m: None)
    return out


def _as_written_by_88a04cf(built: Path, fixture: str) -> None:
    """The manifest at ``built`` is the one the writer of 88a04cf wrote for the same inputs (``data/fixture``),
    but for where the corpus lay and the package versions."""
    new, old = (json.loads(p.read_text()) for p in (built / "manifest.json", Path(__file__).parent / "data" / fixture))
    for m in (new, old):
        del m["corpus"]["path"], m["versions"]
    assert new == old


def _same(a: Path, b: Path) -> None:
    """Every entry, hidden ones and folders too, the same, byte for byte."""
    assert snapshot(a) == snapshot(b)


def test_rows_follow_the_definitions(corpus: Path, built: Path) -> None:
    ds = Dataset(built)
    source = read_corpus(corpus)
    assert len(ds.trajectories) == 2 * len(source)  # both roles of every dialog
    for t in ds.trajectories[:4]:
        d = source.dialog(t.dialog)
        audio = d.speaker(t.environment).audio.read()
        n_steps = len(audio) // 400
        assert t.first_step == 39 and t.length == n_steps - 39
        np.testing.assert_array_equal(ds.states[t.rows], extract_states(audio))
        np.testing.assert_array_equal(
            ds.actions[t.rows], actions_of(d.speaker(t.agent), n_steps=n_steps, step_s=0.025)[39:]
        )
        ce = ce_per_step(connection_events(d, environment=t.environment, agent=t.agent), step_s=0.025, n_steps=n_steps)
        np.testing.assert_array_equal(ds.rewards[t.rows], pace(ce, step_s=0.025)[39:])
        assert t.seconds(0) == pytest.approx(1.0)
    assert ds.timeouts.sum() == len(ds.trajectories) and ds.timeouts[ds.trajectories[0].length - 1]
    _as_written_by_88a04cf(built, "manifest-88a04cf-build.json")


def test_folds_and_normalisation_from_the_training_split_only(built: Path) -> None:
    ds = Dataset(built)
    assert [f["held_out"] for f in ds.folds] == ["S1", "S2", "S3"]
    for k, fold in enumerate(ds.folds):
        test = ds.split(k, "test")
        assert {t.session for t in test} == {fold["held_out"]}
        assert fold["held_out"] not in {t.session for t in ds.split(k, "train")}
        train = np.concatenate([np.asarray(ds.states[t.rows], np.float64) for t in ds.split(k, "train")])
        mean, std = ds.normalization(k)
        np.testing.assert_allclose(mean, train.mean(axis=0), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(std, np.maximum(train.std(axis=0), 1e-6), rtol=1e-6, atol=1e-9)


def test_identical_whatever_the_worker_count(corpus: Path, built: Path, tmp_path: Path) -> None:
    other = tmp_path / "two"
    build_dataset(corpus, other, workers=2, warn=lambda m: None)
    _same(built, other)


@pytest.mark.parametrize("committed", [1, 4, 9])
def test_killed_build_resumes_to_the_same_bytes(corpus: Path, built: Path, tmp_path: Path, committed: int) -> None:
    """kill -9 once ``committed`` of the 12 trajectories are on disk (their shard summaries, written
    after each shard), then resume: the same bytes as an uninterrupted build.

    Also left in the folder, as a kill inside a write would leave them: the temporaries of a joined
    array and of the manifest. The resumed build removes them.
    """
    out = tmp_path / "killed"
    code = f"from backchannel.dataset import build_dataset\nbuild_dataset({str(corpus)!r}, {str(out)!r}, workers=1)\n"
    kill_when(python(code), lambda: len(list((out / ".shards").glob("[0-9]*.json"))) >= committed)
    assert not (out / "manifest.json").exists()
    assert len(list((out / ".shards").glob("[0-9]*.json"))) >= committed
    for leftover in (".states.npy.k1ll3d.tmp", ".manifest.json.k1ll3d.tmp"):
        (out / leftover).write_bytes(b"half")
    build_dataset(corpus, out, workers=2, warn=lambda m: None)
    _same(built, out)


def test_changed_config_or_corpus_is_refused(corpus: Path, built: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="another config .*the config changed.*--force"):
        build_dataset(corpus, built, config=DatasetConfig(reward=RewardConfig(window_s=10)))
    other = tmp_path / "other"
    simulate_corpus(other, config=CONFIG, seed=4, workers=2)
    with pytest.raises(DataError, match="the corpus changed"):
        build_dataset(other, built)
    rebuilt = tmp_path / "copy"
    build_dataset(corpus, rebuilt, warn=lambda m: None)
    build_dataset(other, rebuilt, force=True, warn=lambda m: None)
    assert Dataset(rebuilt).manifest.corpus.path == str(other)


def test_missing_connection_event_kinds_warn_or_fail(corpus: Path, tmp_path: Path) -> None:
    messages: list[str] = []
    config = DatasetConfig(reward=RewardConfig(kinds=("laugh", "nod")))
    build_dataset(corpus, tmp_path / "w", config=config, warn=messages.append)
    lacking = Dataset(tmp_path / "w").manifest.missing_ce_kinds
    assert bool(lacking) == any("lack" in m for m in messages)  # a warning exactly when kinds are missing
    from backchannel.corpus import FolderCorpusWriter
    from backchannel.corpus._folder import DialogRecord, EventRecord

    bare = tmp_path / "bare"
    writer = FolderCorpusWriter(bare, name="bare")
    y = (0.05 * np.random.default_rng(0).standard_normal(16000 * 3)).astype(np.float32)
    writer.write(
        DialogRecord("d1", "s1", ("A", "B"), {"A": y, "B": y}, 16000, [EventRecord("A", "utterance", 0.1, 1.0)])
    )
    by_speaker = DatasetConfig(folds="speaker")  # one session: its folds leave one speaker out
    with pytest.raises(DataError, match="mutual_gaze .*missing in 1 of 1 dialogs"):
        build_dataset(bare, tmp_path / "strict", config=by_speaker, strict=True)
    messages.clear()
    build_dataset(bare, tmp_path / "lenient", config=by_speaker, warn=messages.append)
    assert Dataset(tmp_path / "lenient").manifest.missing_ce_kinds["mutual_gaze"] == 1
    assert any("mutual_gaze (missing in 1 of 1 dialogs)" in m for m in messages)


def test_short_dialogs_are_skipped_and_reported(tmp_path: Path) -> None:
    from backchannel.corpus import FolderCorpusWriter
    from backchannel.corpus._folder import DialogRecord

    src = tmp_path / "c"
    writer = FolderCorpusWriter(src, name="short")
    rng = np.random.default_rng(1)
    long = (0.05 * rng.standard_normal(16000 * 3)).astype(np.float32)
    short = long[:12000]
    writer.write(DialogRecord("ok", "s1", ("A", "B"), {"A": long, "B": long}, 16000))
    writer.write(DialogRecord("tiny", "s2", ("C", "D"), {"C": short, "D": short}, 16000))
    messages: list[str] = []
    build_dataset(src, tmp_path / "d", warn=messages.append)
    ds = Dataset(tmp_path / "d")
    assert {t.dialog for t in ds} == {"ok"}
    assert sum("tiny" in p.where and "shorter than" in p.message for p in ds.manifest.problems) == 2
    assert any("tiny" in m for m in messages)
    _as_written_by_88a04cf(tmp_path / "d", "manifest-88a04cf-short.json")


def test_corrupt_or_foreign_store_is_a_clear_error(built: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(built, bad)
    states = bad / "states.npy"
    states.write_bytes(states.read_bytes()[: states.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="states.npy"):
        Dataset(bad)
    shutil.copytree(built, tmp_path / "old")
    manifest = json.loads((tmp_path / "old" / "manifest.json").read_text())
    manifest["version"] = 99
    (tmp_path / "old" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="version 99"):
        Dataset(tmp_path / "old")
    with pytest.raises(CheckpointError, match="no manifest"):
        Dataset(tmp_path)


def test_full_disk_is_an_error_and_keeps_what_was_committed(corpus: Path, tmp_path: Path, monkeypatch) -> None:
    import errno

    import backchannel.dataset._build as build

    calls = {"n": 0}
    real = build.np.savez

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(build.np, "savez", flaky)
    out = tmp_path / "full"
    with pytest.raises(OSError, match="No space left"):
        build_dataset(corpus, out, workers=1, warn=lambda m: None)
    committed = sorted(p.name for p in (out / ".shards").glob("*.npz"))
    assert committed == ["00000.npz", "00001.npz"] and not list((out / ".shards").glob(".*tmp"))
    monkeypatch.undo()
    build_dataset(corpus, out, workers=1, warn=lambda m: None)
    assert len(Dataset(out).trajectories) == 12


def test_cli_build_info_plot(capsys, corpus: Path, tmp_path: Path) -> None:
    code, out, _ = run(capsys, "dataset", "build", str(corpus), "--out", str(tmp_path / "d"), "--workers", "1")
    assert code == 0 and "tuples in 12 trajectories" in out
    code, out, _ = run(capsys, "dataset", "info", str(tmp_path / "d"), "--json")
    info = json.loads(out)
    assert info["trajectories"] == 12 and len(info["folds"]) == 3 and info["behavior_return"]["mean"] > 0
    code, _, _ = run(capsys, "dataset", "plot", str(tmp_path / "d"), "3", "--out", str(tmp_path / "t.png"))
    assert code == 0 and (tmp_path / "t.png").stat().st_size > 10000
    code, _, err = run(capsys, "dataset", "plot", str(tmp_path / "d"), "99", "--out", str(tmp_path / "t.png"))
    assert code == 2 and "trajectory 99 does not exist" in err
    code, _, err = run(capsys, "dataset", "info", str(tmp_path))
    assert code == 2 and "no manifest" in err


def test_minari_export_loads_with_minari(built: Path, tmp_path: Path, monkeypatch) -> None:
    import minari

    from backchannel.dataset import export_minari

    ds = Dataset(built)
    export_minari(ds, tmp_path / "minari", dataset_id="backchannel/test-v0")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    loaded = minari.load_dataset("backchannel/test-v0")
    assert loaded.total_episodes == len(ds.trajectories)
    assert loaded.total_steps == sum(t.length - 1 for t in ds.trajectories)
    assert loaded.observation_space.shape == (209,) and loaded.action_space.n == 2
    for t, episode in zip(ds.trajectories, loaded.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(episode.observations, ds.states[t.rows])
        np.testing.assert_array_equal(episode.actions, ds.actions[t.rows][:-1])
        np.testing.assert_allclose(episode.rewards, ds.rewards[t.rows][:-1])
        assert episode.truncations[-1] and not episode.terminations.any()


def test_d3rlpy_export_loads_with_d3rlpy(built: Path, tmp_path: Path) -> None:
    """d3rlpy itself (in the peer environment) reads the export: episodes, transitions, every value."""
    from backchannel.dataset import export_d3rlpy

    from peers import run_peer

    ds = Dataset(built)
    path = export_d3rlpy(ds, tmp_path / "d3.h5")
    code = f"""
import json, numpy as np, d3rlpy
with open({str(path)!r}, "rb") as f:
    rb = d3rlpy.dataset.ReplayBuffer.load(f, d3rlpy.dataset.InfiniteBuffer())
eps = rb.episodes
print(json.dumps({{
    "episodes": len(eps), "transitions": rb.transition_count,
    "action_space": str(rb.dataset_info.action_space), "action_size": rb.dataset_info.action_size,
    "terminated": [bool(e.terminated) for e in eps],
    "obs_sums": [float(np.asarray(e.observations, np.float64).sum()) for e in eps],
    "actions": [int(np.asarray(e.actions).sum()) for e in eps],
    "rewards": [float(np.asarray(e.rewards, np.float64).sum()) for e in eps],
}}))
"""
    got = run_peer(code)
    assert got["episodes"] == len(ds.trajectories)
    assert got["transitions"] == sum(t.length - 1 for t in ds.trajectories)  # timeouts at the dialog ends
    assert got["action_space"] == "ActionSpace.DISCRETE" and got["action_size"] == 2
    assert not any(got["terminated"])
    for t, obs, acts, rews in zip(ds.trajectories, got["obs_sums"], got["actions"], got["rewards"], strict=True):
        assert obs == pytest.approx(float(np.asarray(ds.states[t.rows], np.float64).sum()), rel=1e-9)
        assert acts == int(np.asarray(ds.actions[t.rows]).sum())
        assert rews == pytest.approx(float(np.asarray(ds.rewards[t.rows], np.float64).sum()), rel=1e-9)


def test_leave_one_speaker_out_folds(corpus: Path, tmp_path: Path) -> None:
    build_dataset(corpus, tmp_path / "spk", config=DatasetConfig(folds="speaker"), warn=lambda m: None)
    ds = Dataset(tmp_path / "spk")
    speakers = sorted({t.environment for t in ds})
    assert [f["held_out"] for f in ds.folds] == speakers and all(f["by"] == "speaker" for f in ds.folds)
    for k, fold in enumerate(ds.folds):
        assert {t.environment for t in ds.split(k, "test")} == {fold["held_out"]}
        assert fold["held_out"] not in {t.environment for t in ds.split(k, "train")}


def _one_line_error(err: str, where: Path) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {where}: "), err
    assert "Traceback" not in err
    return lines[0]


def test_force_refuses_an_unrelated_folder_and_deletes_nothing(capsys, corpus: Path, tmp_path: Path) -> None:
    from tree import snapshot

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work\n")
    (mine / "manifest.json").write_text('{"format": "someone-else"}\n')
    before = snapshot(tmp_path)
    for force in (["--force"], []):
        code, _, err = run(capsys, "dataset", "build", str(corpus), "--out", str(mine), "--workers", "1", *force)
        assert code == 2 and "is not a dataset" in _one_line_error(err, mine)
    assert snapshot(tmp_path) == before


def test_force_refuses_the_corpus_itself(capsys, corpus: Path) -> None:
    from tree import snapshot

    before = snapshot(corpus)
    code, _, err = run(capsys, "dataset", "build", str(corpus), "--out", str(corpus), "--force")
    assert code == 2 and "corpus.toml" in _one_line_error(err, corpus)
    assert snapshot(corpus) == before


def test_force_refuses_a_file(capsys, corpus: Path, tmp_path: Path) -> None:
    target = tmp_path / "notes.txt"
    target.write_text("keep me\n")
    code, _, err = run(capsys, "dataset", "build", str(corpus), "--out", str(target), "--force")
    assert code == 2 and "must be a folder" in _one_line_error(err, target)
    assert target.read_text() == "keep me\n"


def test_force_replaces_a_dataset_and_keeps_what_others_put_in_it(corpus: Path, built: Path, tmp_path: Path) -> None:
    import shutil

    out = tmp_path / "ds"
    shutil.copytree(built, out)
    (out / "README.txt").write_text("my notes on this dataset\n")
    build_dataset(corpus, out, config=DatasetConfig(reward=RewardConfig(window_s=10)), force=True, warn=lambda m: None)
    assert Dataset(out).manifest.config["reward"]["window_s"] == 10
    assert (out / "README.txt").read_text() == "my notes on this dataset\n"


def test_an_array_built_dataset_exports_and_summarises(capsys, tmp_path: Path, monkeypatch) -> None:
    """dataset_from_arrays writes no config or corpus: info and the Minari export say so, not KeyError."""
    import minari

    from backchannel.dataset import ArrayTrajectory, dataset_from_arrays

    rng = np.random.default_rng(0)
    trajectories = [
        ArrayTrajectory(
            rng.standard_normal((30, 3)).astype(np.float32), np.zeros(30, np.uint8), np.ones(30, np.float32), f"s{i}"
        )
        for i in range(2)
    ]
    root = dataset_from_arrays(tmp_path / "arrays", trajectories)
    code, out, err = run(capsys, "dataset", "info", str(root), "--json")
    assert code == 0 and json.loads(out)["config_hash"] is None, err
    code, _, err = run(capsys, "dataset", "export", str(root), "--to", "minari", "--out", str(tmp_path / "m"))
    assert code == 0, err
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "m"))
    loaded = minari.load_dataset("backchannel/laughs-v0")
    assert loaded.total_episodes == 2 and "built from arrays" in loaded.storage.metadata["description"]


def test_a_build_killed_before_its_build_marker_resumes(corpus: Path, built: Path, tmp_path: Path) -> None:
    """Killed between making its shard folder and writing build.json: only its own entries are there."""
    out = tmp_path / "d"
    (out / ".shards").mkdir(parents=True)
    (out / ".shards" / ".build.json.abc123.tmp").write_text("{")  # the marker's temporary, half written
    build_dataset(corpus, out, workers=1, warn=lambda m: None)
    _same(out, built)
    # the same folder with a shard of someone else's in it is not ours to resume or replace
    foreign = tmp_path / "f"
    (foreign / ".shards").mkdir(parents=True)
    (foreign / ".shards" / "notes.txt").write_text("mine\n")
    with pytest.raises(DataError, match="is not a dataset"):
        build_dataset(corpus, foreign, workers=1, warn=lambda m: None)
