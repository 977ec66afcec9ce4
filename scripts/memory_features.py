"""How well each memory's inputs let the onestep fit rank the user's hidden opportunities (a reference only:
the label is privileged). Per fold: the fit on the 4 s history's inputs and on the leaky integrators' (the
time constants given), its held-out AUC for the opportunities, the share of greedy's picks inside one,
and the behaviour model's AUC for the logged onsets.

    python scripts/memory_features.py DATASET --fold 0 [--taus 0.5,1,2,4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import backchannel.learn._networks as networks
from backchannel.actions import ActionModel
from backchannel.dataset import Dataset
from backchannel.evaluate._truth import opportunity_open, simulated_origin
from backchannel.learn import _onestep as onestep


def labelled_rows(ds: Dataset, trajectories, model, mean, std, network, seed):  # type: ignore[no-untyped-def]
    """The fit's rows of ``trajectories`` (drawn as ``fit_onestep`` draws its test rows) and the hidden label at each."""
    rows = onestep.ready_rows(
        ds, trajectories, model, mean, std, onestep.OnestepConfig(), np.random.default_rng(seed), network
    )
    starts = np.cumsum([0] + [t.length for t in trajectories])[:-1]
    return rows, opportunity_open(trajectories, simulated_origin(ds))[starts[rows.group] + rows.step]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("dataset")
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--taus", default="0.5,1,2,4", help="the leaky integrators' time constants, s")
    args = parser.parse_args()
    networks.LEAKY_TIMES_S = tuple(float(x) for x in args.taus.split(","))
    ds = Dataset(args.dataset)
    train_split, test_split = ds.split(args.fold, "train"), ds.split(args.fold, "test")
    rows = Dataset.rows(train_split)
    lengths = np.array([t.length for t in train_split])  # the action model fit_onestep fits
    model = ActionModel.fit(np.asarray(ds.actions[rows]), lengths, ds.agent_speaking(rows), config=ds.kinds)
    mean, std = (np.asarray(v, np.float32) for v in ds.normalization(args.fold))
    std = np.maximum(std, 1e-6)
    for network in ("history", "leaky"):
        started = time.perf_counter()
        fit = onestep.fit_onestep(ds, train_split, test_split, args.fold, network=network)
        test, opened = labelled_rows(ds, test_split, model, mean, std, network, 1)
        with torch.no_grad():
            score = fit.net.body(torch.from_numpy(test.z)).numpy()[:, 1]  # Q(laugh) - Q(none), greedy above 0
        chosen = score[~test.onset] > 0
        m = fit.measured
        print(
            f"fold {args.fold} {network}: {test.z.shape[1]} inputs, held-out AUC for the opportunities "
            f"{onestep.auc(opened, score):.3f}, greedy's picks in one {opened[~test.onset][chosen].mean():.0%}, "
            f"behaviour AUC train {m['behaviour_auc_train']:.3f} held out {m['behaviour_auc_test']:.3f} "
            f"({time.perf_counter() - started:.0f} s)"
        )


if __name__ == "__main__":
    main()
