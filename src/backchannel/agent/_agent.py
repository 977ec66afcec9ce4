"""The live agent: the user's audio in, one decision per 25 ms step out, in stream time.

``Agent`` = the streaming features (one row of a :class:`BatchStreamingExtractor`, the same numbers
as the batch features, so streaming equals batch) + the network stepping statefully
(:mod:`backchannel.agent._model`) + the bout action model (:mod:`backchannel.actions`): a laugh
starts only at a ready step (not laughing, the minimum gap passed), with the hazard the policy's
choice gives it, and lasts a human length. It is the policy the simulator's truth deploys
(``NetworkPolicy`` acting on its choice), run on a microphone.

A model of several backchannel kinds (its spec has a ``kind_model``: laugh, nod, head shake, smile,
"mm-hmm") acts by the K-kind gate of :mod:`backchannel.actions` instead, as ``KindNetworkPolicy``
acting deterministically does: among the kinds ready now (no bout under way, that kind's gap passed,
and, for the kinds that need it, the agent listening) the one of largest advantage Q(k) - Q(none)
is chosen where the advantage is positive (``KindChoice("greedy")``), it starts with the onset rate,
and lasts that kind's length. The host says when the agent itself speaks (``agent_speaking``):
nods, head shakes and "mm-hmm" start only while it listens.

The first steps of a stream (before 1 s of history) have no state: their decisions say so
(no Q-values) and never act.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field

import numpy as np
import soxr

from backchannel.actions import _NEVER, ActionModel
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
    action: str = "none"
    """the action performed during this step: "none" or a kind's name ("laugh", "nod", ...)"""
    kind_onset: str | None = None
    """the kind whose bout starts at this step, None where none starts"""
    choice: str = "none"
    """the kind the policy chose at this state ("none": none), before the gate and the onset draw"""
    q: dict[str, float] = field(default_factory=dict)
    """Q(s, a) per action name ("none", then each kind), NaN before the first state"""
    speaking: bool = False
    """the agent itself was speaking at this step (as its host said)"""

    def to_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


class _KindTables:
    """An :class:`~backchannel.actions.ActionModel` as Python scalars for one stream: each kind's gap, speaking
    rule, continuation.

    :meth:`Stream.act` steps the K-kind gate with these (a NumPy call per step would cost more than
    the whole gate); a test checks it against :class:`~backchannel.actions.Gate` draw for draw.
    """

    def __init__(self, model: ActionModel, threshold: float) -> None:
        self.model = model
        self.k = model.k
        self.names = model.kinds.names
        self.gaps = [int(g) for g in model.gaps]
        self.while_speaking = [bool(b) for b in model.speaking_allowed]
        width = max(len(x.pmf) for x in model.lengths)
        self.width = width
        self.continuation: list[list[float]] = [[]]  # by code; code 0 (none) has none
        for x in model.lengths:  # as ActionModel builds its table: each kind's hazard, its last one beyond
            c = [float(v) for v in x.continuation()]
            self.continuation.append(c + [c[-1]] * (width - len(c)))
        self.onset = float(model.config.onset_rate)
        self.margin = _margin(threshold)
        self.laugh = self.names.index("laugh") if "laugh" in self.names else -1
        """the laugh's code (-1: the model has no laugh)"""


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
        self,
        model: AgentModel,
        actions: ActionModel,
        *,
        threshold: float,
        seed: int,
        input_rate: int | None,
        row: int,
        kinds: ActionModel | None = None,
    ) -> None:
        self.model, self.actions, self.threshold, self.seed, self.row = model, actions, threshold, seed, row
        self.kinds = kinds
        """the K-kind action model this stream acts by (None: laughs, by ``actions``)"""
        self._tables = _KindTables(kinds, threshold) if kinds is not None else None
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
        """the agent itself is speaking (told by its host): no laugh starts meanwhile; of several kinds,
        only those the kind model allows while speaking (laughs and smiles by default)"""
        self.reset()

    def reset(self) -> None:
        """A new stream (the owner clears this stream's extractor row and network state)."""
        if self._resampler is not None:
            self._resampler.clear()
        self._pending = np.zeros(0, np.float32)
        self._rng = np.random.default_rng(self.seed)
        self._laughing = False
        self._elapsed = 0  # steps laughed so far in the current laugh (0: not laughing)
        self._silent = _NEVER  # steps since the last laugh ended (of several kinds: since the last bout)
        self._current = 0  # several kinds: the code of the bout under way (0: none)
        self._code = 0  # several kinds: the code acted at the last step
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
        A stream of several kinds steps the K-kind gate instead (:meth:`_act_kinds`).
        """
        if self._tables is not None:
            return self._act_kinds(q, self._tables)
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
        onset = laughing and not self._laughing
        decision = Decision(
            step=self.steps,
            time_s=(self.steps + 1) * self.step_s,
            laughing=laughing,
            onset=onset,
            q_silent=q_silent,
            q_laugh=q_laugh,
            chosen=chosen,
            action="laugh" if laughing else "none",
            kind_onset="laugh" if onset else None,
            choice="laugh" if chosen else "none",
            q={"none": q_silent, "laugh": q_laugh},
            speaking=self.speaking,
        )
        self._laughing = laughing
        self.steps += 1
        return decision

    def _act_kinds(self, q: np.ndarray | None, t: _KindTables) -> Decision:
        """One step of the K-kind gate as :class:`~backchannel.learn._policy.KindNetworkPolicy` steps it, deterministic.

        Observe the code acted at the last step (:meth:`KindGate.observe`); among the kinds ready now
        the one of largest advantage, where it exceeds the margin (``KindChoice.choice``); its onset
        rate, or the bout's continuation (:meth:`ActionModel.probabilities`); one uniform drawn into a
        code by the inverse CDF (:meth:`ActionModel.act`), float for float.
        """
        a, was = self._code, self._current
        if a != 0:
            self._elapsed = self._elapsed + 1 if a == was else 1
            self._silent = 0
        else:
            self._elapsed = 0
            self._silent = 1 if was != 0 else min(self._silent + 1, _NEVER)
        self._current = a
        values: list[float] = [math.nan] * (t.k + 1) if q is None else np.asarray(q, np.float64).tolist()
        choice = 0
        if self._current:  # a bout continues with its kind's hazard
            j = self._current
            x = t.continuation[j][min(self._elapsed, t.width - 1)]
        else:
            if q is not None:
                best, top, none, silent = 0, -math.inf, values[0], self._silent
                for i in range(t.k):  # the first of the largest advantages among the ready kinds, as argmax
                    if silent >= t.gaps[i] and (t.while_speaking[i] or not self.speaking):
                        advantage = values[i + 1] - none
                        if advantage > top:
                            best, top = i + 1, advantage
                if best and top > t.margin:
                    choice = best
            j, x = choice, t.onset if choice else 0.0
        u = self._rng.random()
        code = j if u < x else 0  # the CDF of :func:`~backchannel.actions.draw`: the kinds first, none last
        decision = Decision(
            step=self.steps,
            time_s=(self.steps + 1) * self.step_s,
            laughing=code == t.laugh,
            onset=code == t.laugh and a != code,
            q_silent=values[0],
            q_laugh=values[t.laugh] if t.laugh > 0 else math.nan,
            chosen=choice == t.laugh,
            action=t.names[code],
            kind_onset=t.names[code] if code and code != a else None,
            choice=t.names[choice],
            q=dict(zip(t.names, values)),  # noqa: B905 (the widths are checked when the model loads)
            speaking=self.speaking,
        )
        self._code = code
        self.steps += 1
        return decision


def _actions(model: AgentModel, min_gap_s: float | None) -> ActionModel:
    actions = model.action_model
    if min_gap_s is None:
        return actions
    if not min_gap_s >= 0:
        raise ParameterError(f"min_gap_s={min_gap_s!r} must be >= 0")
    config = dataclasses.replace(actions.config, min_gap_s=float(min_gap_s))
    return ActionModel(config, actions.step_s, actions.lengths, actions.base_onset)


def _kinds(model: AgentModel, min_gap_s: float | None) -> ActionModel | None:
    """The model's K-kind action model (None: laugh-only), every kind's gap replaced by ``min_gap_s`` if given."""
    kinds = model.kind_model
    if kinds is None or min_gap_s is None:
        return kinds
    if not min_gap_s >= 0:
        raise ParameterError(f"min_gap_s={min_gap_s!r} must be >= 0")
    config = dataclasses.replace(kinds.config, min_gap_s=(float(min_gap_s),) * kinds.k)
    return ActionModel(config, kinds.step_s, kinds.lengths, kinds.base_onset)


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
        Of several kinds: act on the best ready kind k where sigmoid(Q(k) - Q(none)) exceeds it
        (0.5: ``KindChoice("greedy")``; 0: wherever a kind is ready).
    input_rate : int, optional
        Hz of the pushed audio (default: the features' rate); other rates are resampled.
    min_gap_s : float, optional
        The minimum gap after a laugh (default: the model's action model); of several kinds, the gap of
        every kind (default: the kind model's).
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
            kinds=_kinds(self.model, min_gap_s),
        )
        self.actions = self.stream.actions
        self.kinds = self.stream.kinds
        """the K-kind action model it acts by, None for a laugh-only model"""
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
        they complete decide as speaking (no laugh of a laugh-only model starts; of several kinds only
        those allowed while speaking).
        """
        self.stream.speaking = bool(agent_speaking)
        out = []
        for step in self.stream.hear(samples):  # one step at a time: the network's state carries through them
            states, ready = self.extractor.push(step[None])
            out.append(self.stream.act(self.model.backend.step(states)[0] if ready[0] else None))
        return out
