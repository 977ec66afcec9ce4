"""Peer check: our MLP DQN and d3rlpy's DQN, trained alike, reach the same Bellman residual and mean Q.

Both learn on fold 0's training split of the dataset `benchmarks/dataset.py` builds (the default
simulated corpus): ours through `train`, d3rlpy 2.8.1 (in .venv-peers) through `DQN.fit` on our
d3rlpy export (`export_d3rlpy`, the training episodes picked from it), with the same 209-100-25-2
ReLU network, input standardisation (the fold's training mean and std, d3rlpy's
`StandardObservationScaler`), Huber TD loss, gamma 0.99, Adam 1e-4, batch 256, a hard target sync
every 1,000 updates and the same number of samples. Then both networks' Q-values on the same test
rows go through one formula: paper eq. 5 and the mean Q(s, a). The issue asks for them within 20 %.

    python benchmarks/learn_peer.py [--samples 2000000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from backchannel.dataset import Dataset, export_d3rlpy  # noqa: E402
from backchannel.learn import LearnerConfig, TrainConfig, load_policy, train  # noqa: E402

CACHE = Path(__file__).parent / ".cache"
PEER = Path(__file__).resolve().parent.parent / ".venv-peers" / "bin" / "python"

PEER_CODE = """
import json, sys, numpy as np, torch, d3rlpy
args = json.loads(sys.argv[1])
torch.manual_seed(0)
with open(args["h5"], "rb") as f:
    everything = d3rlpy.dataset.ReplayBuffer.load(f, d3rlpy.dataset.InfiniteBuffer())
episodes = [everything.episodes[i] for i in args["train"]]
rb = d3rlpy.dataset.ReplayBuffer(d3rlpy.dataset.InfiniteBuffer(), episodes=episodes, action_size=2)
norm = np.load(args["normalization"])
scaler = d3rlpy.preprocessing.StandardObservationScaler(mean=norm["mean"], std=norm["std"])
dqn = d3rlpy.algos.DQNConfig(
    batch_size=256, learning_rate=1e-4, gamma=0.99, target_update_interval=1000, observation_scaler=scaler,
    encoder_factory=d3rlpy.models.VectorEncoderFactory(hidden_units=[100, 25]),
).create(device="cpu:0")
dqn.build_with_dataset(rb)
steps = args["updates"]
dqn.fit(rb, n_steps=steps, n_steps_per_epoch=steps, show_progress=False, save_interval=10**9,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory())
states = np.load(args["states"], mmap_mode="r")
rows = np.load(args["rows"])
q = np.empty((len(rows), 2, 2), np.float32)
for i in range(0, len(rows), 65536):
    r = rows[i : i + 65536]
    for j, rr in enumerate((r, r + 1)):
        x = np.asarray(states[rr], np.float32)
        for a in (0, 1):
            q[i : i + len(r), j, a] = dqn.predict_value(x, np.full(len(r), a, np.int64))
np.save(args["out"], q)
"""


def residual_and_mean_q(q: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> tuple[float, float]:
    """Paper eq. 5 and mean Q(s, a) from Q at (s, s') of shape (N, 2, 2)."""
    taken = q[np.arange(len(actions)), 0, actions]
    residual = taken - (rewards + 0.99 * q[:, 1].max(axis=1))
    return float(np.mean(residual**2)), float(np.mean(taken))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2_000_000)
    parser.add_argument("--rows", type=int, default=200_000, help="test rows the metrics use (evenly spread)")
    args = parser.parse_args()
    dataset = CACHE / "dataset-bench"
    if not (dataset / "manifest.json").exists():
        raise SystemExit("run benchmarks/dataset.py first (it builds the dataset this check trains on)")
    if not PEER.exists():
        raise SystemExit("the peer environment is missing (make peers)")
    ds = Dataset(dataset)
    updates = args.samples // 256
    test_rows = np.concatenate([np.arange(t.offset, t.offset + t.length - 1) for t in ds.split(0, "test")])
    rows = test_rows[:: max(1, len(test_rows) // args.rows)]
    actions = np.asarray(ds.actions[rows], np.int64)
    rewards = np.asarray(ds.rewards[rows], np.float64)

    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        work = Path(tmp)
        config = TrainConfig(
            model="mlp",
            learner=LearnerConfig(kind="dqn", td_loss="huber", gamma=0.99),
            samples=updates * 256,
            batch=256,
            lr=1e-4,
            target_update=1000,
            eval_every=10**12,
            checkpoint_every=10**12,
        )
        train(dataset, work / "ours", config, tensorboard=False)
        net = load_policy(work / "ours")
        with torch.no_grad():
            q_ours = np.stack(
                [net(torch.from_numpy(np.asarray(ds.states[r], np.float32)))[0].numpy() for r in (rows, rows + 1)],
                axis=1,
            )

        h5 = export_d3rlpy(ds, work / "export.h5")
        mean, std = ds.normalization(0)
        np.savez(work / "norm.npz", mean=mean, std=std)
        np.save(work / "rows.npy", rows)
        peer_args = {
            "h5": str(h5),
            "train": ds.folds[0]["train"],
            "normalization": str(work / "norm.npz"),
            "updates": updates,
            "states": str(dataset / "states.npy"),
            "rows": str(work / "rows.npy"),
            "out": str(work / "q_d3rlpy.npy"),
        }
        done = subprocess.run(
            [str(PEER), "-W", "ignore", "-c", PEER_CODE, json.dumps(peer_args)],
            capture_output=True,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": os.environ["OMP_NUM_THREADS"]},
        )
        if done.returncode != 0:
            raise SystemExit(f"d3rlpy failed:\n{done.stderr[-3000:]}")
        q_peer = np.load(work / "q_d3rlpy.npy")

    ours = residual_and_mean_q(q_ours, actions, rewards)
    peer = residual_and_mean_q(q_peer, actions, rewards)
    print(f"{args.samples:,} samples ({updates:,} updates of 256), fold 0 test split, {len(rows):,} rows")
    print("| | test Bellman residual (eq. 5) | test mean Q(s, a) |")
    print("|---|---|---|")
    print(f"| ours, MLP DQN | {ours[0]:.4g} | {ours[1]:.4g} |")
    print(f"| d3rlpy 2.8.1 DQN | {peer[0]:.4g} | {peer[1]:.4g} |")
    for name, a, b in (("Bellman residual", ours[0], peer[0]), ("mean Q", ours[1], peer[1])):
        gap = abs(a - b) / max(abs(b), 1e-12)
        print(f"{name}: ours / d3rlpy = {a / b:.3f} ({'within' if gap <= 0.2 else 'NOT within'} 20 %)")


if __name__ == "__main__":
    main()
