"""The batch: tuples with the engagement reward, both roles of every dialog, folds, a resumable store.

``build_dataset(corpus, out)`` builds it; ``Dataset(out)`` opens it memory-mapped.
"""

from backchannel.dataset._arrays import ArrayTrajectory, dataset_from_arrays
from backchannel.dataset._build import DatasetConfig, build_dataset, corpus_fingerprint, missing_kinds
from backchannel.dataset._export import export_d3rlpy, export_minari
from backchannel.dataset._info import (
    behavior_return,
    dataset_summary,
    format_dataset_summary,
    kind_shares,
    plot_trajectory,
)
from backchannel.dataset._manifest import CorpusInfo, Counts, Manifest, StateShard
from backchannel.dataset._reward import CE_KINDS, RewardConfig, actions_of, ce_per_step, connection_events, pace
from backchannel.dataset._rows import ShardedRows, take_rows
from backchannel.dataset._store import Dataset, StoreConfig, Trajectory

__all__ = [
    "ArrayTrajectory",
    "CE_KINDS",
    "CorpusInfo",
    "Counts",
    "Dataset",
    "DatasetConfig",
    "Manifest",
    "RewardConfig",
    "ShardedRows",
    "StateShard",
    "StoreConfig",
    "Trajectory",
    "actions_of",
    "behavior_return",
    "build_dataset",
    "ce_per_step",
    "connection_events",
    "corpus_fingerprint",
    "dataset_from_arrays",
    "dataset_summary",
    "export_d3rlpy",
    "export_minari",
    "format_dataset_summary",
    "kind_shares",
    "missing_kinds",
    "pace",
    "plot_trajectory",
    "take_rows",
]
