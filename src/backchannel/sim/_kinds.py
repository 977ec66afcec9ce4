"""Reference policies of several backchannel kinds for the world of several kinds (oracles, random bouts).

They act through :class:`backchannel.actions.Gate` exactly as a learned policy does and return
(N, K + 1) probabilities over their own codes, with ``world_codes`` (their model's) mapping them to
the world's, so :func:`backchannel.sim._truth.draw_actions` runs them.
"""

from __future__ import annotations

import numpy as np

from backchannel.actions import ActionModel, Gate
from backchannel.sim._world import LAUGH

__all__ = ["KindOracle", "RandomKinds"]


class _GatedKinds:
    needs_observation = False

    def __init__(self, model: ActionModel) -> None:
        self.model = model
        self.gate = Gate(model)
        self.world_codes = model.world_codes

    def reset(self, n: int) -> None:
        self.gate.reset(n)

    def onset(self, view: object) -> np.ndarray:
        raise NotImplementedError

    def __call__(self, view: object) -> np.ndarray:
        self.gate.observe(self.model.own_codes(view.agent_doing))  # type: ignore[attr-defined]
        return self.gate.probabilities(self.onset(view), view.agent_speaking)  # type: ignore[attr-defined]


class RandomKinds(_GatedKinds):
    """Bouts of each kind at the data's rate (the model's ``base_onset``), anywhere."""

    def onset(self, view: object) -> np.ndarray:
        return np.broadcast_to(self.model.h0, (len(view.user), self.model.k)).copy()  # type: ignore[attr-defined]


class KindOracle(_GatedKinds):
    """Sees the user's openings: at a ready step it starts the kind the opening asks for (a laugh in a
    laugh opportunity), if that kind is among its own; ``wrong`` starts the first other kind it has
    instead (a chooser that times well and chooses badly)."""

    def __init__(self, model: ActionModel, *, wrong: bool = False) -> None:
        super().__init__(model)
        self.wrong = wrong

    def onset(self, view: object) -> np.ndarray:
        hidden = view.hidden  # type: ignore[attr-defined]
        rows = np.arange(len(view.user))  # type: ignore[attr-defined]
        user = view.user  # type: ignore[attr-defined]
        wanted = np.where(hidden.opportunity[rows, user], LAUGH, 0)
        if hidden.opening is not None:
            wanted = np.where(wanted == 0, hidden.opening[rows, user], wanted)
        code = self.model.own_codes(wanted)
        known = np.isin(wanted, self.world_codes[1:])
        if self.wrong:
            code = np.where(wanted > 0, code % self.model.k + 1, 0)
            known = wanted > 0
        choice = np.where(known, code, 0)
        return self.model.chosen_onset(choice) * 4.0
