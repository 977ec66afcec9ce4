"""The K-kind evaluation: estimators on the logged action's ratio, thresholds, realised rates, truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig, gate_trace
from backchannel.dataset import Dataset, DatasetConfig, build_dataset
from backchannel.errors import ParameterError
from backchannel.evaluate import load_results
from backchannel.evaluate._kinds import KindEvalConfig, evaluate_kinds, kind_policies
from backchannel.evaluate._ope import ESTIMATORS, OPEData
from backchannel.learn import LearnerConfig, TrainConfig, train
from backchannel.sim import SimConfig, simulate_corpus


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("kinds-eval")
    world = SimConfig(kinds=ACTION_KINDS, dialogs=10, minutes=1.0)
    corpus = simulate_corpus(root / "corpus", config=world, seed=0, workers=1)
    ds = build_dataset(
        corpus, root / "kinds", config=DatasetConfig(kinds=ActionsConfig(actions=ACTION_KINDS)), workers=1
    )
    laugh = build_dataset(corpus, root / "laugh", workers=1)
    config = TrainConfig(model="mlp", learner=LearnerConfig(kind="dqn"), samples=4096, eval_every=4096)
    train(ds, root / "run", config, tensorboard=False)
    return ds, laugh, root / "run"


def test_rate_thresholds_choose_their_share_of_the_allowed_rows() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5000, 4))
    allowed = rng.random((5000, 3)) < 0.7
    allowed[:500] = False
    policies = kind_policies(q, allowed, shares=(0.05, 0.3), per_kind=True, names=("none", "a", "b", "c"))
    assert [p.name for p in policies] == ["greedy", "rate-0.05", "rate-0.3", "only-a", "only-b", "only-c"]
    some = allowed.any(axis=1)
    for policy, share in zip(policies[1:3], (0.05, 0.3), strict=True):
        chosen = policy.choice(q, allowed)
        assert (chosen[~some] == 0).all()
        assert abs((chosen[some] > 0).mean() - share) < 0.002
        assert allowed[np.flatnonzero(chosen > 0), chosen[chosen > 0] - 1].all()  # only allowed kinds
    only_b = policies[4].choice(q, allowed)
    assert set(np.unique(only_b).tolist()) <= {0, 2}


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


def test_the_behaviour_as_target_has_weights_one(trained: tuple[Path, Path, Path]) -> None:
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


def test_evaluate_kinds_with_truth(trained: tuple[Path, Path, Path], tmp_path: Path) -> None:
    ds, laugh, run = trained
    config = KindEvalConfig(shares=(0.05,), truth_per_trajectory=2, truth_rollouts=2)
    results = evaluate_kinds([run], ds, 0, tmp_path, config, truth=True, log=lambda _: None)
    written = json.dumps(json.loads((tmp_path / "results.json").read_text()), sort_keys=True)
    assert json.dumps(load_results(tmp_path).to_dict(), sort_keys=True, default=float) == written  # one schema
    assert results.actions == ("none", *ACTION_KINDS)
    policies = results.runs["run"].policies
    assert set(policies) == {"greedy", "rate-0.05", *(f"only-{k}" for k in ACTION_KINDS)}
    for name, record in policies.items():
        share = record.realised_share
        assert share is not None and sum(share.values()) == pytest.approx(1.0)
        assert record.fraction == pytest.approx(1.0 - share["none"])
        assert record.truth and np.isfinite(record.truth.value) and np.isfinite(record.estimates["causal_wis"].value)
        if name.startswith("only-"):  # a kind alone: the others only by exploration at the data's rate
            kind = name[len("only-") :]
            others = sum(v for k, v in share.items() if k not in ("none", kind))
            assert others < 0.05 + 1e-9
    refs = results.runs["reference"].policies
    assert set(refs) == {"never", "random-bouts"}
    quality, vs = results.truth_quality, results.headline_vs_truth
    assert quality is not None and quality["windows"] > 0 and quality["rollouts"] == 2
    assert vs is not None and -1 <= vs["spearman"] <= 1
    supported = [p for p in policies.values() if p.supported("causal_wis")]
    assert vs["supported_policies"] == len(supported) + sum(r.supported("causal_wis") for r in refs.values())
    with pytest.raises(ParameterError, match="laugh dataset"):
        evaluate_kinds([run], laugh, 0, tmp_path / "laugh", config)


def test_the_evaluate_command_takes_a_dataset_of_kinds(
    trained: tuple[Path, Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli_runner import run

    ds, _, runs = trained
    code, out, err = run(capsys, "evaluate", str(runs), "--dataset", str(ds), "--fold", "0", "--out", str(tmp_path))
    assert code == 0, err
    assert "| run | policy | laugh / nod / head_shake / smile / verbal |" in out
    assert "| run | greedy |" in out and "| reference | never |" in out
    assert (tmp_path / "results.json").is_file()


def test_evaluate_kinds_offers_the_doubly_robust_estimators(trained: tuple[Path, Path, Path], tmp_path: Path) -> None:
    """The greedy policy of every run gets an FQE model over the K + 1 actions and its DR estimates."""
    from backchannel.evaluate import FQEConfig

    ds, _, run = trained
    estimators = ("causal_wis", "causal_wdr", "weighted_dr")
    config = KindEvalConfig(shares=(0.05,), per_kind=False, estimators=estimators, fqe=FQEConfig(updates=50))
    results = evaluate_kinds([run], ds, 0, tmp_path, config, log=lambda _: None)
    policies = results.runs["run"].policies
    assert set(policies["greedy"].estimates) == set(estimators)
    assert all(np.isfinite(policies["greedy"].estimates[e].value) for e in estimators)
    assert set(policies["rate-0.05"].estimates) == {"causal_wis"}  # dr_policies = greedy
    assert set(results.runs["reference"].policies["never"].estimates) == {"causal_wis"}
    with pytest.raises(ParameterError, match="dr_policies"):
        KindEvalConfig(dr_policies="some")


def test_evaluate_runs_on_a_dataset_of_several_kinds_is_the_kind_evaluation(
    trained: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    """One entry point: ``evaluate_runs`` on a K-kind dataset gives the K-kind evaluation's numbers."""
    from backchannel.evaluate import EvaluateConfig, evaluate_runs

    ds, _, run = trained
    kinds = KindEvalConfig()
    config = EvaluateConfig(fractions=kinds.shares, truth_fractions=(), estimators=kinds.estimators)
    one = evaluate_runs([run], ds, 0, tmp_path / "one", config)
    two = evaluate_kinds([run], ds, 0, tmp_path / "two", kinds)
    assert one.to_dict()["runs"] == two.to_dict()["runs"]
