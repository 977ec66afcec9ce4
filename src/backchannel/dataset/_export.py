"""The batch in the ecosystem's formats: a Minari dataset (Farama's standard for offline RL data).

Each trajectory becomes one Minari episode: its n states are the n observations, and the n - 1
transitions between them carry the actions and rewards (the last row has no next state: the dialog
ended, a truncation). ``minari.load_dataset`` reads it back with gymnasium spaces
``Box(209)`` / ``Discrete(2)``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from backchannel.dataset._store import Dataset
from backchannel.errors import DataError

__all__ = ["export_minari"]


def export_minari(dataset: Dataset, out: str | os.PathLike[str], *, dataset_id: str = "backchannel/laughs-v0") -> Path:
    """Write ``dataset`` as the Minari dataset ``dataset_id`` under ``out`` (its MINARI_DATASETS_PATH)."""
    try:
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer
    except ImportError as exc:
        raise DataError(f"the Minari export needs minari[hdf5] ({exc}); pip install 'minari[hdf5]'") from None
    root = Path(out)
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
                action_space=gym.spaces.Discrete(2),
                algorithm_name="recorded human behaviour",
                author="backchannel",
                description=f"backchannel dataset {dataset.manifest['config_hash']} of corpus "
                f"{dataset.manifest['corpus']['name']} ({dataset.manifest['corpus_fingerprint']})",
            )
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
    return root / dataset_id
