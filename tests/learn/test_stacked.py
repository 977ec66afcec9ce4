"""Many runs trained as one stacked model: equal to the same runs trained alone, the CLI's product of
runs, the single-run CLI unchanged, and a killed stack resumed to the same bytes."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from backchannel.dataset import build_dataset
from backchannel.learn import LearnerConfig, TrainConfig, run_name, stack_groups, train, train_many
from backchannel.sim import SimConfig, simulate_corpus

from tree import kill_when, python, snapshot


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("stacked")
    simulate_corpus(root / "c", config=SimConfig(dialogs=4, sessions=2, minutes=1.0), seed=1, workers=2)
    build_dataset(root / "c", root / "d", warn=lambda m: None)
    return root / "d"


def small(model: str, learner: str = "dqn", **kw) -> TrainConfig:
    # per-run sizes that are multiples of 32 floats (64 tuples; 8 windows x 100 units): no vector tail
    base = {
        "samples": 2000,
        "batch": 64,
        "sequences": 8,
        "seq_len": 20,
        "eval_every": 640,
        "eval_rows": 2000,
        "checkpoint_every": 640,
        "target_update": 5,
        "lr": 1e-3,
    }
    base.update(kw)
    return TrainConfig(model=model, learner=LearnerConfig(kind=learner), **base)  # type: ignore[arg-type]


def metrics(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(f)]


def run_files(run: Path) -> dict[str, str]:
    """A RUN byte for byte, less what records the clock (tensorboard, the seconds column)."""
    files = {k: v for k, v in snapshot(run).items() if k != "tensorboard" and not k.startswith("tensorboard/")}
    files["metrics.csv"] = json.dumps(metrics(run))
    return files


def assert_same_run(alone: Path, stacked: Path) -> None:
    """The same files, configs and status; weights and optimizer state to float rounding; the same metrics."""
    assert sorted(snapshot(alone)) == sorted(snapshot(stacked))
    for name in ("config.json", "status.json"):
        assert (alone / name).read_text() == (stacked / name).read_text()
    a, s = (load_file(str(run / "checkpoint" / "state.safetensors")) for run in (alone, stacked))
    assert a.keys() == s.keys()
    for key in a:
        if key.startswith(("online.", "target.")):
            torch.testing.assert_close(s[key], a[key], rtol=1e-4, atol=1e-5, msg=key)
        elif key.endswith(".step") or key == "torch_rng":
            assert torch.equal(s[key], a[key]), key
    ma, ms = metrics(alone), metrics(stacked)
    assert [r["samples"] for r in ma] == [r["samples"] for r in ms] and len(ma) >= 3
    for ra, rs in zip(ma, ms, strict=True):
        for key in ra:
            if key in ("samples", "updates", "status"):
                assert ra[key] == rs[key]
            else:
                assert float(rs[key]) == pytest.approx(float(ra[key]), rel=1e-3, abs=1e-6), key
    model_a, model_s = (json.loads((run / "model" / "model.json").read_text()) for run in (alone, stacked))
    assert model_a == model_s


PRODUCTS = {
    "mlp": [small("mlp", learner, fold=k, seed=s) for learner in ("dqn", "cql") for k in (0, 1) for s in (0, 1)],
    "fc-lstm": [small("fc-lstm", learner, fold=k) for learner in ("double-dqn", "cql") for k in (0, 1)],
    "linear+supervised": [small("linear", "dqn", fold=k) for k in (0, 1)]
    + [small("supervised", fold=k, laugh_weight=w) for k, w in ((0, 1.0), (1, 20.0))],
}


@pytest.mark.parametrize("name", list(PRODUCTS))
def test_stacked_runs_equal_the_runs_trained_alone(dataset: Path, tmp_path: Path, name: str) -> None:
    """Each run of a stack ends where the same run trained alone (:func:`train`) ends, file by file."""
    configs = PRODUCTS[name]
    said: list[str] = []
    stacked = train_many(
        dataset, [(tmp_path / "s" / str(i), c) for i, c in enumerate(configs)], tensorboard=False, log=said.append
    )
    assert any("stacked" in line and f"{len(configs) // (2 if '+' in name else 1)} runs" in line for line in said)
    for i, config in enumerate(configs):
        alone = train(dataset, tmp_path / "a" / str(i), config, tensorboard=False)
        assert alone == stacked[i]
        assert_same_run(tmp_path / "a" / str(i), tmp_path / "s" / str(i))


def test_a_run_does_not_depend_on_its_stack(dataset: Path, tmp_path: Path) -> None:
    """The same run stacked with others or on its own: the same bytes (what a resumed product relies on)."""
    configs = PRODUCTS["mlp"][:3]
    train_many(dataset, [(tmp_path / "three" / str(i), c) for i, c in enumerate(configs)], tensorboard=False)
    train_many(dataset, [(tmp_path / "one", configs[1])], tensorboard=False)
    assert run_files(tmp_path / "one") == run_files(tmp_path / "three" / "1")


def test_stack_groups() -> None:
    configs = [
        small("mlp", "dqn"),
        small("fc-lstm", "dqn"),
        small("mlp", "cql", fold=1, seed=3, target_update=7),
        small("mlp", "bcq"),  # a second network: alone
        small("lstm2", "dqn"),  # not stacked: alone
        small("mlp", "dqn", lr=1e-4),  # another learning rate
        small("supervised"),
        small("fc-lstm", "cql", seq_len=30),  # another window
        small("fc-lstm", "double-dqn", fold=1),
    ]
    assert stack_groups(configs) == [[0, 2], [1, 8], [3], [4], [5], [6], [7]]


def test_cli_trains_the_product(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--model A,B --learner C,D --fold ... --seed ...: one RUN per combination, named, each as its config alone."""
    from cli_runner import run

    out = tmp_path / "runs"
    args = ["train", str(dataset), "--model", "mlp,linear", "--learner", "dqn,cql", "--fold", "0,1", "--seed", "0"]
    options = ["--samples", "640", "--batch", "64", "--eval-every", "320", "--no-tensorboard"]
    code, _, err = run(capsys, *args, *options, "--out", str(out))
    assert code == 0, err
    names = sorted(run_name(m, lk, k, 0) for m in ("mlp", "linear") for lk in ("dqn", "cql") for k in (0, 1))
    assert sorted(p.name for p in out.iterdir()) == names and len(names) == 8 and "mlp-dqn-fold0-seed0" in names
    for name in names:
        folder = out / name
        assert sorted(p.name for p in folder.iterdir()) == [
            "checkpoint",
            "config.json",
            "metrics.csv",
            "model",
            "status.json",
        ]
        config = TrainConfig.from_dict(json.loads((folder / "config.json").read_text()))
        assert run_name(config.model, config.learner.kind, config.fold, config.seed) == name
        assert json.loads((folder / "status.json").read_text())["status"] == "finished"
        assert f"{folder}: finished after" in err
    code, _, err = run(capsys, *args, *options, "--out", str(out))  # a second time: refused, nothing changed
    assert code == 2 and "exists; pass --resume" in err
    code, _, err = run(capsys, *args, *options, "--out", str(out), "--resume")  # resumed: all finished already
    assert code == 0, err
    code, _, err = run(capsys, "train", str(dataset), "--model", "mlp,cnn", *options, "--out", str(tmp_path / "x"))
    assert code == 2 and "'cnn' is not one of" in err and not (tmp_path / "x").exists()
    code, _, err = run(capsys, "train", str(dataset), "--seed", "0,0", *options, "--out", str(tmp_path / "x"))
    assert code == 2 and "repeats a value" in err
    # a product whose FC-LSTM windows cannot fit: refused before its MLP runs train
    bad = ["--model", "mlp,fc-lstm", "--seq-len", "5000", *options, "--out", str(tmp_path / "x")]
    code, _, err = run(capsys, "train", str(dataset), *bad)
    assert code == 2 and "choose a shorter --seq-len" in err and not (tmp_path / "x").exists()


def test_cli_with_single_values_trains_one_run_as_before(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One value per option: --out is the RUN itself, the same bytes as :func:`train` of that config."""
    from cli_runner import run

    options = ["--samples", "640", "--batch", "64", "--eval-every", "320", "--no-tensorboard"]
    code, _, err = run(
        capsys,
        "train",
        str(dataset),
        "--model",
        "mlp",
        "--fold",
        "1",
        "--seed",
        "2",
        *options,
        "--out",
        str(tmp_path / "run"),
    )
    assert code == 0, err
    config = small("mlp", "double-dqn", samples=640, eval_every=320, checkpoint_every=None, fold=1, seed=2)
    config = TrainConfig.from_dict(
        config.to_dict() | {"eval_rows": 200_000, "target_update": 100, "lr": 3e-4, "sequences": 32, "seq_len": 80}
    )
    train(dataset, tmp_path / "direct", config, tensorboard=False)
    assert run_files(tmp_path / "run") == run_files(tmp_path / "direct")
    code, _, err = run(capsys, "train", str(dataset), "--fold", "-1", *options, "--out", str(tmp_path / "bad"))
    assert code == 2 and "--fold -1: TrainConfig.fold=-1 must be >= 0" in err


def _checkpointed(run: Path) -> int:
    try:
        return int(json.loads((run / "checkpoint" / "state.json").read_text())["samples"])
    except (OSError, ValueError, KeyError):
        return 0


def test_a_killed_stack_resumes_to_the_same_bytes(dataset: Path, tmp_path: Path) -> None:
    """kill -9 a stack of three MLP runs and an FC-LSTM pair mid-run, then resume: every RUN as uninterrupted.

    Also left as kills at other moments leave them: a run whose folder was never made and one killed
    before its first checkpoint (its config.json only): they start again while the others resume.
    """
    configs = [small("mlp", "dqn", samples=9600, fold=k) for k in (0, 1)] + [small("mlp", "cql", samples=9600)]
    configs += [small("fc-lstm", "dqn", samples=4800, fold=k) for k in (0, 1)]
    whole = [(tmp_path / "whole" / str(i), c) for i, c in enumerate(configs)]
    train_many(dataset, whole)
    killed = [(tmp_path / "killed" / str(i), c) for i, c in enumerate(configs)]
    code = (
        "from backchannel.learn import TrainConfig, train_many\n"
        f"configs = [TrainConfig.from_dict(d) for d in {[c.to_dict() for c in configs]!r}]\n"
        f"train_many({str(dataset)!r}, list(zip({[str(r) for r, _ in killed]!r}, configs)))\n"
    )
    kill_when(python(code), lambda: _checkpointed(killed[1][0]) >= 2560, timeout=120)
    assert 2560 <= _checkpointed(killed[1][0]) < 9600 and not (killed[1][0] / "status.json").exists()
    assert not killed[3][0].exists()  # the FC-LSTM pair had not started
    shutil.rmtree(killed[2][0])  # as if never made
    killed[2][0].mkdir()
    (killed[2][0] / "config.json").write_text(json.dumps(configs[2].to_dict()))  # killed before its first checkpoint
    with pytest.raises(Exception, match="exists; pass --resume"):
        train_many(dataset, killed)
    results = train_many(dataset, killed, resume=True)
    assert [r["status"] for r in results] == ["finished"] * len(configs)
    for (a, _), (b, _) in zip(whole, killed, strict=True):
        assert run_files(b) == run_files(a), b


def test_divergence_in_a_stack_stops_that_run_only(dataset: Path, tmp_path: Path) -> None:
    """A run that diverges ends as when alone (its status, its last row); the others train on unharmed."""
    configs = [small("linear", "dqn", lr=50.0, diverge_at=100.0, samples=6400), small("linear", "dqn", samples=6400)]
    results = train_many(dataset, [(tmp_path / "s" / str(i), c) for i, c in enumerate(configs)], tensorboard=False)
    assert results[0]["status"].startswith("diverged at sample ") and results[1]["status"] == "finished"
    for i, config in enumerate(configs):
        assert train(dataset, tmp_path / "a" / str(i), config, tensorboard=False) == results[i]
    assert metrics(tmp_path / "s" / "0")[-1] == metrics(tmp_path / "a" / "0")[-1]
    assert_same_run(tmp_path / "a" / "1", tmp_path / "s" / "1")
    assert np.isfinite(float(metrics(tmp_path / "s" / "1")[-1]["test_bellman_residual"]))


def test_the_runs_do_not_depend_on_the_number_of_processes(dataset: Path, tmp_path: Path) -> None:
    """The pieces of a product (a stack of MLPs, an FC-LSTM, a supervised run) on two processes: the
    same RUN folders, byte for byte, as on one."""
    configs = [small("mlp", "dqn", fold=k) for k in (0, 1)] + [small("fc-lstm", "dqn"), small("supervised")]
    one = [(tmp_path / "one" / str(i), c) for i, c in enumerate(configs)]
    two = [(tmp_path / "two" / str(i), c) for i, c in enumerate(configs)]
    logged: list[str] = []
    train_many(dataset, one, workers=1)
    results = train_many(dataset, two, workers=2, log=logged.append)
    assert [r["status"] for r in results] == ["finished"] * len(configs)
    assert any("3 pieces on 2 processes" in line for line in logged)
    for (a, _), (b, _) in zip(one, two, strict=True):
        assert run_files(b) == run_files(a), b


def test_a_piece_run_again_resumes_its_runs_as_they_were_trained(dataset: Path, tmp_path: Path) -> None:
    """A piece that Ray runs again after its node died finds the folders of its first attempt: a run
    trained alone resumes alone, and ends in the bytes of an uninterrupted run (not of a stack of one)."""
    from backchannel.learn._train import _train_unit

    config = small("mlp", "dqn", samples=9600)
    train(dataset, tmp_path / "whole", config, tensorboard=False)
    killed = tmp_path / "killed"
    code = (
        "from backchannel.learn import TrainConfig, train\n"
        f"train({str(dataset)!r}, {str(killed)!r}, TrainConfig.from_dict({config.to_dict()!r}), tensorboard=False)\n"
    )
    kill_when(python(code), lambda: _checkpointed(killed) >= 2560, timeout=120)
    assert not (killed / "status.json").exists()
    options = {"progress": False, "device": "cpu", "tensorboard": False, "threads": 1}
    (result,) = _train_unit(str(dataset), [(str(killed), config, False)], False, options)
    assert result["status"] == "finished"
    assert run_files(killed) == run_files(tmp_path / "whole")
