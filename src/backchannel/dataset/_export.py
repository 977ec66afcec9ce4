"""The batch in the ecosystem's formats: Minari (Farama's standard) and d3rlpy's MDPDataset file.

Minari: each trajectory becomes one episode whose n states are its n observations and whose n - 1
transitions carry the actions and rewards (the last row has no next state: the dialog ended, a
truncation); ``minari.load_dataset`` reads it back with spaces ``Box(209)`` / ``Discrete(K + 1)`` (2 for laughs).

d3rlpy: the HDF5 layout of ``d3rlpy.dataset.ReplayBuffer.dump`` (dataset version 2.1): per episode
``observations_i`` (n, 209) float32, ``actions_i`` (n, 1) int64, ``rewards_i`` (n, 1) float32 and
``terminated_i`` False — an episode that is not terminated ends in a timeout, so d3rlpy counts its
n - 1 transitions, the same tuples as the store. ``ReplayBuffer.load`` reads it.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from backchannel._io import atomic_path
from backchannel.dataset._store import Dataset
from backchannel.errors import DataError

__all__ = ["export_d3rlpy", "export_minari"]


def _description(dataset: Dataset) -> str:
    """What the dataset was made from: its config hash and corpus, or that it was built from arrays."""
    m = dataset.manifest
    if m.config_hash is None:
        return f"backchannel dataset built from arrays ({m.corpus.name or 'arrays'})"
    return f"backchannel dataset {m.config_hash} of corpus {m.corpus.name} ({m.corpus_fingerprint})"


def export_minari(dataset: Dataset, out: str | os.PathLike[str], *, dataset_id: str = "backchannel/laughs-v0") -> Path:
    """Write ``dataset`` as the Minari dataset ``dataset_id`` under ``out`` (its MINARI_DATASETS_PATH)."""
    try:
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer
    except ImportError as exc:
        raise DataError(f"the Minari export needs minari[hdf5] ({exc}); pip install 'minari[hdf5]'") from None
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise DataError(f"{root}: the Minari export is a folder (its MINARI_DATASETS_PATH), found a file")
    root.mkdir(parents=True, exist_ok=True)
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root.resolve())
    try:
        if (root / dataset_id).exists():
            raise DataError(f"{root / dataset_id}: exists; remove it or choose another --id")
        buffers = []
        for t in dataset:
            n = t.length
            truncations = np.zeros(n - 1, bool)
            truncations[-1] = True
            buffers.append(
                EpisodeBuffer(
                    id=t.index,
                    observations=np.asarray(dataset.states[t.rows], np.float32),
                    actions=np.asarray(dataset.actions[t.rows][:-1], np.int64),
                    rewards=np.asarray(dataset.rewards[t.rows][:-1], np.float64),
                    terminations=np.zeros(n - 1, bool),
                    truncations=truncations,
                )
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # no environment: the data are recorded dialogs
            minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                observation_space=gym.spaces.Box(-np.inf, np.inf, (dataset.states.shape[1],), np.float32),
                action_space=gym.spaces.Discrete(dataset.n_actions),
                algorithm_name="recorded human behaviour",
                author="backchannel",
                description=_description(dataset),
            )
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
    return root / dataset_id


D3RLPY_DATASET_VERSION = "2.1"


def export_d3rlpy(dataset: Dataset, out: str | os.PathLike[str]) -> Path:
    """Write ``dataset`` as a d3rlpy MDPDataset file (``ReplayBuffer.load`` reads it), atomically."""
    try:
        import h5py
    except ImportError as exc:
        raise DataError(f"the d3rlpy export needs h5py ({exc})") from None
    target = Path(out)
    if target.suffix.lower() not in (".h5", ".hdf5"):
        raise DataError(f"{target}: the d3rlpy export is an HDF5 file; name it FILE.h5")
    if not target.parent.is_dir():
        raise DataError(f"{target}: the folder {target.parent} does not exist")
    with atomic_path(target) as tmp, h5py.File(tmp, "w") as h5:
        h5.create_dataset("columns", data=["observations", "actions", "rewards", "terminated"])
        h5.create_dataset("num_episodes", data=len(dataset.trajectories))
        for i, t in enumerate(dataset):
            h5.create_dataset(f"observations_{i}", data=np.asarray(dataset.states[t.rows], np.float32))
            h5.create_dataset(f"actions_{i}", data=np.asarray(dataset.actions[t.rows], np.int64)[:, None])
            h5.create_dataset(f"rewards_{i}", data=np.asarray(dataset.rewards[t.rows], np.float32)[:, None])
            h5.create_dataset(f"terminated_{i}", data=False)
        h5.create_dataset("version", data=D3RLPY_DATASET_VERSION)
    return target
