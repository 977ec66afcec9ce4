"""Which onset hazard for pi_b: held-out log-loss of each candidate, and the headline estimator with each.

    python scripts/onset_models.py WORK FOLD

WORK is a reproduce work folder (``dataset/`` and ``eval/foldK/`` with a finished evaluation with
truth). Prints, on fold FOLD's test split at the ready steps, the log-loss of the simulator's true
propensity, a constant, the evaluation's cached kNN hazard (if one is there), logistic regressions
and the MLP; then causal WIS with each against the fold's truth (bias, RMSE, Spearman, resolved
pairs). The figures in docs/evaluation.md come from this script.
"""

from __future__ import annotations

import glob
import json
import sys

import numpy as np
import pandas as pd
import torch

from backchannel.actions import ActionModel, ActionsConfig, gate_trace
from backchannel.dataset import Dataset
from backchannel.evaluate import OnsetConfig, OPEConfig, OPEData, resolved_concordance, spearman
from backchannel.evaluate._onset import _log_loss, fit_onset_hazard, onset_features
from backchannel.evaluate._ope import causal_wis
from backchannel.evaluate._truth import oracle_behavior, simulated_origin


def main(work: str, fold: int) -> None:
    torch.set_num_threads(1)
    ds = Dataset(f"{work}/dataset")
    ev = f"{work}/eval/fold{fold}"
    train, test = ds.split(fold, "train"), ds.split(fold, "test")

    def rows_of(ts: list) -> np.ndarray:
        return np.concatenate([np.arange(t.offset, t.offset + t.length) for t in ts])

    tr, te = rows_of(train), rows_of(test)
    ltr, lte = np.array([t.length for t in train]), np.array([t.length for t in test])
    atr, ate = np.asarray(ds.actions[tr]), np.asarray(ds.actions[te]).astype(np.int64)
    model = ActionModel.fit(atr, ltr, config=ActionsConfig(), step_s=test[0].step_s)
    e1, s1 = gate_trace(atr, ltr)
    r1 = (e1 == 0) & (s1 >= model.gaps[0])
    e2, s2 = gate_trace(ate, lte)
    r2 = (e2 == 0) & (s2 >= model.gaps[0])
    mean, std = ds.normalization(fold)
    held = (np.repeat(np.arange(len(train)), ltr) >= int(0.8 * len(train)))[r1]
    x = onset_features(np.asarray(ds.states[tr[r1]]), s1[r1], mean, std)
    y = atr[r1].astype(np.float64)
    xt = onset_features(np.asarray(ds.states[te]), s2, mean, std)
    yt = ate[r2]
    print(f"ready training steps {len(y):,} ({int(y.sum())} onsets); ready test steps {len(yt):,} ({int(yt.sum())})")

    hazards: dict[str, np.ndarray] = {"oracle": oracle_behavior(test, ate, simulated_origin(ds))}
    for path in glob.glob(f"{ev}/behavior-fold{fold}-*.npz"):
        with np.load(path) as data:
            if len(data["laugh"]) == len(te) and "knn" in str(data.get("report", "knn")):
                hazards["knn"] = data["laugh"]
    for name, config in {
        "constant": OnsetConfig(model="constant"),
        "logistic l2 1e-4": OnsetConfig(model="logistic", logistic_l2=(1e-4,)),
        "logistic l2 1e-3": OnsetConfig(model="logistic", logistic_l2=(1e-3,)),
        "mlp": OnsetConfig(model="mlp"),
    }.items():
        hazards[name] = fit_onset_hazard(x, y, held, config).predict(xt)
    print("\nlog-loss at the ready test steps")
    for name, p in hazards.items():
        print(f"  {name:20s} {_log_loss(p[r2], yt):.6f}")

    res = json.loads(open(f"{ev}/results.json").read())
    steps = pd.read_csv(f"{ev}/steps.csv.gz")
    truth = {
        f"{run}:{p}": rec["truth"]
        for run, entry in res["runs"].items()
        for p, rec in entry["policies"].items()
        if "truth" in rec
    }
    events = ds.connection_events(te).astype(np.float64)
    rewards = np.asarray(ds.rewards[te], np.float64)
    window = ds.reward_config.window_steps(test[0].step_s)
    opc = OPEConfig(n_bootstrap=0, window=window, window_s=ds.reward_config.window_s)
    cont = model.continuations[1][np.minimum(e2, model.max_steps)]
    print(f"\ncausal WIS against the truth over {len(truth)} policies")
    for name, p in hazards.items():
        pb = np.clip(p if name == "oracle" else np.where(e2 > 0, cont, p), 1e-9, 1 - 1e-9)
        est = np.array(
            [
                causal_wis(
                    OPEData.binary(rewards, ate, steps[k].to_numpy(np.float64), pb, lte, events=events), opc
                ).value
                for k in truth
            ]
        )
        tv = np.array([t["value"] for t in truth.values()])
        n, share = resolved_concordance(est, tv, np.array([t["sem"] for t in truth.values()]))
        print(
            f"  {name:20s} bias {100 * (est - tv).mean() / tv.mean():+6.1f} %  RMSE {np.sqrt(((est - tv) ** 2).mean()):.2f}"
            f"  Spearman {spearman(est, tv):+.2f}  resolved pairs {n}, ordered right {share:.0%}"
        )


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
