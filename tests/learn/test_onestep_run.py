"""`train --model history|leaky --learner onestep` end to end on a dataset with a planted cue: the fit finds the
cue a second back from the reward, and its RUN is evaluated, stepped, exported and served like any other run."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from backchannel import ParameterError
from backchannel.cli import cli
from backchannel.config import FeatureConfig
from backchannel.dataset import ArrayTrajectory, Dataset, dataset_from_arrays
from backchannel.learn import LearnerConfig, TrainConfig, load_policy
from backchannel.learn._networks import HISTORY_LAGS
from backchannel.learn._step import NetworkStep

STEPS, INPUTS, CUE = 6000, 209, 3  # 2.5 min a trajectory; the cue sounds in state column 3


def trajectory(rng: np.random.Generator, session: str) -> ArrayTrajectory:
    """Laughs (40 steps) at random, more often in the second after a 1 s cue; such an onset brings 4 events."""
    states = rng.normal(size=(STEPS, INPUTS)).astype(np.float32)
    cues = np.flatnonzero(rng.random(STEPS - 100) < 1 / 500)
    cued = np.zeros(STEPS, bool)
    for c in cues:
        states[c : c + 40, CUE] += 3.0
        cued[c + 41 : c + 81] = True  # 41 steps back lies inside the cue
    actions = np.zeros(STEPS, np.int64)
    events = np.zeros((STEPS, 6, 2), np.int64)
    events[rng.random(STEPS) < 1 / 80, 0, 0] = 1  # mutual gaze, counted by the default reward
    t = 0
    while t < STEPS - 40:
        if rng.random() < (0.05 if cued[t] else 0.004):
            actions[t : t + 40] = 1
            if cued[t]:
                events[t + 5 : t + 9, 0, 0] = 1
            t += 80
        else:
            t += 1
    return ArrayTrajectory(states, actions, np.zeros(STEPS, np.float32), session, events=events)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)
    trajectories = [trajectory(rng, f"S{s}") for s in (1, 2) for _ in range(4)]
    # the toolkit's feature config, recorded so that the agent may load the run (its states are planted here)
    return dataset_from_arrays(tmp_path_factory.mktemp("onestep") / "d", trajectories, features=FeatureConfig())


@pytest.fixture(scope="module", params=["history", "leaky"])
def run(dataset: Path, tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Path:
    out = tmp_path_factory.mktemp(f"onestep-{request.param}") / "run"
    args = ["train", str(dataset), "--model", request.param, "--learner", "onestep", "--out", str(out)]
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return out


def test_the_fit_hears_the_cue_a_second_back_and_records_what_it_measured(run: Path) -> None:
    fit = json.loads((run / "fit.json").read_text())
    assert fit["onsets"] > 20 and 0.5 < fit["behaviour_auc_test"] <= 1.0
    assert json.loads((run / "status.json").read_text())["status"] == "finished"
    weight = load_policy(run).body.weight.detach().numpy()  # type: ignore[union-attr]
    assert np.all(weight[0] == 0)  # Q(none) = 0: the advantage is the score
    per_input = np.abs(weight[1].reshape(-1, INPUTS))
    block, column = np.unravel_index(per_input.argmax(), per_input.shape)
    if _network(run) == "history":
        assert (block, column) == (1, CUE)  # 41 steps back, the cue's column
    else:  # the cue ended 2-41 steps before the window's rows: some integrator holds it, not the step before
        assert column == CUE and block >= 1


def _network(run: Path) -> str:
    return str(json.loads((run / "config.json").read_text())["model"])


def test_the_fits_inputs_are_what_the_network_computes_over_a_dialog(run: Path, dataset: Path) -> None:
    from backchannel.learn import q_values
    from backchannel.learn._onestep import decision_inputs

    ds, net = Dataset(dataset), load_policy(run)
    mean, std = (np.asarray(v, np.float32) for v in ds.normalization(0))
    for t in ds.split(0, "test")[:2]:
        idx = np.arange(1, t.length, 97)
        z = (np.asarray(ds.states[t.rows], np.float32) - mean) / np.maximum(std, 1e-6)
        with torch.no_grad():
            fitted = net.body(torch.from_numpy(decision_inputs(z, idx, _network(run), t.step_s))).numpy()
        assert np.abs(fitted - q_values(net, ds, [t])[idx]).max() < 1e-4


def test_greedy_acts_at_the_share_of_the_fitted_ready_rows(run: Path, dataset: Path) -> None:
    from backchannel.actions import ActionModel
    from backchannel.learn._onestep import OnestepConfig, ready_rows

    ds, split = Dataset(dataset), Dataset(dataset).split(0, "train")
    model = ActionModel.fit(np.asarray(ds.actions[Dataset.rows(split)]), np.array([t.length for t in split]))
    mean, std = (np.asarray(v, np.float32) for v in ds.normalization(0))
    rows = ready_rows(ds, split, model, mean, std, OnestepConfig(), np.random.default_rng(0), _network(run))
    with torch.no_grad():
        q = load_policy(run).body(torch.from_numpy(rows.z)).numpy()  # type: ignore[operator]
    share = json.loads((run / "fit.json").read_text())["config"]["share"]
    assert abs(np.mean(q[~rows.onset, 1] > 0) - share) <= 1.5 / (~rows.onset).sum()


def test_stepped_one_step_at_a_time_it_equals_the_stateful_pass(run: Path, dataset: Path) -> None:
    from backchannel.learn import q_values

    ds = Dataset(dataset)
    split = ds.split(0, "test")
    net = load_policy(run)
    whole = q_values(net, ds, split[:2])
    x = np.stack([np.asarray(ds.states[t.rows]) for t in split[:2]], axis=1)  # (T, 2 streams, inputs)
    stepper = NetworkStep(net)
    stepper.reset(2)
    stepped = np.stack([stepper.step(x[t]) for t in range(len(x))], axis=1)  # (2, T, 2)
    assert np.abs(stepped.reshape(-1, 2) - whole).max() < 1e-4


def test_evaluate_and_export_take_the_run(run: Path, dataset: Path, tmp_path: Path) -> None:
    from backchannel.agent import export_onnx, load_agent_model

    evaluation = tmp_path / "eval"
    args = ["evaluate", str(run), "--dataset", str(dataset), "--fold", "0", "--out", str(evaluation)]
    args += ["--fractions", "0.02", "--bootstrap", "20", "--fqe-updates", "0", "--onset-model", "constant"]
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    results = json.loads((evaluation / "results.json").read_text())
    assert set(results["runs"]["run"]["policies"]) == {"greedy", "rate-0.02"}
    assert results["selected"]["run"] == "run"
    report = export_onnx(run, tmp_path / "m.onnx", check_steps=200)  # stepped with state against PyTorch
    assert report["recurrent"] and report["max_abs_difference"] <= 1e-5
    onnx_side = load_agent_model(tmp_path / "m.onnx").backend
    onnx_side.reset(1)
    x = np.array(Dataset(dataset).states[:300], np.float32)
    with torch.no_grad():
        batch = load_policy(run)(torch.from_numpy(x)[None])[0][0].numpy()
    stepped = np.concatenate([onnx_side.step(x[t : t + 1]) for t in range(300)])
    assert np.abs(stepped - batch).max() < 1e-4


def test_the_history_or_leaky_model_and_the_onestep_learner_go_together() -> None:
    with pytest.raises(ParameterError, match=re.escape("--model history|leaky --learner onestep")):
        TrainConfig(model="mlp", learner=LearnerConfig(kind="onestep"))
    for model in ("history", "leaky"):
        with pytest.raises(ParameterError, match=re.escape("--model history|leaky --learner onestep")):
            TrainConfig(model=model)


def _silences(laughing: np.ndarray) -> np.ndarray:
    """The steps from each bout's end (its first silent step) to the next bout's start."""
    before = np.r_[False, laughing[:-1]]
    starts, ends = np.flatnonzero(laughing & ~before), np.flatnonzero(~laughing & before)
    return np.array([s - ends[ends < s].max() for s in starts if (ends < s).any()])


def test_its_policy_keeps_the_refractory_period_evaluated_and_live(run: Path, dataset: Path, tmp_path: Path) -> None:
    import csv
    import gzip

    from backchannel.actions import ActionModel, gate_trace
    from backchannel.agent import Agent
    from backchannel.learn._onestep import OnestepConfig

    model = ActionModel.from_dict(json.loads((run / "model" / "model.json").read_text())["agent"]["action_model"])
    gap = int(round(OnestepConfig().refractory_s / model.step_s))
    assert model.gaps.tolist() == [gap]  # the run's own gap: 4 s, not the data's 0.75 s
    # live: choosing wherever it may (threshold 0), it still starts no laugh within the gap of its last one
    agent = Agent(run, threshold=0.0, seed=0)
    audio = np.random.default_rng(0).normal(scale=0.1, size=agent.model.features.sample_rate * 60)
    laughing = np.array([d.action == "laugh" for d in agent.push(audio.astype(np.float32))])
    silences = _silences(laughing)
    assert len(silences) >= 3 and silences.min() >= gap
    # evaluated: its targets put no onset within the gap after a logged bout, and some beyond it
    evaluation = tmp_path / "eval"
    args = ["evaluate", str(run), "--dataset", str(dataset), "--fold", "0", "--out", str(evaluation)]
    args += ["--fractions", "0.02", "--bootstrap", "0", "--fqe-updates", "0", "--onset-model", "constant"]
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    with gzip.open(evaluation / "steps.csv.gz", "rt") as f:
        rows = list(csv.DictReader(f))
    codes = np.array([int(r["action"]) for r in rows])
    trajectory = np.array([int(r["trajectory"]) for r in rows])
    lengths = np.diff(np.flatnonzero(np.diff(trajectory, prepend=-1, append=-2) != 0))
    current, _, silent = gate_trace(codes, lengths)
    onset = np.array([float(r["run:rate-0.02"]) for r in rows])
    free = current == 0
    assert np.all(onset[free & (silent < gap)] == 0) and np.any(onset[free & (silent >= gap)] > 0)


KIND_CUES = {1: 3, 2: 7}  # a laugh's cue sounds in state column 3, a nod's in column 7


def kinds_trajectory(rng: np.random.Generator, session: str) -> ArrayTrajectory:
    """Laughs (40 steps) and nods (20 steps), each more often in the second after its own 1 s cue, where it
    brings 4 events; elsewhere either kind now and then, for nothing."""
    states = rng.normal(size=(STEPS, INPUTS)).astype(np.float32)
    cued = np.zeros((3, STEPS), bool)
    for code, column in KIND_CUES.items():
        for c in np.flatnonzero(rng.random(STEPS - 100) < 1 / 600):
            states[c : c + 40, column] += 3.0
            cued[code, c + 41 : c + 81] = True
    actions = np.zeros(STEPS, np.int64)
    events = np.zeros((STEPS, 6, 2), np.int64)
    events[rng.random(STEPS) < 1 / 80, 0, 0] = 1
    t = 0
    while t < STEPS - 40:
        code = next((k for k in (1, 2) if cued[k, t] and rng.random() < 0.05), 0)
        if not code and rng.random() < 0.004:
            code = int(rng.integers(1, 3))
        if code:
            actions[t : t + (40 if code == 1 else 20)] = code
            if cued[code, t]:
                events[t + 5 : t + 9, 0, 0] = 1
            t += 80
        else:
            t += 1
    return ArrayTrajectory(states, actions, np.zeros(STEPS, np.float32), session, events=events)


def test_with_several_kinds_each_kind_hears_its_own_cue_and_the_run_is_evaluated(tmp_path: Path) -> None:
    from backchannel.actions import ActionsConfig

    rng = np.random.default_rng(1)
    trajectories = [kinds_trajectory(rng, f"S{s}") for s in (1, 2) for _ in range(5)]
    kinds = ActionsConfig(actions=("laugh", "nod"))
    dataset = dataset_from_arrays(tmp_path / "d", trajectories, kinds=kinds, features=FeatureConfig())
    run = tmp_path / "run"
    args = ["train", str(dataset), "--model", "history", "--learner", "onestep", "--out", str(run)]
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    fit = json.loads((run / "fit.json").read_text())
    assert set(fit["onsets_per_kind"]) == {"laugh", "nod"} and len(fit["advantage_lambda"]) == 2
    weight = load_policy(run).body.weight.detach().numpy()  # type: ignore[union-attr]
    assert weight.shape[0] == 3 and np.all(weight[0] == 0)  # Q(none) = 0; Q(laugh), Q(nod)
    for code, column in KIND_CUES.items():
        per_lag = np.abs(weight[code].reshape(len(HISTORY_LAGS), INPUTS))
        assert np.unravel_index(per_lag.argmax(), per_lag.shape) == (1, column), code  # its own cue, 41 steps back
    evaluation = tmp_path / "eval"
    args = ["evaluate", str(run), "--dataset", str(dataset), "--fold", "0", "--out", str(evaluation)]
    args += ["--fractions", "0.02", "--bootstrap", "0", "--fqe-updates", "0", "--onset-model", "constant"]
    result = CliRunner().invoke(cli, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    policies = json.loads((evaluation / "results.json").read_text())["runs"]["run"]["policies"]
    assert {"greedy", "rate-0.02", "only-laugh", "only-nod"} <= set(policies)
