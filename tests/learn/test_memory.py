"""The memory task: the reward for laughing depends on a cue 45-65 steps back, beyond what a state shows.

A state here is one step's features (as if the 1-second window had already slid past the cue), the
cue is 8 steps of a raised signal, and laughing pays +1 in the 20 steps that start 45 steps after a
cue's onset and costs 0.3 elsewhere; the behavior laughs at random. Actions do not move states, so
Q*(s, laugh) - Q*(s, silent) is the immediate reward: only a network that remembers the cue can tell
the two kinds of steps apart. The recurrent nets must learn it; the MLP, which sees one state, can
at best never laugh (a balanced accuracy of 0.5).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from backchannel.dataset import ArrayTrajectory, dataset_from_arrays
from backchannel.learn import LearnerConfig, TrainConfig, load_policy, train

DELAY, WINDOW, CUE = 45, 20, 8


def episode(rng: np.random.Generator, n: int = 3000) -> tuple[ArrayTrajectory, np.ndarray]:
    x = rng.normal(0, 0.3, (n, 8)).astype(np.float32)
    should = np.zeros(n, bool)
    c = int(rng.integers(10, 60))
    while c + DELAY + WINDOW < n:
        x[c : c + CUE, :4] += 3.0
        should[c + DELAY : c + DELAY + WINDOW] = True
        c += int(rng.integers(110, 200))
    a = rng.integers(0, 2, n).astype(np.uint8)
    r = np.where(a == 1, np.where(should, 1.0, -0.3), 0.0).astype(np.float32)
    return ArrayTrajectory(x, a, r, session=""), should


@pytest.fixture(scope="module")
def task(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[ArrayTrajectory], list[np.ndarray]]:
    rng = np.random.default_rng(0)
    trajectories, truth = [], []
    for i in range(10):
        t, should = episode(rng)
        trajectories.append(ArrayTrajectory(t.states, t.actions, t.rewards, session="A" if i < 2 else "B"))
        truth.append(should)
    root = dataset_from_arrays(tmp_path_factory.mktemp("memory") / "ds", trajectories)
    return root, trajectories, truth


def balanced_accuracy(run: Path, trajectories: list[ArrayTrajectory], truth: list[np.ndarray]) -> float:
    """Greedy policy on the held-out trajectories (fold 0 holds out session A: the first two), run statefully."""
    net = load_policy(run)
    scores = []
    for t, should in zip(trajectories[:2], truth[:2], strict=True):
        x = torch.from_numpy(t.states)
        with torch.no_grad():
            q = (net(x[None])[0][0] if net.recurrent else net(x)[0]).numpy()
        laugh = q.argmax(axis=1) == 1
        scores.append(((laugh & should).sum() / should.sum() + (~laugh & ~should).sum() / (~should).sum()) / 2)
    return float(np.mean(scores))


@pytest.mark.parametrize(
    "model,updates,seed,low,high",
    [  # a recurrent net learns the cue (balanced accuracy > 0.85); the MLP cannot see it (< 0.6)
        # 500 updates, not 300: on an AMD EPYC, seed 0 had reached only 0.64 after 300 (0.98 on the CPU
        # where 300 were chosen); the arithmetic's rounding differs between CPUs, and so does the path
        ("fc-lstm", 500, 0, 0.85, 1.0),
        pytest.param("fc-lstm", 500, 1, 0.85, 1.0, marks=pytest.mark.slow),
        pytest.param("lstm2", 800, 1, 0.85, 1.0, marks=pytest.mark.slow),
        ("mlp", 400, 0, 0.0, 0.6),
    ],
)
def test_only_a_recurrent_network_learns_a_cue_older_than_its_state(task, tmp_path, model, updates, seed, low, high):
    root, trajectories, truth = task
    per_update = 16 * 80 if model != "mlp" else 256
    config = TrainConfig(
        model=model,
        learner=LearnerConfig(kind="double-dqn", gamma=0.9),
        samples=per_update * updates,
        sequences=16,
        seq_len=80,
        lr=3e-3,
        target_update=50,
        eval_every=per_update * updates,
        eval_rows=5000,
        seed=seed,
    )
    train(root, tmp_path / "run", config, tensorboard=False)
    score = balanced_accuracy(tmp_path / "run", trajectories, truth)
    assert low < score <= high, (
        f"{model}: balanced accuracy {score:.2f}, expected in ({low}, {high}] (recurrent: learns the delayed cue; "
        "MLP: cannot see it, else the task leaks)"
    )
