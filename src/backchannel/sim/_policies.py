"""The simulator's policies: what a policy sees, what it is, and the reference policies of any action set.

A *policy* is called once per step for a batch of rows, ``policy(view) -> (N, K + 1)`` probabilities
over its own actions (none, then its K kinds), and declares ``world_codes`` (K + 1,), the world's
code of each (:data:`backchannel.sim._world.WORLD_CODE`); laughs alone are K = 1. ``view`` carries
the 209-dim observation (when the policy asks for it, ``needs_observation = True``) and, for the
oracles the checks need, the world's hidden state. ``policy.reset(n)`` starts n new dialogs
(recurrent policies clear their memory). A policy that returns P(laugh) (N,) instead, or a plain
function of the observations, is read as the one-kind policy it is by :func:`as_policy`.

The references act through :class:`backchannel.actions.Gate` exactly as a learned policy does:
:class:`Never`, :class:`RandomBouts`, :class:`Oracle` and :class:`RestrictedOracle`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from backchannel.actions import ActionModel, ActionsConfig, Gate, draw
from backchannel.sim._config import SimConfig
from backchannel.sim._world import LAUGH, StepOut

__all__ = [
    "BoutPolicy",
    "CallablePolicy",
    "Never",
    "Oracle",
    "PolicyView",
    "RandomBouts",
    "RestrictedOracle",
    "SimPolicy",
    "as_policy",
    "draw_actions",
]

_LAUGH_CODES = np.array([0, LAUGH], np.int64)


@dataclass
class PolicyView:
    """What a policy may look at this step (rows of a batch)."""

    observation: np.ndarray | None  # (N, 209) float32 state of the user's audio, if asked for
    hidden: StepOut  # the world's last step (oracles only)
    user: np.ndarray  # (N,) int: which person is the user in each row
    t: np.ndarray  # (N,) int: step of each row

    @property
    def agent_laughing(self) -> np.ndarray:
        """(N,) bool: whether the agent laughed at the last step (the action it took)."""
        return np.asarray(self.hidden.laughing[np.arange(len(self.user)), 1 - self.user], bool)

    @property
    def agent_doing(self) -> np.ndarray:
        """(N,) int: the backchannel the agent performed at the last step (``sim._world.WORLD_CODE``, 0 none)."""
        if self.hidden.doing is None:
            return self.agent_laughing.astype(np.int64)
        return np.asarray(self.hidden.doing[np.arange(len(self.user)), 1 - self.user], np.int64)

    @property
    def agent_speaking(self) -> np.ndarray:
        """(N,) bool: whether the agent's voice sounded at the last step."""
        return np.asarray(self.hidden.speaking[np.arange(len(self.user)), 1 - self.user], bool)


class SimPolicy(Protocol):
    """A policy the simulator can run: (N, K + 1) probabilities over its actions, their world codes."""

    needs_observation: bool
    world_codes: np.ndarray
    """(K + 1,) the world's code of each of its actions (0 none)"""

    def reset(self, n: int) -> None: ...

    def __call__(self, view: PolicyView) -> np.ndarray: ...


def draw_actions(policy: SimPolicy, view: PolicyView, u: np.ndarray) -> np.ndarray:
    """The actions (world codes) a policy takes with uniforms ``u`` (:func:`backchannel.actions.draw`)."""
    return np.asarray(np.asarray(policy.world_codes, np.int64)[draw(policy(view), u)])


class CallablePolicy:
    """A laugh policy as a :class:`SimPolicy`: a function ``f(observations (N, 209)) -> P(laugh) (N,)``, or an
    object with ``reset`` and ``needs_observation`` whose calls return P(laugh) (N,)."""

    world_codes = _LAUGH_CODES

    def __init__(self, fn: object) -> None:
        self.fn = fn
        self.wrapped = hasattr(fn, "reset") and hasattr(fn, "needs_observation")
        self.needs_observation = bool(getattr(fn, "needs_observation", True))

    def reset(self, n: int) -> None:
        if self.wrapped:
            self.fn.reset(n)  # type: ignore[attr-defined]

    def __call__(self, view: PolicyView) -> np.ndarray:
        p = self.fn(view) if self.wrapped else self.fn(view.observation)  # type: ignore[operator]
        laugh = np.asarray(p, np.float64).reshape(len(view.user))
        return np.stack([1.0 - laugh, laugh], axis=1)


def as_policy(policy: object) -> SimPolicy | None:
    """``policy`` itself when it is a :class:`SimPolicy`; a laugh policy (P(laugh) per row) or a plain
    callable as the one-kind policy it is (:class:`CallablePolicy`)."""
    if policy is None or all(hasattr(policy, a) for a in ("reset", "needs_observation", "world_codes")):
        return policy  # type: ignore[return-value]
    if callable(policy):
        return CallablePolicy(policy)
    raise TypeError(f"a policy must be callable, found {type(policy).__name__}")


def _laughs(config: SimConfig | None) -> ActionModel:
    """Laughs as the world's recorded persons laugh: its log-normal lengths, its merge gap."""
    c = config or SimConfig()
    return ActionModel(
        ActionsConfig(lengths="lognormal", median_s=c.laugh_median_s, min_gap_s=c.laugh_merge_s), c.step_s
    )


class BoutPolicy:
    """A reference that acts through the gate: subclasses say the onset probabilities (N, K) at ready steps.

    Each call first observes the agent's last action, so the gate knows which bout is under way and for
    how long. ``model`` is the action model (default: the world's laughs).
    """

    needs_observation = False

    def __init__(self, config: SimConfig | None = None, *, model: ActionModel | None = None) -> None:
        self.c = config or SimConfig()
        self.model = model or _laughs(config)
        self.gate = Gate(self.model)
        self.world_codes = self.model.world_codes

    def reset(self, n: int) -> None:
        self.gate.reset(n)

    def onset(self, view: PolicyView) -> np.ndarray:
        raise NotImplementedError

    def __call__(self, view: PolicyView) -> np.ndarray:
        self.gate.observe(self.model.own_codes(view.agent_doing))
        return self.gate.probabilities(np.asarray(self.onset(view), np.float64), view.agent_speaking)


class Never:
    """Never backchannels (not even to end a recorded bout it takes over: no gate). ``model``: its actions."""

    needs_observation = False

    def __init__(self, model: ActionModel | None = None) -> None:
        self.k = model.k if model is not None else 1
        self.world_codes = model.world_codes if model is not None else _LAUGH_CODES

    def reset(self, n: int) -> None:
        self.n = n

    def __call__(self, view: PolicyView) -> np.ndarray:
        out = np.zeros((len(view.user), self.k + 1))
        out[:, 0] = 1.0
        return out


class RandomBouts(BoutPolicy):
    """Bouts at random times, as long as humans make them.

    ``fraction``: one onset rate for every kind such that about that share of steps are in a bout (a
    cycle is a bout of mean length L, the gap G and a geometric wait of mean 1 / (K h): f = L / (L + G +
    1 / (K h)), L and G averaged over the kinds); None: each kind at the data's rate (the model's
    ``base_onset``).
    """

    def __init__(
        self,
        config: SimConfig | None = None,
        *,
        fraction: float | None = 0.015,
        seed: int = 0,
        model: ActionModel | None = None,
    ) -> None:
        super().__init__(config, model=model)
        if fraction is None:
            self.rates = self.model.h0
        else:
            mean = float(np.mean([x.mean for x in self.model.lengths]))
            wait = max(1.0, mean * (1 - fraction) / fraction - float(np.mean(self.model.gaps)))
            self.rates = np.full(self.model.k, 1.0 / wait / self.model.k)

    @property
    def rate(self) -> float:
        """The onset rate per ready step of every kind together."""
        return float(self.rates.sum())

    def onset(self, view: PolicyView) -> np.ndarray:
        return np.broadcast_to(self.rates, (len(view.user), self.model.k)).copy()


class Oracle(BoutPolicy):
    """Sees the user's openings: at a ready step it starts the kind the opening asks for (a laugh in a laugh
    opportunity), if that kind is among its own, with probability ``onset``; ``wrong`` starts the next other
    kind it has instead (a chooser that times well and chooses badly)."""

    def __init__(
        self,
        config: SimConfig | None = None,
        *,
        model: ActionModel | None = None,
        onset: float = 1.0,
        wrong: bool = False,
    ) -> None:
        super().__init__(config, model=model)
        self.strength, self.wrong = onset, wrong

    def onset(self, view: PolicyView) -> np.ndarray:
        hidden = view.hidden
        rows = np.arange(len(view.user))
        wanted = np.where(hidden.opportunity[rows, view.user], LAUGH, 0)
        if hidden.opening is not None:
            wanted = np.where(wanted == 0, hidden.opening[rows, view.user], wanted)
        code = self.model.own_codes(wanted)
        known = np.isin(wanted, self.world_codes[1:])
        if self.wrong:
            code = np.where(wanted > 0, code % self.model.k + 1, 0)
            known = wanted > 0
        choice = np.where(known, code, 0)
        return np.asarray(self.strength * (choice[:, None] == np.arange(1, self.model.k + 1)[None, :]), np.float64)


class RestrictedOracle(BoutPolicy):
    """Sees the humour cue only as far back as a 1-second state window reaches.

    It laughs when the user's turn ends (the opportunity opens) only if the cue was audible in the
    last ``window_s`` of the user's speech at strength ``threshold`` or more — the residue after a
    cue, which is all that a memoryless policy on 1-second states can ever see. Its model must have laughs.
    """

    def __init__(
        self,
        config: SimConfig | None = None,
        *,
        threshold: float = 0.2,
        window_s: float = 1.0,
        model: ActionModel | None = None,
    ) -> None:
        super().__init__(config, model=model)
        self.threshold = threshold
        self.window = self.c.steps(window_s)
        self.laugh = self.model.config.actions.index("laugh")

    def reset(self, n: int) -> None:
        super().reset(n)
        self.history = np.zeros((n, self.window))
        self.was_speaking = np.zeros(n, bool)
        self.pending = np.zeros(n, bool)

    def onset(self, view: PolicyView) -> np.ndarray:
        rows = np.arange(len(view.user))
        cue = view.hidden.cue[rows, view.user]
        speaking = view.hidden.speaking[rows, view.user]
        self.history = np.roll(self.history, -1, axis=1)
        self.history[:, -1] = cue
        turn_ended = self.was_speaking & ~speaking
        self.was_speaking = speaking
        # the decision waits for a ready step: keep it until taken or the user speaks again
        self.pending = (self.pending | (turn_ended & (self.history.max(axis=1) >= self.threshold))) & ~speaking
        go = self.pending & self.gate.ready
        self.pending &= ~go
        out = np.zeros((len(rows), self.model.k))
        out[:, self.laugh] = go
        return out
