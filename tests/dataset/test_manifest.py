"""The manifest as a record and the one store writer: old manifests read, arrays written as a build's."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from backchannel import DataError
from backchannel.actions import ActionsConfig
from backchannel.config import FeatureConfig, config_hash
from backchannel.dataset import ArrayTrajectory, Dataset, Manifest, dataset_from_arrays

DATA = Path(__file__).parent / "data"
OLD = sorted(DATA.glob("manifest-88a04cf-*.json"))
"""manifests written by the writers of 88a04cf (before the Manifest record): build, kinds, sharded
float16, a build that dropped trajectories, arrays (made by :func:`old_arrays`)"""


def _json(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def old_arrays() -> list[ArrayTrajectory]:
    """The trajectories behind ``manifest-88a04cf-arrays.json``."""
    rng = np.random.default_rng(0)
    return [
        ArrayTrajectory(
            rng.standard_normal((50, 3)).astype(np.float32),
            (rng.random(50) < 0.3).astype(np.uint8),
            rng.standard_normal(50).astype(np.float32),
            f"s{i % 2}",
        )
        for i in range(3)
    ]


@pytest.mark.parametrize("path", OLD, ids=[p.stem for p in OLD])
def test_an_old_manifest_reads_and_writes_back_key_for_key(path: Path) -> None:
    old = _json(path)
    manifest = Manifest.from_dict(old, where=path)
    assert manifest.to_dict() == {"feature_config_hash": None, **old}  # the arrays writer wrote no feature hash
    assert [dataclasses.asdict(t) for t in manifest.trajectories] == old["trajectories"]
    assert manifest.identity == {k: old[k] for k in ("config_hash", "corpus_fingerprint")}
    with pytest.raises(dataclasses.FrozenInstanceError):
        manifest.config_hash = "another"  # type: ignore[misc]


def test_the_arrays_writer_writes_the_old_manifest_and_opens_an_old_store(tmp_path: Path) -> None:
    old = _json(DATA / "manifest-88a04cf-arrays.json")
    root = dataset_from_arrays(tmp_path / "new", old_arrays())
    assert _json(root / "manifest.json") == {**old, "feature_config_hash": None}
    shutil.copytree(root, tmp_path / "old")
    (tmp_path / "old" / "manifest.json").write_text(json.dumps(old))  # the store as 88a04cf left it
    assert Dataset(tmp_path / "old").manifest == Dataset(root).manifest


def test_an_old_build_opens(tmp_path: Path) -> None:
    """The old build manifest, over arrays of its shape: every field of the record as the JSON says."""
    old = _json(DATA / "manifest-88a04cf-build.json")
    n, dim = old["counts"]["tuples"], old["counts"]["state_dim"]
    rows = [np.zeros((t["length"], dim), np.float32) for t in old["trajectories"]]
    names = [t["dialog"] for t in old["trajectories"]]
    trajectories = [
        ArrayTrajectory(x, np.zeros(len(x), np.uint8), np.zeros(len(x), np.float32), "s", dialog=name)
        for x, name in zip(rows, names, strict=True)
    ]
    root = dataset_from_arrays(tmp_path / "ds", trajectories)
    (root / "manifest.json").write_text(json.dumps(old))
    ds = Dataset(root)
    assert len(ds) == n and ds.manifest.config == old["config"] and ds.manifest.corpus.path == old["corpus"]["path"]
    assert ds.manifest.feature_config_hash == old["feature_config_hash"] == config_hash(FeatureConfig())
    assert ds.reward_config.to_dict() == old["config"]["reward"] and ds.kinds == ActionsConfig()
    assert ds.manifest.counts.sessions == tuple(old["counts"]["sessions"])


def test_the_arrays_normalisation_is_the_statistics_of_the_training_split(tmp_path: Path) -> None:
    trajectories = old_arrays()
    ds = Dataset(dataset_from_arrays(tmp_path / "ds", trajectories))
    for k, fold in enumerate(ds.folds):
        train = np.concatenate([trajectories[i].states for i in fold["train"]]).astype(np.float64)
        mean, std = ds.normalization(k)
        np.testing.assert_allclose(mean, train.mean(axis=0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(std, train.std(axis=0), rtol=1e-9)


def test_the_arrays_writer_takes_k_kinds_speech_and_a_feature_config(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    kinds = ActionsConfig(actions=("laugh", "nod"))
    features = FeatureConfig()
    trajectories = [
        ArrayTrajectory(
            rng.standard_normal((40, features.n_state_features)).astype(np.float32),
            rng.integers(0, 3, 40).astype(np.uint8),
            np.zeros(40, np.float32),
            session=f"s{i}",
            speaking=rng.random(40) < 0.5,
        )
        for i in range(2)
    ]
    ds = Dataset(dataset_from_arrays(tmp_path / "ds", trajectories, kinds=kinds, features=features))
    assert ds.kinds == kinds and ds.action_names == ("none", "laugh", "nod")
    np.testing.assert_array_equal(ds.actions, np.concatenate([t.actions for t in trajectories]))
    np.testing.assert_array_equal(ds.agent_speaking(slice(None)), np.concatenate([t.speaking for t in trajectories]))
    assert ds.manifest.feature_config_hash == config_hash(features)
    assert ds.manifest.config == json.loads(json.dumps({"kinds": kinds.to_dict(), "features": features.to_dict()}))
    assert ds.trajectories[0].step_s == features.step_seconds and ds.manifest.config_hash is None
    with pytest.raises(DataError, match="trajectory 0: actions must be 0 or 1"):
        dataset_from_arrays(tmp_path / "bad", trajectories)  # laughs alone: a nod's code 2 is refused
    beyond = [dataclasses.replace(trajectories[0], actions=np.full(40, 3, np.uint8))]
    with pytest.raises(DataError, match=r"actions must be codes 0 to 2 \(none, laugh, nod\)"):
        dataset_from_arrays(tmp_path / "bad", beyond, kinds=kinds)
    with pytest.raises(DataError, match="the features given make 209"):
        narrow = [dataclasses.replace(t, states=t.states[:, :3]) for t in trajectories]
        dataset_from_arrays(tmp_path / "narrow", narrow, kinds=kinds, features=features)


def test_rows_of_trajectories_in_their_order(tmp_path: Path) -> None:
    ds = Dataset(dataset_from_arrays(tmp_path / "ds", old_arrays()))
    picked = [ds.trajectories[2], ds.trajectories[0]]
    expected = [row for t in picked for row in range(t.offset, t.offset + t.length)]
    assert Dataset.rows(picked).tolist() == expected and Dataset.rows(picked).dtype == np.int64
    assert Dataset.rows([]).shape == (0,)


def test_a_dataset_of_k_kinds_exports_k_plus_one_actions(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import minari

    from backchannel.dataset import export_minari

    kinds = ActionsConfig(actions=("laugh", "nod", "smile"))
    codes = np.array([0, 1, 1, 0, 2, 0, 3, 3], np.uint8)
    states = np.arange(16, dtype=np.float32).reshape(8, 2)
    trajectory = ArrayTrajectory(states, codes, np.zeros(8, np.float32), "s")
    ds = Dataset(dataset_from_arrays(tmp_path / "ds", [trajectory], kinds=kinds))
    export_minari(ds, tmp_path / "minari", dataset_id="backchannel/kinds-v0")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    loaded = minari.load_dataset("backchannel/kinds-v0")
    assert loaded.action_space.n == 4
    np.testing.assert_array_equal(next(loaded.iterate_episodes()).actions, codes[:-1])
