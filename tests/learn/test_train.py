"""The training loop on a small simulated dataset: every model and learner, resume, divergence."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from backchannel import CheckpointError
from backchannel.dataset import Dataset, build_dataset
from backchannel.learn import (
    METRICS,
    LearnerConfig,
    NetworkConfig,
    TrainConfig,
    bellman_residual,
    load_policy,
    make_network,
    train,
)
from backchannel.learn._run import resumable
from backchannel.sim import SimConfig, simulate_corpus

from tree import kill_when, python, snapshot


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("learn")
    simulate_corpus(root / "c", config=SimConfig(dialogs=4, sessions=2, minutes=1.0), seed=1, workers=2)
    build_dataset(root / "c", root / "d", warn=lambda m: None)
    return root / "d"


def small(model: str, learner: str = "double-dqn", **kw) -> TrainConfig:
    base = {
        "samples": 3000,
        "batch": 64,
        "sequences": 4,
        "seq_len": 20,
        "eval_every": 1000,
        "eval_rows": 2000,
        "checkpoint_every": 1000,
        "target_update": 10,
        "lr": 1e-3,
    }
    base.update(kw)
    return TrainConfig(model=model, learner=LearnerConfig(kind=learner), **base)  # type: ignore[arg-type]


def metrics(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(
    "model,learner",
    [
        ("mlp", "dqn"),
        ("mlp", "double-dqn"),
        ("mlp", "cql"),
        ("mlp", "bcq"),
        ("linear", "double-dqn"),
        ("fc-lstm", "double-dqn"),
        ("fc-lstm", "cql"),
        ("lstm2", "bcq"),
        ("supervised", "dqn"),
    ],
)
def test_every_model_and_learner_trains(dataset: Path, tmp_path: Path, model: str, learner: str) -> None:
    result = train(dataset, tmp_path / "run", small(model, learner))
    assert result["status"] == "finished" and result["samples"] >= 3000
    rows = metrics(tmp_path / "run")
    assert list(rows[0]) == METRICS and len(rows) >= 2
    assert all(np.isfinite(float(r["test_bellman_residual"])) for r in rows)
    policy = load_policy(tmp_path / "run")
    ds = Dataset(dataset)
    residual, mean_q = bellman_residual(policy, ds, ds.split(0, "test"))
    assert np.isfinite(residual) and np.isfinite(mean_q)
    x = torch.from_numpy(np.array(ds.states[:50]))
    q = policy(x[None] if policy.recurrent else x)[0]
    assert q.shape[-1] == 2  # raw states in: the normalisation travels inside the model


@pytest.mark.parametrize("kind", ["mlp", "fc-lstm"])
@pytest.mark.parametrize("limit", [10**9, 700])
def test_bellman_residual_is_equation_5_over_the_rows_it_keeps(dataset: Path, kind: str, limit: int) -> None:
    """Against a plain loop: Q of every row of each dialog in one pass, the taken action's Q, r + gamma max Q'
    of the next row; a limit keeps every stride-th row (memoryless) or every stride-th dialog (recurrent)."""
    torch.manual_seed(0)
    net = make_network(NetworkConfig(kind=kind, inputs=209, actions=2)).eval()  # type: ignore[arg-type]
    ds = Dataset(dataset)
    split = ds.split(0, "train")
    total = sum(t.length - 1 for t in split)
    stride = -(-total // limit)
    assert (stride > 1) == (limit < 10**9)
    kept = split[::stride] if kind == "fc-lstm" else split
    row_stride = 1 if kind == "fc-lstm" else stride
    taken, target = [], []
    with torch.no_grad():
        for t in kept:
            x = torch.from_numpy(np.array(ds.states[t.rows], np.float32))
            q = (net(x[None])[0][0] if net.recurrent else net(x)[0]).double().numpy()
            keep = np.arange(0, t.length - 1, row_stride)
            actions = np.asarray(ds.actions[t.rows])[keep].astype(int)
            taken.append(q[keep, actions])
            target.append(np.asarray(ds.rewards[t.rows])[keep] + 0.99 * q[keep + 1].max(axis=1))
    residual, mean_q = bellman_residual(net, ds, split, gamma=0.99, limit=limit)
    expected = np.mean((np.concatenate(taken) - np.concatenate(target)) ** 2)
    assert residual == pytest.approx(expected, rel=1e-5)
    assert mean_q == pytest.approx(np.mean(np.concatenate(taken)), rel=1e-5, abs=1e-7)


def test_q_values_grow_towards_the_return_scale(dataset: Path, tmp_path: Path) -> None:
    """Rewards are positive paces: bootstrapping lifts Q from about 0 towards r / (1 - gamma)."""
    train(dataset, tmp_path / "run", small("mlp", samples=20000, eval_every=4000))
    rows = metrics(tmp_path / "run")
    first, last = float(rows[0]["train_mean_q"]), float(rows[-1]["train_mean_q"])
    reward = float(np.mean(Dataset(dataset).rewards))
    assert 0 < first < last < 1.5 * reward / (1 - 0.99)


def _checkpointed(run: Path) -> int:
    """Samples of the run's last checkpoint on disk (0 while there is none or it is being replaced)."""
    try:
        return int(json.loads((run / "checkpoint" / "state.json").read_text())["samples"])
    except (OSError, ValueError, KeyError):
        return 0


def _run_files(run: Path) -> dict[str, str]:
    """Every file of a RUN byte for byte, but what records the clock: the metrics' ``seconds`` column
    (wall time of each row) and ``tensorboard/`` (its events carry wall times and the host name)."""
    files = {k: v for k, v in snapshot(run).items() if k != "tensorboard" and not k.startswith("tensorboard/")}
    files["metrics.csv"] = json.dumps([{k: v for k, v in r.items() if k != "seconds"} for r in metrics(run)])
    return files


def test_resume_continues_to_the_same_bytes(dataset: Path, tmp_path: Path) -> None:
    """kill -9 after the second checkpoint, mid-run, then ``--resume``: every file as an uninterrupted run's.

    Left in the RUN as kills at other moments would leave them: the temporaries of metrics.csv and of
    a checkpoint folder, and the previous checkpoint moved aside (a kill between the two renames that
    replace it, then one before its clean-up). The resumed run takes the older checkpoint back and
    removes what is left.
    """
    config = small("mlp", samples=12000, eval_every=1000, checkpoint_every=2000)
    train(dataset, tmp_path / "whole", config)
    run = tmp_path / "killed"
    code = (
        "from backchannel.learn import LearnerConfig, TrainConfig, train\n"
        f"config = TrainConfig.from_dict({config.to_dict()!r})\n"
        f"train({str(dataset)!r}, {str(run)!r}, config)\n"
    )
    kill_when(python(code), lambda: _checkpointed(run) >= 4000, timeout=120)
    checkpointed = _checkpointed(run)
    assert 4000 <= checkpointed < 12000 and not (run / "status.json").exists()  # killed mid-run
    aside = run / ".checkpoint.old"
    shutil.rmtree(aside, ignore_errors=True)  # the kill itself may have come before this clean-up: one state
    (run / "checkpoint").rename(aside)  # killed between the two renames
    assert resumable(run, config) is not None and _checkpointed(run) == checkpointed  # the older one, back
    shutil.copytree(run / "checkpoint", aside)  # killed after both renames, before the clean-up
    (run / ".metrics.csv.k1ll3d.tmp").write_text("samples\n")
    (run / ".checkpoint.k1ll3d.tmp").mkdir()
    train(dataset, run, config, resume=True)
    assert _run_files(run) == _run_files(tmp_path / "whole")
    with pytest.raises(CheckpointError, match="exists; pass --resume"):
        train(dataset, run, config)


def test_divergence_is_a_result(dataset: Path, tmp_path: Path) -> None:
    result = train(dataset, tmp_path / "run", small("linear", "dqn", lr=50.0, diverge_at=100.0, samples=50000))
    assert result["status"].startswith("diverged at sample ")
    assert metrics(tmp_path / "run")[-1]["status"] == result["status"]


def test_tensorboard_mirrors_the_metrics(dataset: Path, tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train(dataset, tmp_path / "run", small("mlp"))
    board = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    board.Reload()
    rows = metrics(tmp_path / "run")
    events = board.Scalars("test_bellman_residual")
    assert [e.step for e in events] == [int(r["samples"]) for r in rows]
    assert np.allclose([e.value for e in events], [float(r["test_bellman_residual"]) for r in rows], rtol=1e-5)


def test_device_choice() -> None:
    from backchannel import ParameterError
    from backchannel.learn import resolve_device

    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ParameterError, match="expected auto, cpu or cuda"):
        resolve_device("tpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is present: cuda is a valid device here")
def test_cuda_without_a_gpu_is_refused() -> None:
    from backchannel import ParameterError
    from backchannel.learn import resolve_device

    with pytest.raises(ParameterError, match="no CUDA GPU"):
        resolve_device("cuda")


def test_train_cli(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cli_runner import run

    args = ["train", str(dataset), "--model", "mlp", "--samples", "2000", "--eval-every", "1000"]
    code, _, err = run(capsys, *args, "--batch", "64", "--device", "auto", "--out", str(tmp_path / "run"))
    assert code == 0, err
    assert "finished after" in err and len(metrics(tmp_path / "run")) == 2
    code, _, err = run(capsys, *args, "--device", "tpu", "--out", str(tmp_path / "other"))
    assert code == 2 and "expected auto, cpu or cuda" in err


def test_non_finite_weights_are_refused_on_load(dataset: Path, tmp_path: Path) -> None:
    """A model whose weights hold NaN (a diverged run, a damaged file) is no policy: refused, naming the file."""
    from safetensors.torch import load_file, save_file

    run = tmp_path / "run"
    train(dataset, run, small("mlp", samples=256, eval_every=128, checkpoint_every=128), tensorboard=False)
    weights = run / "model" / "model.safetensors"
    assert all(p.isfinite().all() for p in load_policy(run).parameters())
    tensors = load_file(str(weights))
    name = next(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 1)
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = float("nan")
    save_file(tensors, str(weights))
    with pytest.raises(CheckpointError, match=f"{weights}: expected finite weights, found NaN .* in {name}"):
        load_policy(run)


def test_a_rejected_run_leaves_nothing_that_blocks_the_corrected_rerun(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from cli_runner import run

    args = ["train", str(dataset), "--samples", "256", "--batch", "64", "--eval-every", "128", "--no-tensorboard"]
    out = tmp_path / "run"
    code, _, err = run(capsys, *args, "--model", "fc-lstm", "--seq-len", "5000", "--out", str(out))
    assert code == 2 and "choose a shorter --seq-len" in err and not out.exists()  # refused before any folder
    import backchannel.learn._run as loop

    def broken(*a: object, **k: object) -> None:
        raise RuntimeError("the metric failed mid-run")

    monkeypatch.setattr(loop, "bellman_residual", broken)
    with pytest.raises(RuntimeError, match="mid-run"):
        train(dataset, out, small("mlp", samples=256, eval_every=128, checkpoint_every=256), tensorboard=False)
    assert not out.exists()  # failed before its first checkpoint: its config.json went with it
    monkeypatch.undo()
    code, _, err = run(capsys, *args, "--out", str(out))
    assert code == 0, err


def test_resume_needs_a_checkpoint(dataset: Path, tmp_path: Path) -> None:
    """--resume of nothing is an error (most often a mistyped RUN), not a silent fresh start; a run
    killed before its first checkpoint (its config.json only) starts again from the beginning."""
    config = small("mlp", samples=256, eval_every=128, checkpoint_every=128)
    with pytest.raises(CheckpointError, match="expected a checkpoint to resume, found none"):
        train(dataset, tmp_path / "typo", config, resume=True)
    assert not (tmp_path / "typo").exists()
    killed = tmp_path / "killed"
    killed.mkdir()
    (killed / "config.json").write_text(json.dumps(config.to_dict()))
    assert train(dataset, killed, config, resume=True, tensorboard=False)["status"] == "finished"
    empty = tmp_path / "empty"  # a stack makes all its runs' folders, then writes each config.json
    empty.mkdir()
    assert train(dataset, empty, config, resume=True, tensorboard=False)["status"] == "finished"
    half = tmp_path / "half"  # killed while its config.json was written: only the write's temporary
    half.mkdir()
    (half / ".config.json.86w5zu5u.tmp").write_text(json.dumps(config.to_dict())[:50])
    assert train(dataset, half, config, resume=True, tensorboard=False)["status"] == "finished"
    assert not list(half.glob(".*.tmp"))
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps(small("mlp", lr=0.5).to_dict()))
    with pytest.raises(CheckpointError, match="expected a checkpoint to resume"):
        train(dataset, other, config, resume=True)
