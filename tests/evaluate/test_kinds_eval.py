"""One evaluation for every action set (K = 1 laughs, K = 5 kinds): estimators on the logged action's ratio,
realised rates, references, the truth, the selection's pick refereed; the one-kind case is the laugh rule."""

from __future__ import annotations

import csv
import dataclasses
import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig, gate_trace
from backchannel.dataset import Dataset, DatasetConfig, build_dataset
from backchannel.errors import ParameterError
from backchannel.evaluate import EvaluateConfig, FQEConfig, OPEConfig, evaluate_runs, load_results
from backchannel.evaluate._ope import ESTIMATORS, OPEData
from backchannel.learn import LearnerConfig, TrainConfig, load_policy, q_values, scores, train
from backchannel.sim import SimConfig, simulate_corpus


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path, Path]:
    root = tmp_path_factory.mktemp("kinds-eval")
    world = SimConfig(kinds=ACTION_KINDS, dialogs=10, minutes=1.0)
    corpus = simulate_corpus(root / "corpus", config=world, seed=0, workers=1)
    ds = build_dataset(
        corpus, root / "kinds", config=DatasetConfig(kinds=ActionsConfig(actions=ACTION_KINDS)), workers=1
    )
    laugh = build_dataset(corpus, root / "laugh", workers=1)
    config = TrainConfig(model="mlp", learner=LearnerConfig(kind="dqn"), samples=4096, eval_every=4096)
    train(ds, root / "run", config, tensorboard=False)
    train(laugh, root / "laugh-run", config, tensorboard=False)
    return ds, laugh, root / "run", root / "laugh-run"


def test_never_realises_no_backchannel_and_greedy_only_allowed_kinds() -> None:
    model = ActionModel(ActionsConfig(actions=("laugh", "nod")))
    lengths = np.array([3000, 2000])
    speaking = np.zeros(5000, bool)
    speaking[1000:3000] = True
    never = model.realised_actions(
        lambda rows, ok: np.zeros(len(rows), np.int64), lengths, speaking, deterministic=True
    )
    np.testing.assert_allclose(model.shares_of(never), [1.0, 0.0, 0.0])
    nods = model.realised_actions(lambda rows, ok: np.where(ok[:, 1], 2, 0), lengths, speaking, deterministic=True)
    nodder = model.shares_of(nods)
    assert nodder[2] > 0.05 and nodder[1] == 0


def test_the_behaviour_as_target_has_weights_one(trained: tuple[Path, Path, Path, Path]) -> None:
    """pi = pi_b on every logged action: every causal weight is 1, so the estimate is the data's value."""
    ds = Dataset(trained[0])
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in ds.split(0, "test")])
    lengths = np.array([t.length for t in ds.split(0, "test")])
    codes = np.asarray(ds.actions[rows], np.int64)
    current, elapsed, silent = gate_trace(codes, lengths)
    model = ActionModel(ds.kinds)
    p = model.probabilities(np.full((len(rows), 5), 0.002), current, elapsed, silent, ds.agent_speaking(rows))
    pa = np.clip(p[np.arange(len(rows)), codes], 1e-9, 1 - 1e-9)
    data = OPEData(
        np.asarray(ds.rewards[rows], np.float64),
        pa,
        pa,
        lengths,
        events=ds.connection_events(rows).astype(np.float64),
    )
    from backchannel.evaluate._ope import OPEConfig

    opc = OPEConfig(window=600, window_s=15.0)
    causal = ESTIMATORS["causal_wis"](data, opc).value
    behaviour = ESTIMATORS["behavior_value"](data, opc).value
    assert causal == pytest.approx(behaviour, rel=1e-6)  # the events and the float32 rewards
    flipped = dataclasses.replace(data, target_taken=np.where(codes > 0, pa * 0.5, pa))
    assert ESTIMATORS["causal_wis"](flipped, opc).value != pytest.approx(behaviour, rel=1e-6)


def _quick(**kw: object) -> EvaluateConfig:
    base = EvaluateConfig(
        ope=OPEConfig(n_bootstrap=20),
        fractions=(0.02, 0.05, 0.2),
        truth_fractions=(0.05,),
        truth_per_trajectory=2,
        truth_rollouts=2,
        deployed_dialogs=1,
        fqe=FQEConfig(updates=50),
        truth_workers=1,
        progress=False,
    )
    return dataclasses.replace(base, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("k", [1, 5])
def test_one_evaluation_for_every_action_set(trained: tuple[Path, Path, Path, Path], tmp_path: Path, k: int) -> None:
    """K = 1 (laughs) and K = 5 go through the same stages and get the same records: estimates (the doubly
    robust ones for greedy), the references, the truth on the windows and deployed, the selection's pick
    scored by the truth, results.csv and steps.csv.gz, one schema."""
    kinds_ds, laugh_ds, kinds_run, laugh_run = trained
    ds, run = (laugh_ds, laugh_run) if k == 1 else (kinds_ds, kinds_run)
    results = evaluate_runs([run], ds, 0, tmp_path, _quick(), truth=True)
    written = json.dumps(json.loads((tmp_path / "results.json").read_text()), sort_keys=True)
    assert json.dumps(load_results(tmp_path).to_dict(), sort_keys=True, default=float) == written  # one schema
    assert results.actions == (("none", "laugh") if k == 1 else ("none", *ACTION_KINDS))
    policies = results.runs[run.name].policies
    only = {f"only-{kind}" for kind in ACTION_KINDS} if k > 1 else set()
    assert set(policies) == {"greedy", "rate-0.02", "rate-0.05", "rate-0.2", *only}
    for name, record in policies.items():
        share = record.realised_share
        assert share is not None and sum(share.values()) == pytest.approx(1.0)
        assert record.fraction == pytest.approx(1.0 - share["none"])
        assert np.isfinite(record.estimates["causal_wis"].value)
        replayed = name in ("greedy", "rate-0.05") or name.startswith("only-")
        assert replayed <= (record.truth is not None and np.isfinite(record.truth.value))
        if name.startswith("only-"):  # a kind alone: the others only by exploration at the data's rate
            others = sum(v for kind, v in share.items() if kind not in ("none", name[len("only-") :]))
            assert others < 0.05 + 1e-9
    assert {"causal_wdr", "weighted_dr"} <= set(policies["greedy"].estimates)  # DR for every action set
    assert "causal_wdr" not in policies["rate-0.05"].estimates  # dr_policies = greedy
    assert policies["greedy"].deployed is not None and policies["greedy"].deployed_acting is not None
    refs = results.runs["reference"].policies
    ceilings = {"ceiling-now", "ceiling-memory"}  # of what the state allows (laughs): with the truth
    assert set(refs) == {"never", "random-bouts", *ceilings} | ({"oracle"} if k == 1 else set())
    assert (results.extra_truth is None) if k == 1 else ("oracle" in (results.extra_truth or {}))
    quality, table = results.truth_quality, results.truth_table
    assert quality is not None and quality["windows"] > 0 and quality["rollouts"] == 2
    assert table is not None and table["causal_wis"]["policies"] >= 2
    s = results.selected
    assert s is not None and results.runs[s.run].policies[s.policy].truth is not None  # the pick refereed,
    assert all(p.truth is None for n, p in policies.items() if n in ("rate-0.02", "rate-0.2") and n != s.policy)
    assert s.gain is not None and s.best is not None
    assert (tmp_path / "results.csv").is_file() and (tmp_path / "steps.csv.gz").is_file()
    with pytest.raises(ParameterError, match="two runs are named"):
        evaluate_runs([run, run], ds, 0, tmp_path / "twice", _quick())


def test_the_one_kind_pipeline_is_the_laugh_rule(trained: tuple[Path, Path, Path, Path], tmp_path: Path) -> None:
    """Each laugh policy's pi(laugh) in steps.csv.gz is the laugh reference's from the network's Q: greedy
    where softmax(Q)[laugh] > 0.5, the target mixture at ready steps, the data's lengths inside a laugh."""
    _, laugh_ds, _, laugh_run = trained
    results = evaluate_runs([laugh_run], laugh_ds, 0, tmp_path, _quick(references=False), truth=False)
    ds = Dataset(laugh_ds)
    test = ds.split(0, "test")
    lengths = np.array([t.length for t in test])
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in test])
    actions = np.asarray(ds.actions[rows], np.int64)
    q = q_values(load_policy(laugh_run), ds, test)
    model = ActionModel.from_dict(dict(results.action_model))
    expected = model.target_probabilities((scores(q[:, 1] - q[:, 0]) > 0.5).astype(np.int64), actions, lengths)[:, 1]
    with gzip.open(tmp_path / "steps.csv.gz", "rt") as f:
        steps = list(csv.DictReader(f))
    written = np.array([float(r[f"{laugh_run.name}:greedy"]) for r in steps])
    np.testing.assert_allclose(written, expected, rtol=1e-6)


def test_the_evaluate_command_takes_a_dataset_of_kinds(
    trained: tuple[Path, Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli_runner import run

    ds, _, runs, _ = trained
    args = ["--fqe-updates", "0", "--fractions", "0.05", "--bootstrap", "20"]
    code, out, err = run(
        capsys, "evaluate", str(runs), "--dataset", str(ds), "--fold", "0", "--out", str(tmp_path), *args
    )
    assert code == 0, err
    assert "| run | policy | laugh / nod / head_shake / smile / verbal |" in out
    assert "| run | greedy |" in out and "| reference | never |" in out
    assert (tmp_path / "results.json").is_file()
