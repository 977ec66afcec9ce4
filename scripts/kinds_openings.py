"""Can the 209-dimensional state see the user's openings? (docs/kinds.md, "What the state carries")

The experiment of five kinds finds learned policies within noise of the recorded behaviour, while an
oracle that answers every opening with its kind gains a lot. This script tells apart the two reasons
that could have: the state not carrying the openings, or the learners not using what it carries.

It steps dialogs of the five-kind world (the Gymnasium vector environment, the agent silent), labels
each step with the user's opening (a laugh opportunity, a nod, head shake or "mm-hmm" opening, a
smile while a joke is told, or none), fits the toolkit's MLP Q-network (209-100-25) as a classifier of
the label on three quarters of the dialogs, and prints each kind's one-against-the-rest ROC AUC on
the other quarter (0.5: the state says nothing of it; 1: it shows every opening).

    python scripts/kinds_openings.py [--dialogs 24] [--minutes 3] [--updates 6000]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch
from scipy.stats import rankdata
from tqdm import tqdm

from backchannel.actions import ACTION_KINDS
from backchannel.learn import NetworkConfig, QNetwork
from backchannel.sim import BackchannelVectorEnv, SimConfig

LABELS = ("none", *ACTION_KINDS)
CODE = {name: i for i, name in enumerate(LABELS)}


def simulate(dialogs: int, minutes: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """States (dialogs, T, 209) and the user's opening as an index into LABELS (dialogs, T)."""
    env = BackchannelVectorEnv(dialogs, SimConfig(kinds=ACTION_KINDS), minutes=minutes)
    env.reset(seed=seed)
    silent = np.zeros(dialogs, np.int64)
    states, labels = [], []
    with tqdm(total=env.config.n_steps - env.config.steps(1.0), unit="step", desc=f"{dialogs} dialogs") as bar:
        while True:
            obs, _, _, truncated, info = env.step(silent)
            opening = np.where(info["opportunity"], "laugh", info["opening"])
            states.append(obs)
            labels.append(np.array([CODE[str(o)] for o in opening]))
            bar.update()
            if truncated.all():
                return np.stack(states, axis=1), np.stack(labels, axis=1)


def auc(positive: np.ndarray, score: np.ndarray) -> float:
    """ROC AUC by the rank-sum (Mann-Whitney) identity, ties counted half."""
    ranks = rankdata(score)
    n_pos = int(positive.sum())
    n_neg = len(positive) - n_pos
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def fit_classifier(x: np.ndarray, y: np.ndarray, updates: int, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """The toolkit's MLP Q-network (normalisation inside) with one output per label, trained by
    cross-entropy; returns the label probabilities of new states."""
    torch.manual_seed(seed)
    net = QNetwork(NetworkConfig(kind="mlp", inputs=x.shape[1], actions=len(LABELS)))
    net.set_normalization(torch.from_numpy(x.mean(axis=0)), torch.from_numpy(x.std(axis=0)))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    xt, yt = torch.from_numpy(x.astype(np.float32)), torch.from_numpy(y.astype(np.int64))
    rng = np.random.default_rng(seed)
    for _ in range(updates):
        batch = torch.from_numpy(rng.integers(0, len(xt), 512))
        loss = torch.nn.functional.cross_entropy(net(xt[batch])[0], yt[batch])
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()

    def predict(states: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return np.asarray(torch.softmax(net(torch.from_numpy(states.astype(np.float32)))[0], dim=-1).numpy())

    return predict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dialogs", type=int, default=24)
    parser.add_argument("--minutes", type=float, default=3.0)
    parser.add_argument("--updates", type=int, default=6000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.dialogs < 4:
        parser.error(f"--dialogs {args.dialogs}: at least 4 (three quarters to fit, a quarter to test)")
    torch.set_num_threads(1)
    started = time.perf_counter()
    states, labels = simulate(args.dialogs, args.minutes, args.seed)
    split = int(round(0.75 * args.dialogs))
    train_x, train_y = states[:split].reshape(-1, states.shape[-1]), labels[:split].reshape(-1)
    test_x, test_y = states[split:].reshape(-1, states.shape[-1]), labels[split:].reshape(-1)
    p = fit_classifier(train_x, train_y, args.updates, args.seed)(test_x)
    print(
        f"{args.dialogs} dialogs of {args.minutes:g} min ({split} to fit, {args.dialogs - split} to test, "
        f"{len(test_y):,} test steps), {time.perf_counter() - started:.0f} s"
    )
    print("| the user's opening | share of the test steps | ROC AUC of the state's classifier |")
    print("|---|---|---|")
    for i, name in enumerate(LABELS[1:], start=1):
        positive = test_y == i
        if positive.any():
            print(f"| {name} | {positive.mean():.1%} | {auc(positive, p[:, i]):.3f} |")
        else:
            print(f"| {name} | 0 | (none in the test dialogs) |")


if __name__ == "__main__":
    main()
