"""The live agent: the user's audio in, one decision per 25 ms step out, in stream time.

``Agent`` = the streaming extractor (the same code as the batch features, so streaming equals batch)
+ the network stepping statefully (:mod:`backchannel.agent._model`) + the bout action model
(:mod:`backchannel.actions`): a laugh starts only at a ready step (not laughing, the minimum gap
passed), with the hazard the policy's choice gives it, and lasts a human length. It is the policy
the simulator's truth deploys (``NetworkPolicy`` acting on its choice), run on a microphone.

The first steps of a stream (before 1 s of history) have no state: their decisions say so
(``ready_state`` False, no Q-values) and never laugh.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from backchannel.actions import ActionModel, BoutGate
from backchannel.agent._model import AgentModel, load_agent_model
from backchannel.errors import ParameterError
from backchannel.features import StreamingExtractor
from backchannel.learn import laugh_scores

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
    """One listener's state: its extractor, its gate, its draws, its row of the shared network backend.

    The network itself is stepped by whoever owns the backend (:class:`Agent` for one stream, the
    server for many at once): :meth:`hear` turns audio into the states of the steps it completed,
    :meth:`act` turns one step's Q-values (or None before the first state) into a decision.
    """

    def __init__(
        self, model: AgentModel, actions: ActionModel, *, threshold: float, seed: int, input_rate: int | None, row: int
    ) -> None:
        self.model, self.actions, self.threshold, self.seed, self.row = model, actions, threshold, seed, row
        self.extractor = StreamingExtractor(model.features, input_rate=input_rate)
        self.step_s = model.features.hop_length / model.features.sample_rate
        self.speaking = False
        """the agent itself is speaking (told by the client): no laugh starts meanwhile"""
        self.reset()

    def reset(self) -> None:
        self.extractor.reset()
        self.gate = BoutGate(self.actions)
        self.gate.reset(1)
        self._rng = np.random.default_rng(self.seed)
        self._laughing = False
        self.steps = 0

    def hear(self, samples: np.ndarray) -> tuple[int, np.ndarray]:
        """Push audio (float in [-1, 1] or int16 PCM); (steps completed without a state, states of the others)."""
        x = np.asarray(samples)
        if x.dtype == np.int16:
            x = x.astype(np.float32) / 32768.0
        before = self.extractor.steps
        states = self.extractor.push(x)
        return self.extractor.steps - before - len(states), states

    def act(self, q: np.ndarray | None) -> Decision:
        """The decision of the next step, given its Q-values (None: no state yet)."""
        chosen = q is not None and not self.speaking and bool(laugh_scores(np.asarray(q)[None])[0] > self.threshold)
        self.gate.observe(np.array([self._laughing]))
        onset = self.actions.chosen_onset(np.array([chosen]))
        p = float(self.gate.laugh_probability(onset)[0])
        laughing = bool(self._rng.random() < p)
        decision = Decision(
            step=self.steps,
            time_s=(self.steps + 1) * self.step_s,
            laughing=laughing,
            onset=laughing and not self._laughing,
            q_silent=float(q[0]) if q is not None else float("nan"),
            q_laugh=float(q[1]) if q is not None else float("nan"),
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
        self.stream.reset()

    @property
    def steps(self) -> int:
        return self.stream.steps

    def push(self, samples: np.ndarray) -> list[Decision]:
        """Feed audio of any length; the decisions of the steps it completed, in order.

        ``samples``: mono float audio in [-1, 1] or 16-bit PCM (``int16``) at ``input_rate``.
        """
        stateless, states = self.stream.hear(samples)
        out = [self.stream.act(None) for _ in range(stateless)]
        for i in range(len(states)):  # consecutive steps of this one stream: the state carries from each to the next
            out.append(self.stream.act(self.model.backend.step(states[i : i + 1])[0]))
        return out
