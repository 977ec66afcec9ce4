"""The ceilings: privileged classifiers of the user's open opportunities acting through the bout gate.

References: a plain-numpy Newton fit of the same penalised logistic loss; the simulator replaying a
logged dialog (the streaming extractor and the gate over the recorded actions) against the batch
decision at the logged rows; the same ceiling deployed alone.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from backchannel.actions import ActionModel
from backchannel.dataset import Dataset, build_dataset
from backchannel.evaluate import deploy
from backchannel.evaluate._ceiling import (
    Ceiling,
    CeilingPolicy,
    _decision_rows,
    ceiling_references,
    fit_ceilings,
)
from backchannel.evaluate._truth import SimulatedOrigin, _places, dataset_features, simulated_origin
from backchannel.learn import LearnerConfig, TrainConfig, logistic, train
from backchannel.sim import PolicyView, SimConfig, branch_values_many, deployed_values_many, simulate_corpus

from cli_runner import run

WORLD = SimConfig(dialogs=4, minutes=1.5, sessions=2)


@dataclass(frozen=True)
class Fitted:
    ds: Dataset
    origin: SimulatedOrigin
    model: ActionModel
    now: Ceiling
    memory: Ceiling
    run: Path


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> Fitted:
    root = tmp_path_factory.mktemp("ceiling")
    simulate_corpus(root / "corpus", config=WORLD, seed=3, workers=1)
    build_dataset(root / "corpus", root / "dataset", workers=1, warn=lambda m: None)
    config = TrainConfig(model="mlp", learner=LearnerConfig(kind="dqn"), samples=1024, eval_every=1024)
    train(root / "dataset", root / "run", config, tensorboard=False)
    ds = Dataset(root / "dataset")
    meta = json.loads((root / "run" / "model" / "model.json").read_text())
    model = ActionModel.from_dict(meta["agent"]["action_model"])
    now, memory = fit_ceilings(ds, 0, simulated_origin(ds), model)
    return Fitted(ds, simulated_origin(ds), model, now, memory, root / "run")


def _newton(x: np.ndarray, y: np.ndarray, c: float) -> np.ndarray:
    """sum log-loss + ||w||^2 / (2c), intercept free, by Newton's method."""
    z = np.c_[x, np.ones(len(x))]
    theta = np.zeros(z.shape[1])
    penalty = np.eye(z.shape[1]) / c
    penalty[-1, -1] = 0.0
    for _ in range(50):
        p = 1 / (1 + np.exp(-z @ theta))
        step = np.linalg.solve(z.T @ (z * (p * (1 - p))[:, None]) + penalty, z.T @ (p - y) + penalty @ theta)
        theta -= step
        if np.abs(step).max() < 1e-12:
            break
    return theta


def test_the_fit_is_the_penalised_logistic_regression_newton_finds() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(800, 5)) * [1, 2, 0.5, 1, 3]
    y = rng.random(800) < 1 / (1 + np.exp(-(x @ [1.0, -0.5, 2.0, 0.0, 0.3] - 1.0)))
    for c in (0.05, 10.0):
        np.testing.assert_allclose(
            logistic(x, y, c, tol=1e-10, ftol=1e-12, max_iter=1000)[0], _newton(x, y, c), atol=1e-6
        )


def test_the_ceilings_logit_is_newtons_fit_on_the_standardised_rows(fitted: Fitted) -> None:
    ds, now = fitted.ds, fitted.now
    x, y = _decision_rows(ds, ds.split(0, "train"), fitted.origin, fitted.model, np.array([0]), 16)
    x = x.astype(np.float64)
    mean, std = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    z = (x - mean) / std
    theta = _newton(z, y, 0.05)
    expected = z @ theta[:-1] + theta[-1]
    ours = np.r_[now.weights[0] * std, now.bias + now.weights[0] @ mean]  # back on the standardised rows

    def objective(t: np.ndarray) -> float:
        s = z @ t[:-1] + t[-1]
        return float((np.logaddexp(0.0, s) - y * s).sum() + t[:-1] @ t[:-1] / (2 * 0.05))

    # the optimum to the precision of its float32 products (the fit does not copy the rows to float64)
    assert objective(ours) - objective(theta) <= 1e-7 * objective(theta)
    np.testing.assert_allclose(x @ now.weights[0] + now.bias, expected, atol=5e-3)
    assert now.lags == (0,) and fitted.memory.lags == (0, 40, 80, 120, 160)
    assert now.logit_threshold == 0.0 and now.refractory == 200  # P > 0.5, 5 s


def test_memory_ranks_the_held_out_opportunities_better_than_the_state_alone(fitted: Fitted) -> None:
    assert 0.5 < fitted.now.auc < fitted.memory.auc


class _Recording(CeilingPolicy):
    """A ceiling policy that keeps, per call, the step, what each row heard, the agent's last action and
    the laugh's onset probability it gave."""

    def reset(self, n: int) -> None:
        super().reset(n)
        self.seen: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def onset(self, view: PolicyView) -> np.ndarray:
        assert view.observation is not None
        out = super().onset(view)
        laugh = out[:, self.ceiling.code - 1].copy()
        self.seen.append((view.t.copy(), view.observation.copy(), self.model.own_codes(view.agent_doing), laugh))
        return out

    def arrays(self, row: int) -> tuple[np.ndarray, ...]:
        """(steps, heard, codes, onset) of one row, call by call."""
        return tuple(np.array([s[k][row] for s in self.seen]) for k in range(4))


def test_the_policy_in_the_simulator_decides_as_its_batch_choices_over_what_it_heard(fitted: Fitted) -> None:
    model = fitted.model
    ceiling = dataclasses.replace(fitted.memory, logit_threshold=-3.0)  # eager (P > 0.05): it laughs often
    policy = _Recording(ceiling)
    config = SimConfig(**{**WORLD.__dict__, "minutes": 0.75})
    deployed_values_many([policy], config=config, dialogs=2, seed=5, features=dataset_features(fitted.ds))
    refractory_bound = False
    for row in range(2):
        _, heard, codes, streamed = policy.arrays(row)
        first = int(np.flatnonzero(heard.any(axis=1))[0])  # the first call that hears a state (of step 39)
        heard, codes, streamed = heard[first:], codes[first:], streamed[first:]
        batch = ceiling.choices(heard, codes)  # call k decides the row after the k-th state heard
        np.testing.assert_array_equal(streamed[:-1], model.target_onset(batch[1:])[:, ceiling.code - 1])
        assert 0 < np.mean(batch > 0) < 0.5 and (np.diff(codes) > 0).sum() > 1  # it chose, and laughed
        eager = dataclasses.replace(ceiling, refractory=0).choices(heard, codes)
        refractory_bound |= bool((eager > batch).any())
    assert refractory_bound  # its own laughs' refractory period is at work in these dialogs


def test_replaying_a_logged_dialog_the_policy_decides_as_the_logged_rows_say(fitted: Fitted) -> None:
    ds, ceiling, model = fitted.ds, fitted.memory, fitted.model
    t = ds.split(0, "test")[0]
    place = _places([t], fitted.origin.config)[0]
    start = t.first_step + t.length - 5
    policy = _Recording(ceiling)
    # the policy watches the recording from step 40 to the branch: the logged trajectory, replayed
    branch_values_many(
        [policy], config=fitted.origin.config, seed=fitted.origin.seed, dialogs=[place.dialog], agent=place.agent,
        starts=[[start]], rollouts=1, horizon=1, warm_up=start - 40, features=dataset_features(ds),
    )  # fmt: skip
    steps, _, codes, streamed = policy.arrays(0)
    assert steps[0] == 41 and np.all(np.diff(steps) == 1)  # step 41 hears the state of step 40 (row 1)
    rows = steps - t.first_step
    late = (rows >= 400) & (rows < t.length)  # once the stream's history (from step 40) reaches as far back
    np.testing.assert_array_equal(codes[late], np.asarray(ds.actions[t.rows])[rows[late] - 1])
    # the dataset's states come from the corpus's stored audio: the same decisions but for a few rows
    # at the threshold
    logged = model.target_onset(ceiling.choice_at(ds, [t]))[:, ceiling.code - 1]
    assert late.sum() > t.length - 500 and (logged[rows[late]] > model.target_onset(np.zeros(1))[0, 0]).any()
    assert np.mean(streamed[late] == logged[rows[late]]) > 0.99


def test_the_references_are_the_ceilings_choices_and_policies(fitted: Fitted) -> None:
    test = fitted.ds.split(0, "test")
    refs = ceiling_references(fitted.ds, 0, fitted.origin, fitted.model, test)
    assert [r.name for r in refs] == ["ceiling-now", "ceiling-memory"]
    np.testing.assert_array_equal(refs[1].choice, fitted.memory.choice_at(fitted.ds, test))
    assert len(refs[0].choice) == sum(t.length for t in test) and refs[1].auc == fitted.memory.auc
    assert isinstance(refs[1].sim_policy(), CeilingPolicy) and refs[1].sim_policy() is not refs[1].sim_policy()
    assert refs[0].digest != refs[1].digest
    assert ceiling_references(fitted.ds, 0, fitted.origin, fitted.model, test[:1])[1].digest == refs[1].digest


def test_deploy_shows_the_ceilings_on_the_same_dialogs(fitted: Fitted, capsys: pytest.CaptureFixture[str]) -> None:
    found = deploy(fitted.run, dialogs=2, seed=11, minutes=0.5, ceilings=True)
    assert list(found.ceilings) == ["ceiling-now", "ceiling-memory"]
    # each ceiling meets the dialogs it meets alone, paired with the same behaviour
    config = SimConfig(**{**WORLD.__dict__, "minutes": 0.5})
    alone = deployed_values_many(
        [None, fitted.memory.sim_policy()], config=config, dialogs=2, seed=11, features=dataset_features(fitted.ds)
    )
    memory = found.ceilings["ceiling-memory"]
    assert memory.value == pytest.approx(float(alone[1].mean()), abs=1e-12)
    assert memory.gain == pytest.approx(float((alone[1] - alone[0]).mean()), abs=1e-12)
    assert memory.gain_low <= memory.gain <= memory.gain_high and memory.auc == fitted.memory.auc
    plain = deploy(fitted.run, dialogs=2, seed=11, minutes=0.5)
    assert plain.ceilings == {} and plain.value == found.value and plain.behaviour_value == found.behaviour_value
    args = ["simulate", "deploy", str(fitted.run), "--dialogs", "2", "--seed", "11", "--minutes", "0.5"]
    code, out, err = run(capsys, *args, "--ceilings", "--json")
    assert code == 0, err
    record = json.loads(out)["ceilings"]["ceiling-memory"]
    assert {"value", "gain", "gain_low", "gain_high"} <= set(record) and record["gain"] == memory.gain
    code, out, err = run(capsys, *args, "--ceilings")
    assert code == 0 and "ceiling-memory" in out and f"{memory.gain:+.2f}" in out
