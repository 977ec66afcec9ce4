"""The live agent: the user's audio in, one decision per 25 ms step out, in stream time.

``Agent`` = the streaming features (one row of a :class:`BatchStreamingExtractor`, the same numbers
as the batch features, so streaming equals batch) + the network stepping statefully
(:mod:`backchannel.agent._model`) + the bout action model (:mod:`backchannel.actions`): a laugh
starts only at a ready step (not laughing, the minimum gap passed), with the hazard the policy's
choice gives it, and lasts a human length. It is the policy the simulator's truth deploys
(``NetworkPolicy`` acting on its choice), run on a microphone.

The first steps of a stream (before 1 s of history) have no state: their decisions say so
(no Q-values) and never laugh.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import numpy as np
import soxr

from backchannel.actions import _NEVER, ActionModel
from backchannel.agent._model import AgentModel, load_agent_model
from backchannel.errors import ParameterError
from backchannel.features._audio import check_finite
from backchannel.features._batch import BatchStreamingExtractor

__all__ = ["Agent", "Decision", "Stream"]


@dataclass(frozen=True)
class Decision:
    """What the agent does during one 25 ms step of the stream."""

    step: int
    """index of the step from the start of the stream (0-based)"""
    time_s: float
    """stream time at the step's end"""
    laughing: bool
    """the agent laughs during this step"""
    onset: bool
    """a laugh starts at this step"""
    q_silent: float
    """Q(s, silent), NaN before the first state"""
    q_laugh: float
    """Q(s, laugh), NaN before the first state"""
    chosen: bool
    """the policy chose to laugh at this state (it starts only at a ready step, with the onset hazard)"""

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


class Stream:
    """One listener's state: its audio buffer (and resampler), its gate, its draws, its row of the shared state.

    Extraction and the network are stepped by whoever owns them (:class:`Agent` for one stream, the
    server's batcher for many at once, as rows of one :class:`BatchStreamingExtractor` and one network
    backend): :meth:`hear` turns audio into the whole 25 ms steps it completed, :meth:`act` turns one
    step's Q-values (or None before the first state) into a decision.
    """

    def __init__(
        self, model: AgentModel, actions: ActionModel, *, threshold: float, seed: int, input_rate: int | None, row: int
    ) -> None:
        self.model, self.actions, self.threshold, self.seed, self.row = model, actions, threshold, seed, row
        c = model.features
        rate = input_rate or c.sample_rate
        if rate <= 0:
            raise ParameterError(f"input_rate={input_rate} must be > 0")
        self.input_rate = rate
        self._resampler = (
            None
            if rate == c.sample_rate
            else soxr.ResampleStream(rate, c.sample_rate, 1, dtype="float32", quality="HQ")
        )
        self.hop = c.hop_length
        self.step_s = c.hop_length / c.sample_rate
        self._gap = actions.gap
        self._max_steps = actions.max_steps
        self._continuation = [float(p) for p in actions.continuation]
        self._onset = float(actions.config.onset_rate)
        self.speaking = False
        """the agent itself is speaking (told by the client): no laugh starts meanwhile"""
        self.reset()

    def reset(self) -> None:
        """A new stream (the owner clears this stream's extractor row and network state)."""
        if self._resampler is not None:
            self._resampler.clear()
        self._pending = np.zeros(0, np.float32)
        self._rng = np.random.default_rng(self.seed)
        self._laughing = False
        self._elapsed = 0  # steps laughed so far in the current laugh (0: not laughing)
        self._silent = _NEVER  # steps since the last laugh ended
        self.steps = 0

    def hear(self, samples: np.ndarray) -> np.ndarray:
        """Push audio (float in [-1, 1] or int16 PCM, at ``input_rate``); the whole steps it completed.

        Returns (k, hop_length) float32 samples at the features' rate, one row per completed step;
        the remainder waits for the next call.
        """
        x = np.asarray(samples)
        if x.ndim != 1:
            raise ParameterError(f"samples must be 1-D mono, found shape {x.shape}")
        if x.dtype == np.int16:  # PCM: finite by construction
            x = x.astype(np.float32) / np.float32(32768.0)
        else:
            x = x.astype(np.float32, copy=False)
            check_finite(x, sample_rate=self.input_rate, where="stream")
        if self._resampler is not None:
            x = self._resampler.resample_chunk(x)
        buf = np.concatenate([self._pending, x]) if self._pending.size else x
        k = len(buf) // self.hop
        self._pending = buf[k * self.hop :].copy()
        return buf[: k * self.hop].reshape(k, self.hop)

    def act(self, q: np.ndarray | None) -> Decision:
        """The decision of the next step, given its Q-values (None: no state yet).

        The bout model of :class:`~backchannel.actions.BoutGate`, stepped as scalars for one stream: a
        laugh continues with the lengths' continuation probability, and starts only at a ready step
        (not laughing, the minimum gap passed) with the onset rate where the policy chooses to laugh.
        """
        if q is None:
            chosen, q_silent, q_laugh = False, math.nan, math.nan
        else:
            q_silent, q_laugh = float(q[0]), float(q[1])
            score = 0.5 * (1.0 + math.tanh(0.5 * (q_laugh - q_silent)))  # softmax(Q)[laugh], as laugh_scores
            chosen = not self.speaking and score > self.threshold
        if self._laughing:
            self._elapsed, self._silent = self._elapsed + 1, 0
        else:
            self._elapsed, self._silent = 0, min(self._silent + 1, _NEVER)
        if self._elapsed > 0:
            p = self._continuation[min(self._elapsed, self._max_steps)]
        elif self._silent >= self._gap:
            p = self._onset if chosen else 0.0
        else:
            p = 0.0
        laughing = bool(self._rng.random() < p)
        decision = Decision(
            step=self.steps,
            time_s=(self.steps + 1) * self.step_s,
            laughing=laughing,
            onset=laughing and not self._laughing,
            q_silent=q_silent,
            q_laugh=q_laugh,
            chosen=chosen,
        )
        self._laughing = laughing
        self.steps += 1
        return decision


def _actions(model: AgentModel, min_gap_s: float | None) -> ActionModel:
    actions = model.action_model
    if min_gap_s is None:
        return actions
    if not min_gap_s >= 0:
        raise ParameterError(f"min_gap_s={min_gap_s!r} must be >= 0")
    config = dataclasses.replace(actions.config, min_gap_s=float(min_gap_s))
    return ActionModel(config, actions.step_s, actions.laugh_lengths, actions.base_onset)


def _threshold(threshold: float) -> float:
    if not 0 <= threshold <= 1:
        raise ParameterError(f"threshold={threshold!r} must be in [0, 1] (a laugh score)")
    return float(threshold)


class Agent:
    """A learned backchannel policy listening to one stream of the user's audio.

    Parameters
    ----------
    model : AgentModel | path
        A RUN folder, a model folder or an exported ``.onnx`` file (:func:`load_agent_model`).
    threshold : float, optional
        Laugh where softmax(Q)[laugh] exceeds this (default 0.5: the greedy policy). A laugh-rate
        policy's threshold is in its evaluation's ``results.json`` (``policies.rate-F.threshold``).
    input_rate : int, optional
        Hz of the pushed audio (default: the features' rate); other rates are resampled.
    min_gap_s : float, optional
        The minimum gap after a laugh (default: the model's action model).
    seed : int
        Seed of the onset and length draws (a stream replayed with the same seed acts the same).
    backend : str
        ``auto``, ``torch`` or ``onnx`` (see :func:`load_agent_model`).
    """

    def __init__(
        self,
        model: AgentModel | str | os.PathLike[str],
        *,
        threshold: float = 0.5,
        input_rate: int | None = None,
        min_gap_s: float | None = None,
        seed: int = 0,
        backend: str = "auto",
    ) -> None:
        self.model = model if isinstance(model, AgentModel) else load_agent_model(model, backend=backend)
        self.stream = Stream(
            self.model,
            _actions(self.model, min_gap_s),
            threshold=_threshold(threshold),
            seed=seed,
            input_rate=input_rate,
            row=0,
        )
        self.actions = self.stream.actions
        self.step_s = self.stream.step_s
        self.reset()

    def reset(self) -> None:
        """A new stream: features, network state, gate and random draws start again."""
        self.model.backend.reset(1)
        self.extractor = BatchStreamingExtractor(self.model.features, 1)
        self.stream.reset()

    @property
    def steps(self) -> int:
        return self.stream.steps

    def push(self, samples: np.ndarray) -> list[Decision]:
        """Feed audio of any length; the decisions of the steps it completed, in order.

        ``samples``: mono float audio in [-1, 1] or 16-bit PCM (``int16``) at ``input_rate``.
        """
        out = []
        for step in self.stream.hear(samples):  # one step at a time: the network's state carries through them
            states, ready = self.extractor.push(step[None])
            out.append(self.stream.act(self.model.backend.step(states)[0] if ready[0] else None))
        return out
