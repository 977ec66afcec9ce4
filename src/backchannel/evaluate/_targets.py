"""The reference policies beside the learned ones: never, random bouts, and (simulated corpus) the oracle.

Each is a :class:`Reference`: its name, pi(a | h_t) at the logged test rows (what the estimators see;
None: replayed by the truth only) and a factory of the simulator policy that acts as it is evaluated
(:class:`ReferencePolicy`, through the same gate). A new reference is one more entry of that list.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from backchannel.actions import ACTION_KINDS, ActionModel
from backchannel.errors import ParameterError
from backchannel.sim import BoutPolicy, PolicyView

__all__ = ["Reference", "ReferencePolicy"]

_LAUGH = ACTION_KINDS.index("laugh") + 1


class ReferencePolicy(BoutPolicy):
    """A reference policy acting through the gate (a SimPolicy, picklable for the truth's processes), so that
    it acts in the simulator exactly as it is evaluated; its onset probabilities (N, K) at ready steps are

    ``never``: exploration alone; ``random``: the data's onset rates; ``oracle``: the target mixture on the
    kind the user's open opportunity asks for (a laugh, or the opening's kind; only the simulator's hidden
    state shows them).
    """

    def __init__(self, model: ActionModel, kind: str) -> None:
        if kind not in ("never", "random", "oracle"):
            raise ParameterError(f"ReferencePolicy kind={kind!r} must be never|random|oracle")
        super().__init__(model=model)
        self.kind = kind

    def onset(self, view: PolicyView) -> np.ndarray:
        user = view.user
        n, model = len(user), self.model
        if self.kind == "never":
            return model.target_onset(np.zeros(n, np.int64))
        if self.kind == "random":
            return np.broadcast_to(model.h0, (n, model.k)).copy()
        hidden = view.hidden
        rows = np.arange(n)
        wanted = np.where(hidden.opportunity[rows, user], _LAUGH, 0)
        if hidden.opening is not None:
            wanted = np.where(wanted == 0, hidden.opening[rows, user], wanted)
        return model.target_onset(model.own_codes(wanted))


@dataclass(frozen=True)
class Reference:
    """A reference policy: pi (N, K + 1) at the test rows (None: truth only), and its simulator policy."""

    name: str
    pi: np.ndarray | None
    onset: np.ndarray | None
    """(N, K) its onset probabilities at the test rows (how often it would act)"""
    sim_policy: Callable[[bool], object]
    """``deterministic -> SimPolicy`` (a reference acts the same either way)"""
    digest: str = ""
    """what its decisions depend on beyond its name (a fitted reference's weights): the truth cache's key"""
