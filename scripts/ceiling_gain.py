"""The ceilings' deployed gain over the recorded behaviour on one fold (``backchannel.evaluate._ceiling``).

Fits ``ceiling-now`` and ``ceiling-memory`` on the fold's training dialogs (the hidden labels) and
deploys them, paired with the recorded behaviour, over new dialogs: of new persons of world seed
``--seed`` (``--world new``, as ``simulate deploy`` does) or of the fold's held-out persons
(``--world test``, as ``evaluate``'s deployed truth and ``scripts/beat_behaviour.py`` do).

    python scripts/ceiling_gain.py --dataset /work/research-data/dataset --fold 0 --dialogs 20 --seed 1000
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from backchannel.actions import ActionModel
from backchannel.dataset import Dataset
from backchannel.evaluate._ceiling import fit_ceilings
from backchannel.evaluate._truth import dataset_features, simulated_origin, true_deployed_values
from backchannel.sim import Estimate, deployed_values_many


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--dialogs", type=int, default=20, help="deployed dialogs (even: half in each role)")
    parser.add_argument("--seed", type=int, default=1000, help="the world's seed (--world new)")
    parser.add_argument("--world", choices=("new", "test"), default="new")
    args = parser.parse_args()
    started = time.perf_counter()
    ds = Dataset(args.dataset)
    origin = simulated_origin(ds)
    train = ds.split(args.fold, "train")
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train])
    model = ActionModel.fit(np.asarray(ds.actions[rows]), np.array([t.length for t in train]), step_s=train[0].step_s)
    ceilings = fit_ceilings(ds, args.fold, origin, model)
    fitted = time.perf_counter() - started
    print(", ".join(f"{c.name}: held-out AUC {c.auc:.3f}" for c in ceilings), f"(fitted in {fitted:.0f} s)", flush=True)
    policies = [None, *(c.sim_policy() for c in ceilings)]
    features = dataset_features(ds)
    if args.world == "new":
        values = deployed_values_many(  # as simulate deploy runs it
            policies, config=origin.config, dialogs=args.dialogs, seed=args.seed, progress=True, features=features
        )
    else:
        values = true_deployed_values(
            lambda: policies,
            ds.split(args.fold, "test"),
            origin,
            dialogs=args.dialogs // 2,
            progress=True,
            features=features,
            reward=ds.reward_config,
        )
    record = {"fold": args.fold, "world": args.world, "seed": args.seed, "dialogs": int(values.shape[1])}
    record["behaviour_value"] = float(values[0].mean())
    for c, v in zip(ceilings, values[1:], strict=True):
        gain = Estimate.of(v - values[0])
        record[c.name] = {"auc": c.auc, "value": float(v.mean()), "gain": gain.mean, "low": gain.low, "high": gain.high}
    record["seconds"] = time.perf_counter() - started
    print(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
