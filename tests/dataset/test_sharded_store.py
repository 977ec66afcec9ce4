"""Sharded stores and float16 states: the same dataset read the same way, and training that agrees.

A sharded store holds the states in shards of whole trajectories; every reader (samplers,
evaluation, export, info) sees them as one (n, 209) float32 array. Against the single-file store
built from the same corpus: every array equal, the same RUN bytes from training. float16 states
are the float32 ones rounded to half precision, and training on them agrees within a stated
tolerance (docs/scale.md).
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backchannel.dataset import Dataset, DatasetConfig, ShardedRows, StoreConfig, build_dataset, take_rows
from backchannel.errors import CheckpointError, ParameterError
from backchannel.learn import TrainConfig, train
from backchannel.sim import SimConfig, simulate_corpus

from tree import snapshot


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("stores")
    simulate_corpus(root / "c", config=SimConfig(dialogs=6, sessions=3, minutes=0.75), seed=4, workers=2)
    layouts = {
        "single": StoreConfig(),
        "sharded": StoreConfig(shard_rows=5000),
        "float16": StoreConfig(states="float16"),
        "sharded16": StoreConfig(shard_rows=5000, states="float16"),
    }
    out = {}
    for name, store in layouts.items():
        out[name] = root / name
        build_dataset(root / "c", out[name], config=DatasetConfig(store=store), workers=2, warn=lambda m: None)
    return out


def test_shards_hold_whole_trajectories_at_most_shard_rows(stores: dict[str, Path]) -> None:
    ds = Dataset(stores["sharded"])
    shards = ds.manifest.shards
    assert shards is not None and len(shards) > 2 and isinstance(ds.states, ShardedRows)
    starts = {t.offset for t in ds.trajectories}
    for entry in shards:
        assert entry.offset in starts  # a shard begins where a trajectory does
        inside = [t for t in ds.trajectories if entry.offset <= t.offset < entry.offset + entry.rows]
        assert sum(t.length for t in inside) == entry.rows  # and ends where one ends
        assert entry.rows <= 5000 or len(inside) == 1
    assert not (stores["sharded"] / "states.npy").exists()


def test_a_sharded_store_reads_as_the_single_file(stores: dict[str, Path]) -> None:
    one, many = Dataset(stores["single"]), Dataset(stores["sharded"])
    assert np.array_equal(many.states[:], np.asarray(one.states))
    for name in ("actions", "rewards", "events", "speaking"):
        assert np.array_equal(np.asarray(getattr(many, name)), np.asarray(getattr(one, name))), name
    assert many.trajectories == one.trajectories and many.folds == one.folds
    rows = np.random.default_rng(0).integers(0, len(one), 4096)
    out = np.empty((len(rows), one.states.shape[1]), np.float32)
    assert np.array_equal(take_rows(many.states, rows, out), np.asarray(one.states)[rows])
    t = one.trajectories[3]
    assert np.array_equal(many.states[t.rows, 7], np.asarray(one.states)[t.rows, 7])
    for fold in range(len(one.folds)):
        assert all(np.array_equal(a, b) for a, b in zip(one.normalization(fold), many.normalization(fold), strict=True))


def test_float16_states_are_the_float32_ones_rounded(stores: dict[str, Path]) -> None:
    exact = np.asarray(Dataset(stores["single"]).states)
    for name in ("float16", "sharded16"):
        ds = Dataset(stores[name])
        assert ds.states.dtype == np.float32  # as read
        assert np.array_equal(ds.states[:], exact.astype(np.float16).astype(np.float32)), name
    bytes16 = sum(p.stat().st_size for p in stores["float16"].rglob("*.npy"))
    bytes32 = sum(p.stat().st_size for p in stores["single"].rglob("*.npy"))
    assert bytes16 < 0.55 * bytes32


def _train(dataset: Path, out: Path, model: str = "mlp") -> Path:
    config = TrainConfig(model=model, samples=6400, batch=64, sequences=8, seq_len=20, eval_every=3200)  # type: ignore[arg-type]
    train(dataset, out, config, tensorboard=False)
    return out


def _metrics(run: Path) -> list[dict[str, float]]:
    with (run / "metrics.csv").open() as f:
        return [{k: float(v) for k, v in row.items() if k not in ("seconds", "status")} for row in csv.DictReader(f)]


@pytest.mark.parametrize("model", ["mlp", "fc-lstm"])
def test_training_on_shards_gives_the_bytes_of_the_single_file(
    stores: dict[str, Path], tmp_path: Path, model: str
) -> None:
    a, b = _train(stores["single"], tmp_path / "a", model), _train(stores["sharded"], tmp_path / "b", model)
    for name in ("checkpoint/state.safetensors", "model/model.safetensors"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert _metrics(a) == _metrics(b)


def test_training_on_float16_agrees_with_float32_within_tolerance(stores: dict[str, Path], tmp_path: Path) -> None:
    """The tolerance of docs/scale.md: every metric within 2 % (relative) or 1e-3 (absolute)."""
    a, b = _metrics(_train(stores["single"], tmp_path / "a")), _metrics(_train(stores["sharded16"], tmp_path / "b"))
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        for key in ra:
            assert rb[key] == pytest.approx(ra[key], rel=0.02, abs=1e-3), key


def test_the_layout_is_part_of_the_identity_and_the_default_keeps_its_hash() -> None:
    assert "store" not in DatasetConfig().to_dict()
    assert DatasetConfig(store=StoreConfig(states="float16")).hash() != DatasetConfig().hash()
    assert DatasetConfig.from_dict(DatasetConfig(store=StoreConfig(shard_rows=7)).to_dict()).store.shard_rows == 7
    with pytest.raises(ParameterError, match="shard_rows"):
        StoreConfig(shard_rows=0)
    with pytest.raises(ParameterError, match="float16"):
        StoreConfig(states="bfloat16")


def test_a_sharded_build_does_not_depend_on_the_workers(stores: dict[str, Path], tmp_path: Path) -> None:
    corpus = stores["single"].parent / "c"
    build_dataset(
        corpus, tmp_path / "one", config=DatasetConfig(store=StoreConfig(shard_rows=5000)), workers=1, warn=print
    )
    assert snapshot(tmp_path / "one") == snapshot(stores["sharded"])


def test_a_damaged_shard_list_is_a_clear_error(stores: dict[str, Path], tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(stores["sharded"], ds)
    manifest = json.loads((ds / "manifest.json").read_text())
    cases = {
        "a shard missing": (lambda m: m["shards"].pop(), "the shards hold"),
        "a wrong offset": (lambda m: m["shards"][1].update(offset=3), "shard 1: expected path shards/00001 at row"),
        "not a list": (lambda m: m.update(shards="all"), "expected shards, a list"),
    }
    for what, (damage, message) in cases.items():
        broken = json.loads(json.dumps(manifest))
        damage(broken)
        (ds / "manifest.json").write_text(json.dumps(broken))
        with pytest.raises(CheckpointError, match=message):
            Dataset(ds)
        assert what
    (ds / "manifest.json").write_text(json.dumps(manifest))
    (ds / "shards" / "00001" / "states.npy").unlink()
    with pytest.raises(CheckpointError, match=r"shards/00001/states.npy: unreadable"):
        Dataset(ds)


@settings(max_examples=60, deadline=None)
@given(
    cuts=st.lists(st.integers(1, 40), min_size=1, max_size=6),
    picks=st.lists(st.integers(0, 10**6), min_size=1, max_size=50),
    half=st.booleans(),
    start=st.integers(0, 10**6),
    length=st.integers(0, 80),
)
def test_sharded_rows_index_like_one_array(
    cuts: list[int], picks: list[int], half: bool, start: int, length: int
) -> None:
    """Slices, index arrays, rows and (rows, column) of ShardedRows equal those of the concatenated array."""
    rng = np.random.default_rng(len(cuts))
    parts = [rng.normal(size=(n, 5)).astype(np.float16 if half else np.float32) for n in cuts]
    whole = np.concatenate(parts).astype(np.float32)
    rows = ShardedRows(parts)
    n = len(whole)
    idx = np.array([p % n for p in picks])
    lo = start % n
    assert np.array_equal(rows[idx], whole[idx])
    assert np.array_equal(rows[lo : lo + length], whole[lo : lo + length])
    assert np.array_equal(rows[int(idx[0])], whole[idx[0]])
    assert np.array_equal(rows[idx, 2], whole[idx, 2])
    assert np.array_equal(rows[::3], whole[::3])


@pytest.mark.parametrize("shards", [1, 3])
def test_sharded_rows_refuse_what_one_array_would_read_otherwise(shards: int) -> None:
    """A boolean mask, rows out of range (negative rows of an array too), and columns as an array are
    errors, one shard or several, rather than other rows than meant."""
    parts = np.array_split(np.arange(40, dtype=np.float32).reshape(10, 4), shards)
    rows = ShardedRows(parts)
    for key in (np.ones(10, bool), np.array([10]), np.array([-1]), 10, -11, (np.array([1, 2]), np.array([0, 1]))):
        with pytest.raises(IndexError):
            rows[key]
    assert np.array_equal(rows[-1], np.arange(36, 40, dtype=np.float32))
    assert rows[np.array([], np.int64)].shape == (0, 4)
