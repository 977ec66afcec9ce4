"""The live agent: the user's audio in, one decision per 25 ms step out, in stream time.

``Agent`` = the streaming features (one row of a :class:`BatchStreamingExtractor`, the same numbers
as the batch features, so streaming equals batch) + the network stepping statefully
(:mod:`backchannel.agent._model`) + the gate of the model's action model (:mod:`backchannel.actions`),
acting as the simulator's network policy acts when deployed (deterministic, on its own choice): among
the kinds ready now (no bout under way, that kind's gap passed, and, for the kinds not allowed while
speaking, the agent listening) the one of largest advantage Q(k) - Q(none) is chosen where
sigmoid(advantage) exceeds the threshold (0.5: greedy), it starts with the onset rate, and lasts a
human length of that kind. Laughs alone are the one-kind case. The host says when the agent itself
speaks (``agent_speaking``): nods, head shakes and "mm-hmm" start only while it listens.

The first steps of a stream (before 1 s of history) have no state: their decisions say so
(no Q-values) and never act.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import soxr

from backchannel.actions import GATE_START, ActionModel, gate_step
from backchannel.agent._model import AgentModel, load_agent_model
from backchannel.errors import ParameterError
from backchannel.features import BatchStreamingExtractor, check_finite

__all__ = ["Agent", "Decision", "Stream"]


@dataclass(frozen=True)
class Decision:
    """What the agent does during one 25 ms step of the stream."""

    step: int
    """index of the step from the start of the stream (0-based)"""
    time_s: float
    """stream time at the step's end"""
    action: str
    """the action performed during this step: "none" or a kind's name ("laugh", "nod", ...)"""
    kind_onset: str | None
    """the kind whose bout starts at this step, None where none starts"""
    choice: str
    """the kind the policy chose at this state among those ready ("none": none), before the onset draw"""
    q: dict[str, float]
    """Q(s, a) per action name ("none", then each kind), NaN before the first state"""
    speaking: bool = False
    """the agent itself was speaking at this step (as its host said)"""

    @property
    def laughing(self) -> bool:
        """The agent laughs during this step."""
        return self.action == "laugh"

    @property
    def onset(self) -> bool:
        """A laugh starts at this step."""
        return self.kind_onset == "laugh"

    @property
    def chosen(self) -> bool:
        """The policy chose to laugh at this state (it starts only at a ready step, with the onset hazard)."""
        return self.choice == "laugh"

    @property
    def q_silent(self) -> float:
        """Q(s, none), NaN before the first state."""
        return self.q["none"]

    @property
    def q_laugh(self) -> float:
        """Q(s, laugh), NaN before the first state or for a model without laughs."""
        return self.q.get("laugh", math.nan)

    def to_dict(self) -> dict[str, object]:
        fields = ("laughing", "onset", "chosen", "q_silent", "q_laugh")
        return dataclasses.asdict(self) | {name: getattr(self, name) for name in fields}


class StepDecision(NamedTuple):
    """One step's decision as plain values (:meth:`Stream.step`): what a server formats without a
    :class:`Decision` record."""

    step: int
    time_s: float
    code: int
    """the action performed (0: none, else the kind's index in the names)"""
    onset: bool
    """its bout starts at this step"""
    choice: int
    """the code the policy chose among the ready kinds (0: none)"""
    q: list[float]
    """Q(s, a) per action, NaN before the first state"""


_DRAWS = 256
"""uniforms drawn at once per stream (a generator's block of n draws is its next n single draws)"""


_PCM_SCALE = np.float32(1.0 / 32768.0)


def _from_pcm(pcm: bytes | bytearray | memoryview) -> np.ndarray:
    """16-bit little-endian PCM as float32 in [-1, 1), as :meth:`Stream.hear` scales it."""
    return np.asarray(np.multiply(np.frombuffer(pcm, "<i2"), _PCM_SCALE, dtype=np.float32))  # exact: a power of 2


def _margin(threshold: float) -> float:
    """The advantage Q(k) - Q(none) a kind must exceed: sigmoid(A) > threshold, so 0 at 0.5 (greedy)."""
    if threshold <= 0:
        return -math.inf
    if threshold >= 1:
        return math.inf
    return math.log(threshold / (1 - threshold))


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
        self.names = actions.names
        tables = (actions.gaps, actions.speaking_allowed, actions.continuations)
        self._gate = (*(t.tolist() for t in tables), float(actions.config.onset_rate))
        self._margin = _margin(threshold)
        self._none = [math.nan] * (actions.k + 1)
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
        self.speaking = False
        """the agent itself is speaking (told by its host): only the kinds its action model allows while
        speaking may start (laughs and smiles by default)"""
        self.reset()

    def reset(self) -> None:
        """A new stream (the owner clears this stream's extractor row and network state)."""
        if self._resampler is not None:
            self._resampler.clear()
        self._pending = np.zeros(0, np.float32)
        self._pcm = bytearray()  # PCM bytes of an unfinished step (hear_pcm)
        self._rng = np.random.default_rng(self.seed)
        self._draws: list[float] = []  # drawn ahead in blocks: the same numbers as one draw a step
        self._state = GATE_START
        self._code = 0  # the code acted at the last step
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
        if self._pcm:  # the rest of an unfinished step that hear_pcm kept
            x = np.concatenate([_from_pcm(self._pcm), x])
            self._pcm.clear()
        buf = np.concatenate([self._pending, x]) if self._pending.size else x
        k = len(buf) // self.hop
        self._pending = buf[k * self.hop :].copy()
        return buf[: k * self.hop].reshape(k, self.hop)

    def hear_pcm(self, data: bytes) -> np.ndarray:
        """:meth:`hear` for 16-bit little-endian PCM bytes, as a server receives them: the same steps,
        with the bytes of an unfinished step kept as they came (no array made for a frame that
        completes none)."""
        if self._resampler is not None or self._pending.size:
            return self.hear(np.frombuffer(data, "<i2"))
        pcm = self._pcm
        pcm += data
        k = len(pcm) // (2 * self.hop)
        if not k:
            return np.zeros((0, self.hop), np.float32)
        whole = _from_pcm(memoryview(pcm)[: 2 * k * self.hop])
        del pcm[: 2 * k * self.hop]
        return whole.reshape(k, self.hop)

    def act(self, q: np.ndarray | None) -> Decision:
        """The decision of the next step, given its Q-values (None: no state yet): one step of the gate,
        :func:`backchannel.actions.gate_step`, with one uniform drawn."""
        d, names = self.step(q), self.names
        return Decision(
            step=d.step,
            time_s=d.time_s,
            action=names[d.code],
            kind_onset=names[d.code] if d.onset else None,
            choice=names[d.choice],
            q=dict(zip(names, d.q)),  # noqa: B905 (the widths are checked when the model loads)
            speaking=self.speaking,
        )

    def step(self, q: np.ndarray | None) -> StepDecision:
        """:meth:`act` as plain values, for a server that formats them itself."""
        values = self._none if q is None else np.asarray(q).tolist()
        taken = self._code
        if not self._draws:
            self._draws = self._rng.random(_DRAWS).tolist()[::-1]
        self._state, choice, code = gate_step(
            self._state, taken, values, self.speaking, self._margin, self._draws.pop(), *self._gate
        )
        self._code = code
        step = self.steps
        self.steps += 1
        return StepDecision(step, (step + 1) * self.step_s, code, bool(code and code != taken), choice, values)


def _actions(model: AgentModel, min_gap_s: float | None) -> ActionModel:
    """The model's action model, every kind's minimum gap replaced by ``min_gap_s`` if given."""
    actions = model.actions
    if min_gap_s is None:
        return actions
    if not min_gap_s >= 0:
        raise ParameterError(f"min_gap_s={min_gap_s!r} must be >= 0")
    return actions.with_min_gap(float(min_gap_s))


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
        Act on the best ready kind k where sigmoid(Q(k) - Q(none)) exceeds this (default 0.5: the greedy
        policy; 0: wherever a kind is ready); for laughs, softmax(Q)[laugh]. A laugh-rate policy's
        threshold is in its evaluation's ``results.json`` (``policies.rate-F.threshold``).
    input_rate : int, optional
        Hz of the pushed audio (default: the features' rate); other rates are resampled.
    min_gap_s : float, optional
        The minimum gap after a bout, for every kind (default: the model's action model's).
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
        """the action model it acts by (laughs: one kind)"""
        self.action_names = self.model.action_names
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

    def push(self, samples: np.ndarray, agent_speaking: bool = False) -> list[Decision]:
        """Feed audio of any length; the decisions of the steps it completed, in order.

        ``samples``: mono float audio in [-1, 1] or 16-bit PCM (``int16``) at ``input_rate``.
        ``agent_speaking``: the agent itself speaks during these samples (its host knows): the steps
        they complete decide as speaking (only the kinds the action model allows while speaking start).
        """
        self.stream.speaking = bool(agent_speaking)
        out = []
        for step in self.stream.hear(samples):  # one step at a time: the network's state carries through them
            states, ready = self.extractor.push(step[None])
            out.append(self.stream.act(self.model.backend.step(states)[0] if ready[0] else None))
        return out
