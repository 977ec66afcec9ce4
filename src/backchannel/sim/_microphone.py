"""The user's microphone in the simulated world: what a policy hears, through the model's own ears.

Each step the microphone renders both persons' voices of its rows (:mod:`backchannel.sim._render`),
mixes a little of the partner into each channel (the crosstalk), and streams the user's channel
through one :class:`~backchannel.features.BatchStreamingExtractor` of the given feature config. The
Gymnasium environment and both ground truths hear the world through it, so a policy trained on a
dataset with other ``[features]`` is replayed on the states it was trained on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from backchannel.config import FeatureConfig
from backchannel.errors import ParameterError
from backchannel.features import BatchStreamingExtractor, StreamState
from backchannel.sim._config import SimConfig
from backchannel.sim._corpus import mix, render_steps
from backchannel.sim._render import RenderState
from backchannel.sim._world import PersonParams, StepOut

__all__ = ["MicrophoneSnapshot", "UserMicrophone", "check_ears", "voices_of"]


def check_ears(config: SimConfig, features: FeatureConfig) -> None:
    """A ParameterError unless ``features`` hear the simulator's steps (its sample rate, one hop a step)."""
    if features.hop_length != config.hop or features.sample_rate != config.sample_rate:
        raise ParameterError(
            f"FeatureConfig(sample_rate={features.sample_rate}, hop_length={features.hop_length}) must hear the "
            f"simulator's steps: sample_rate={config.sample_rate}, hop_length={config.hop}"
        )


def voices_of(persons: Sequence[tuple[PersonParams, PersonParams]]) -> np.ndarray:
    """(N, 2, 4) the voices (f0 and three formants) of each row's two persons, as the renderer takes them."""
    return np.array([[[p.f0, *p.formants] for p in pair] for pair in persons])


@dataclass(frozen=True)
class MicrophoneSnapshot:
    """One row of a microphone between two steps: its voices' render memory and its feature stream."""

    render: RenderState
    stream: StreamState
    user: int


class UserMicrophone:
    """N rows, each the microphone of one dialog's user (``users[r]``: person 0 or 1 of row r).

    ``hear(out)`` renders the step ``out`` of the rows' world, and returns the (N, state width) states
    of the user's channel and the mask of rows with 1 s of history (the others' rows are 0).
    """

    def __init__(
        self, config: SimConfig, render: RenderState, users: np.ndarray, extractor: BatchStreamingExtractor
    ) -> None:
        check_ears(config, extractor.config)
        self.config = config
        self.render = render
        self.users = np.asarray(users, np.int64)
        self.extractor = extractor
        self.last = np.zeros((len(self.users), config.hop), np.float32)
        """(N, hop) the user channel's samples of the last step heard"""

    @classmethod
    def fresh(
        cls,
        config: SimConfig,
        persons: Sequence[tuple[PersonParams, PersonParams]],
        seeds: np.ndarray,
        users: np.ndarray | int,
        features: FeatureConfig | None = None,
    ) -> UserMicrophone:
        """Microphones from the start of their dialogs: each row's two persons, their (N, 2) render seeds."""
        n = len(persons)
        return cls(
            config,
            RenderState(voices_of(persons), seeds),
            np.broadcast_to(np.asarray(users, np.int64), (n,)),
            BatchStreamingExtractor(features or FeatureConfig(), n),
        )

    @classmethod
    def resume(
        cls, config: SimConfig, snapshots: Sequence[MicrophoneSnapshot], features: FeatureConfig
    ) -> UserMicrophone:
        """Microphones that go on from ``snapshots`` (of microphones with these ``features``), one row each."""
        one = [np.array([0])] * len(snapshots)
        return cls(
            config,
            RenderState.concat([s.render for s in snapshots], one),
            np.array([s.user for s in snapshots], np.int64),
            BatchStreamingExtractor.from_states([s.stream for s in snapshots], features),
        )

    @property
    def features(self) -> FeatureConfig:
        """The feature config the microphone hears with."""
        return self.extractor.config

    @property
    def width(self) -> int:
        """The state width (209 for the default features)."""
        return self.features.n_state_features

    def hear(self, out: StepOut) -> tuple[np.ndarray, np.ndarray]:
        """One step of every row (``out``: the world's step of these rows): (states (N, width), ready (N,))."""
        both = mix(render_steps(self.render, [out], self.config), self.config.crosstalk)
        self.last = both[np.arange(len(self.users)), self.users]
        states, ready = self.extractor.push(self.last)
        return states, ready

    def snapshot(self, row: int) -> MicrophoneSnapshot:
        """Row ``row`` as it stands (copies): :meth:`resume` goes on from it."""
        return MicrophoneSnapshot(
            RenderState.concat([self.render], [np.array([row])]), self.extractor.state(row), int(self.users[row])
        )

    def fork(self, parents: np.ndarray) -> None:
        """Append one row per entry of ``parents``, a copy of that row's microphone (see ``World.fork``)."""
        parents = np.asarray(parents, np.int64)
        self.render.fork(parents)
        self.extractor.fork(parents)
        self.users = np.concatenate([self.users, self.users[parents]])
        self.last = np.concatenate([self.last, self.last[parents]])
