"""``evaluate`` end to end on a small simulated corpus: files, recomputability, ground truth, the CLI."""

from __future__ import annotations

import csv
import dataclasses
import gzip
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from backchannel.dataset import Dataset, build_dataset
from backchannel.evaluate import (
    BehaviorConfig,
    EvaluateConfig,
    FQEConfig,
    OPEConfig,
    Selection,
    evaluate_runs,
    load_results,
    paired_resolved_concordance,
    run_selections,
)
from backchannel.evaluate._ope import OPEData, causal_wis, step_wis
from backchannel.evaluate._truth import simulated_origin
from backchannel.learn import LearnerConfig, TrainConfig, train
from backchannel.sim import SimConfig, simulate_corpus

from cli_runner import run


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    root = tmp_path_factory.mktemp("evaluate")
    simulate_corpus(root / "c", config=SimConfig(dialogs=4, sessions=2, minutes=1.0), seed=3, workers=2)
    build_dataset(root / "c", root / "d", warn=lambda m: None)
    runs = []
    for model in ("mlp", "fc-lstm"):
        config = TrainConfig(
            model=model,  # type: ignore[arg-type]
            learner=LearnerConfig(kind="double-dqn"),
            samples=4000,
            batch=64,
            sequences=4,
            seq_len=20,
            eval_every=2000,
            eval_rows=2000,
            target_update=20,
            lr=1e-3,
        )
        train(root / "d", root / model, config, tensorboard=False)
        runs.append(root / model)
    return root / "d", runs


def small_config() -> EvaluateConfig:
    return EvaluateConfig(
        ope=OPEConfig(n_bootstrap=20),
        behavior=BehaviorConfig(progress=False),
        fqe=FQEConfig(updates=200),
        fractions=(0.02, 0.2),
        truth_fractions=(0.2,),
        truth_per_trajectory=1,
        truth_rollouts=1,
        deployed_dialogs=1,
    )


def test_evaluate_writes_recomputable_results_and_the_truth(trained, tmp_path: Path) -> None:
    dataset, runs = trained
    results = evaluate_runs(runs, dataset, 0, tmp_path / "eval", small_config(), truth=True)
    for name in ("results.json", "results.csv", "steps.csv.gz", "ope.png", "calibration.png"):
        assert (tmp_path / "eval" / name).stat().st_size > 0, name
    assert json.loads((tmp_path / "eval" / "results.json").read_text())["fold"] == 0
    # the file is the records' schema, read back to the same records
    text = json.dumps(results.to_dict(), sort_keys=True, default=float)
    assert json.dumps(load_results(tmp_path / "eval").to_dict(), sort_keys=True, default=float) == text
    assert results.actions == ("none", "laugh") and results.data_action_share["laugh"] == results.data_action_fraction
    policies = results.runs["mlp"].policies
    assert set(policies) == {"greedy", "rate-0.02", "rate-0.2"}
    assert "weighted_dr" in policies["greedy"].estimates  # FQE for the greedy policy
    assert policies["greedy"].truth and policies["rate-0.2"].truth
    assert results.selected is not None and policies[results.selected.policy].truth  # the pick, replayed if need be
    assert (policies["rate-0.02"].truth is None) == (results.selected.policy != "rate-0.02")
    assert results.behavior.truth is not None and np.isfinite(results.behavior.truth.value)
    assert results.truth_table is not None and set(results.truth_table) >= {"step_wis", "trajectory_wis"}
    # deployed over 1 new dialog per test session and role: the greedy policies and each run's own pick
    deployed, acting = policies["greedy"].deployed, policies["greedy"].deployed_acting
    picked = {run: pick.policy for run, pick in run_selections(results).items()}
    for run_name in ("mlp", "fc-lstm"):
        for name, p in results.runs[run_name].policies.items():
            assert (p.deployed is not None) == (name in ("greedy", picked.get(run_name))), (run_name, name)
    assert acting is not None and acting.count == 2 and acting.unit == "dialogs"  # and acting on its choice alone
    assert deployed.count == 2 and results.behavior.deployed and np.isfinite(results.behavior.deployed.value)
    # each deployed gain is paired with the behaviour over the same dialogs: the difference of the two means
    assert acting.gain == pytest.approx(acting.value - results.behavior.deployed.value, abs=1e-9)
    pick = results.runs[results.selected.run].policies[results.selected.policy].deployed_acting
    assert pick is not None and results.selected.deployed_gain == pick.gain and results.selected.deployed_dialogs == 2
    assert pick.gain == pytest.approx(pick.value - results.behavior.deployed.value, abs=1e-9)
    assert results.selected.onsets_per_minute is not None and results.selected.onsets_per_minute >= 0
    gains = _window_gains(tmp_path / "eval")
    _check_the_regrets_interval(results.selected, gains)
    # the truth table's paired columns: the supported policies' estimates against their per-window gains
    supported = [
        (p.estimates["causal_wis"].value, gains[f"{r.name}:{p.name}"])
        for r, p in results.policies()
        if f"{r.name}:{p.name}" in gains and p.estimates["causal_wis"].supported
    ]
    expected = paired_resolved_concordance(np.array([v for v, _ in supported]), np.stack([g for _, g in supported]))
    paired = results.truth_table["causal_wis"]
    assert (paired["resolved_pairs_paired"], paired["resolved_concordance_paired"]) == pytest.approx(
        expected, nan_ok=True
    )
    assert results.headline_estimator == "per_decision_is"
    references = results.runs["reference"].policies
    assert set(references) == {"never", "random-bouts", "oracle", "ceiling-now", "ceiling-memory"}
    assert references["oracle"].truth is not None
    for ceiling in ("ceiling-now", "ceiling-memory"):  # the ceilings: estimated, replayed and deployed
        assert references[ceiling].truth is not None and references[ceiling].deployed is not None
        assert np.isfinite(references[ceiling].estimates["causal_wis"].value)
    saved = np.load(tmp_path / "eval" / "truth_windows.npz")
    assert saved["values"].shape[0] == len(saved["names"]) and saved["values"].shape[2] == 1  # per window, rollout
    assert results.truth_quality is not None and results.truth_quality["windows"] == saved["values"].shape[1]
    assert {"spearman_supported", "relative_bias"} <= set(results.truth_table["causal_wis"])

    # every estimate is recomputable from the per-step table alone
    with gzip.open(tmp_path / "eval" / "steps.csv.gz", "rt") as f:
        rows = list(csv.DictReader(f))
    trajectories = [int(r["trajectory"]) for r in rows]
    lengths = np.diff(np.flatnonzero(np.diff(trajectories, prepend=-1, append=-2) != 0))
    column = np.array([float(r["fc-lstm:rate-0.2"]) for r in rows])
    data = OPEData.binary(
        rewards=np.array([float(r["reward"]) for r in rows]),
        actions=np.array([int(r["action"]) for r in rows]),
        p_target=column,
        p_behavior=np.array([float(r["behavior_laugh"]) for r in rows]),
        lengths=lengths,
    )
    again = step_wis(data, OPEConfig(n_bootstrap=0)).value
    reported = results.runs["fc-lstm"].policies["rate-0.2"].estimates["step_wis"].value
    assert again == pytest.approx(reported, rel=1e-5)
    events = np.array([float(r["events"]) for r in rows])
    causal = causal_wis(dataclasses.replace(data, events=events), OPEConfig(n_bootstrap=0)).value
    reported = results.runs["fc-lstm"].policies["rate-0.2"].estimates["causal_wis"].value
    assert causal == pytest.approx(reported, rel=1e-5)


def _window_gains(folder: Path) -> dict[str, np.ndarray]:
    """Each replayed policy's gain over the behaviour per window, as the truth's files hold them."""
    gains = {}
    for name in ("truth_windows.npz", "truth_pick.npz"):
        if (folder / name).exists():
            with np.load(folder / name) as z:
                v = z["values"].mean(axis=-1)
                gains |= {str(n): x - v[0] for n, x in zip(z["names"], v, strict=True)}
    return gains


def _check_the_regrets_interval(s: Selection, gains: dict[str, np.ndarray]) -> None:
    """The regret's interval: the best's and the pick's paired shortfall per window."""
    if s.regret is None or s.best is None or s.best_gain is None:
        assert s.regret_low is None and s.regret_high is None
        return
    shortfall = gains[s.best.replace("/", ":")] - gains[f"{s.run}:{s.policy}"]
    half = 1.959964 * shortfall.std(ddof=1) / np.sqrt(len(shortfall))
    assert s.regret_low == pytest.approx((shortfall.mean() - half) / s.best_gain, abs=1e-5)
    assert s.regret_high == pytest.approx((shortfall.mean() + half) / s.best_gain, abs=1e-5)


def test_the_recommended_policy_is_deployed_over_its_own_dialogs_as_the_others_are(trained, tmp_path: Path) -> None:
    dataset, runs = trained
    lean = dataclasses.replace(
        small_config(), estimators=("causal_wis", "per_decision_is"), truth_fractions=(), references=False
    )
    # the pick deployed over 2 dialogs per session and role by selected_dialogs, the others over 1 ...
    more = evaluate_runs(runs, dataset, 0, tmp_path / "a", dataclasses.replace(lean, selected_dialogs=2), truth=True)
    # ... is what deploying every policy over 2 gives it (the same dialogs, the same behaviour beside it)
    every = evaluate_runs(runs, dataset, 0, tmp_path / "b", dataclasses.replace(lean, deployed_dialogs=2), truth=True)
    assert more.selected is not None and (more.selected.run, more.selected.policy) == (
        every.selected.run,
        every.selected.policy,
    )
    pick = more.runs[more.selected.run].policies[more.selected.policy].deployed_acting
    assert pick == every.runs[every.selected.run].policies[every.selected.policy].deployed_acting
    assert pick is not None and pick.count == 4 and more.selected.deployed_dialogs == 4
    assert more.behavior.deployed is not None and more.behavior.deployed.count == 2  # the others: as configured


def test_the_truth_is_reused_when_only_the_estimation_changes(
    trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import backchannel.evaluate._truth as truth_module

    dataset, runs = trained
    # in this process (truth_workers=1), where the replay below is replaced
    # (every policy replayed in the first place: whatever the selection picks, nothing is left to replay)
    config = dataclasses.replace(
        small_config(), deployed_dialogs=0, estimators=("causal_wis",), headline="causal_wis", truth_workers=1
    )
    config = dataclasses.replace(config, truth_fractions=config.fractions)
    first = evaluate_runs(runs, dataset, 0, tmp_path / "eval", config, truth=True)

    def replay(*args: object, **kwargs: object) -> None:
        raise AssertionError("the world was replayed")

    monkeypatch.setattr(truth_module, "true_window_values", replay)
    # another behaviour policy: the same policies, windows and world, so the saved truth is reused
    logged: list[str] = []
    oracle = dataclasses.replace(config, behavior_source="oracle")
    again = evaluate_runs(runs, dataset, 0, tmp_path / "eval", oracle, truth=True, log=logged.append)
    assert any("cached in truth_windows.npz" in line for line in logged)
    truth = again.runs["mlp"].policies["greedy"].truth
    assert truth is not None and truth == first.runs["mlp"].policies["greedy"].truth
    # more rollouts (or other weights, windows, world) change the truth: it is replayed
    with pytest.raises(AssertionError, match="the world was replayed"):
        evaluate_runs(runs, dataset, 0, tmp_path / "eval", dataclasses.replace(config, truth_rollouts=2), truth=True)


def test_a_truth_replayed_beside_the_estimators_gives_what_it_gives_inline(trained, tmp_path: Path) -> None:
    dataset, runs = trained
    inline = evaluate_runs(
        runs, dataset, 0, tmp_path / "a", dataclasses.replace(small_config(), truth_workers=1), truth=True
    )
    beside = evaluate_runs(
        runs, dataset, 0, tmp_path / "b", dataclasses.replace(small_config(), truth_workers=2), truth=True
    )
    # the window truth, the deployed truths and every estimate (as text: NaN, where a value is undefined, is
    # unequal to itself)
    assert json.dumps(beside.to_dict(), sort_keys=True, default=float).replace("/b/", "/a/") == json.dumps(
        inline.to_dict(), sort_keys=True, default=float
    )
    assert beside.runs["mlp"].policies["greedy"].deployed is not None
    assert np.array_equal(
        np.load(tmp_path / "a" / "truth_windows.npz")["values"], np.load(tmp_path / "b" / "truth_windows.npz")["values"]
    )
    assert (tmp_path / "a" / "steps.csv.gz").read_bytes() == (tmp_path / "b" / "steps.csv.gz").read_bytes()


def _small_truth(dataset: Path, window: Any, deployed: list, **mode: bool) -> Any:
    """A TruthJob over fold 0's test split: one window a trajectory, one rollout, one dialog per session."""
    from backchannel.evaluate._truth import TruthJob, truth_points

    ds = Dataset(dataset)
    test, origin = ds.split(0, "test"), simulated_origin(ds)
    points = truth_points(test, origin, per_trajectory=1, horizon=40, seed=0)
    return TruthJob(
        window,
        deployed,
        test,
        points,
        origin,
        rollouts=1,
        dialogs=1,
        horizon=40,
        gamma=0.99,
        reward=ds.reward_config,
        **mode,
    )


def test_a_truth_that_fails_beside_fails_the_evaluation_as_it_would_inline(trained) -> None:
    dataset, _ = trained
    errors = []
    for background in (False, True):
        job = _small_truth(dataset, ["not a policy"], [], background=background)
        with pytest.raises(Exception) as caught:
            job.result()
        errors.append((type(caught.value), str(caught.value)))
        assert job._pool is None  # the process beside is gone
    assert errors[0] == errors[1]
    # nothing to replay (the window truth cached, no deployed truth): no process is started for it
    idle = _small_truth(dataset, None, [], background=True)
    assert idle._pool is None and idle.result() == (None, [])


def test_a_truth_split_over_two_processes_is_the_truth_computed_in_one(trained) -> None:
    """``beside``: the last deployed list in a process beside, the rest here; the same values as all inline."""
    from backchannel.sim import Never, RandomBouts

    dataset, _ = trained
    world = simulated_origin(Dataset(dataset)).config

    def policies(fraction: float) -> list:
        return [None, Never(), RandomBouts(world, fraction=fraction)]

    def job(beside: bool) -> Any:
        return _small_truth(dataset, policies(0.1), [policies(0.1), policies(0.3)], beside=beside)

    split = job(beside=True)
    assert split._pool is not None  # the process beside is started at once
    (v, d), (w, e) = split.result(), job(beside=False).result()
    assert split._pool is None and v is not None and w is not None
    assert np.array_equal(v, w) and len(d) == len(e) == 2
    assert all(np.array_equal(a, b) for a, b in zip(d, e, strict=True))
    assert not np.array_equal(d[0][2], d[1][2])  # the two lists differ, so their order is checked


def test_the_truth_needs_the_simulated_corpus(trained, tmp_path: Path) -> None:
    from backchannel import DataError
    from backchannel.dataset import Dataset

    dataset, _ = trained
    ds = Dataset(dataset)
    assert simulated_origin(ds).config.dialogs == 4
    ds.manifest = dataclasses.replace(
        ds.manifest, corpus=dataclasses.replace(ds.manifest.corpus, path=str(tmp_path / "gone"))
    )
    with pytest.raises(DataError, match="corpus.toml: not found"):
        simulated_origin(ds)


def test_evaluate_cli(trained, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dataset, runs = trained
    code, out, err = run(
        capsys,
        "evaluate",
        *map(str, runs),
        "--dataset",
        str(dataset),
        "--fold",
        "1",
        "--out",
        str(tmp_path / "e"),
        "--fractions",
        "0.05,0.3",
        "--bootstrap",
        "10",
        "--fqe-updates",
        "0",
        "--allow-other-fold",  # the runs were trained on fold 0
    )
    assert code == 0, err
    assert "| batch data | recorded |" in out and "| mlp | greedy |" in out
    code, _, err = run(
        capsys, "evaluate", str(runs[0]), "--dataset", str(dataset), "--out", str(tmp_path / "x"), "--fractions", "a,b"
    )
    assert code == 2 and "expected float values" in err
    code, _, err = run(
        capsys, "evaluate", str(runs[0]), "--dataset", str(dataset), "--fold", "1", "--out", str(tmp_path / "y")
    )
    assert code == 2 and "trained on fold 0, evaluated on fold 1" in err and "--allow-other-fold" in err


def test_results_json_is_written_last(trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """results.json says an evaluation is finished (``reproduce`` skips one that has it), so it comes
    after every other file: an evaluation that fails (or is killed) before its end has none."""
    import backchannel.evaluate._figures as figures

    def fail(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(figures, "plot_ope_sweep", fail)
    dataset, runs = trained
    no_dr = tuple(e for e in EvaluateConfig().estimators if not e.endswith("_dr"))
    config = dataclasses.replace(small_config(), ope=OPEConfig(n_bootstrap=5), estimators=no_dr, headline="causal_wis")
    with pytest.raises(OSError, match="disk full"):
        evaluate_runs(runs, dataset, 0, tmp_path / "eval", config)
    assert (tmp_path / "eval" / "steps.csv.gz").is_file() and (tmp_path / "eval" / "results.csv").is_file()
    assert not (tmp_path / "eval" / "results.json").exists()
    assert not [p.name for p in (tmp_path / "eval").iterdir() if p.name.startswith(".")]  # no temporary left


def test_a_negative_number_of_deployed_dialogs_is_refused() -> None:
    from backchannel import ParameterError

    with pytest.raises(ParameterError, match="deployed_dialogs=-1 must be >= 0"):
        EvaluateConfig(deployed_dialogs=-1)


def test_a_truth_table_without_bootstrap_intervals_has_no_standard_errors() -> None:
    """``evaluate --truth --bootstrap 0``: estimates carry no interval (None), and their implied
    standard error is nan, not a crash; with an interval it is the interval's half-width over z."""
    from backchannel.evaluate._evaluate import _bootstrap_se
    from backchannel.evaluate._results import estimate_from_dict

    common = {"estimator": "causal_wis", "confidence": 0.95, "n_bootstrap": 0, "ess_last": 9.0, "ess_min": 9.0}
    common |= {"n_windows": 9, "n_trajectories": 3, "horizon": 200, "gamma": 0.99, "partial_windows": "drop"}
    assert np.isnan(_bootstrap_se(estimate_from_dict({**common, "value": 1.0, "ci_low": None, "ci_high": None})))
    interval = {"ci_low": 0.0, "ci_high": 2 * 1.959963984540054}
    assert _bootstrap_se(estimate_from_dict({**common, "value": 1.0, **interval})) == pytest.approx(1.0)
