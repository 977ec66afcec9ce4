"""Target policies from a trained network: greedy, and laugh-rate policies that laugh a chosen fraction of steps.

The importance weights of off-policy evaluation need probabilities, so, as in the paper, every
deterministic choice gets probability 0.95 and the other action 0.05. A network's *laugh score* is
softmax(Q)[laugh] = sigmoid(Q(s, laugh) - Q(s, silent)) (for the supervised baseline the same formula
gives its predicted probability). The greedy policy laughs where the score exceeds 0.5; a rate
policy laughs where the score reaches the quantile that makes ``fraction`` of the evaluation steps
laugh (the paper's Q-learners laugh far more often than the 1.5 % of the data, which is why the
rate is controlled).

Recurrent networks run **statefully over each whole dialog** from a zero state, one step at a time
in effect: the way the real-time agent runs them (``docs/learning.md`` gives the experiment that
chose this over windows of L).

Under the default ``bout`` action model (:mod:`backchannel.actions`) the same choice decides laugh
*onsets* at ready steps only, mixed with random bouts at the data's rate; a rate policy's threshold
then makes the onset rate at ready steps the one that laughs ``fraction`` of the time with the
data's laugh lengths and the gap. :class:`NetworkPolicy` and :class:`GatedPolicy` are those policies
as the simulator runs them, through the same gate.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from backchannel.actions import ActionModel, Gate
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import ParameterError
from backchannel.learn import NetworkPolicy, QNetwork, TargetPolicy, laugh_scores

__all__ = [
    "DEFAULT_FRACTIONS",
    "GatedPolicy",
    "NetworkPolicy",
    "ReferenceOnset",
    "onset_fraction",
    "TargetPolicy",
    "laugh_scores",
    "q_values",
    "target_policies",
]

DEFAULT_FRACTIONS = (0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.2, 0.3, 0.5)
"""the laugh-rate sweep: from a third of the data's rate to half of all steps"""


@torch.no_grad()
def q_values(net: QNetwork, dataset: Dataset, trajectories: Sequence[Trajectory]) -> np.ndarray:
    """Q (N, 2) at every row of ``trajectories`` (concatenated in order); recurrent nets statefully per dialog."""
    device = net.mean.device
    out = []
    for t in trajectories:
        x = torch.from_numpy(np.array(dataset.states[t.rows], np.float32)).to(device)
        q = net(x[None])[0][0] if net.recurrent else net(x)[0]
        out.append(q.cpu().numpy().astype(np.float64))
    return np.concatenate(out) if out else np.zeros((0, 2))


def onset_fraction(fraction: float, model: ActionModel) -> float:
    """The share of ready steps that must start a laugh for ``fraction`` of all steps to laugh (bout model).

    A cycle is a laugh (mean length L), the gap G and a wait of mean 1 / h: f = L / (L + G + 1 / h).
    """
    mean = model.laugh_lengths.mean
    wait = mean * (1 - fraction) / fraction - model.gap
    return float(min(1.0, 1.0 / max(wait, 1.0)))


def target_policies(
    scores: np.ndarray,
    *,
    fractions: Sequence[float] = DEFAULT_FRACTIONS,
    confidence: float = 0.95,
    model: ActionModel | None = None,
    ready: np.ndarray | None = None,
) -> list[TargetPolicy]:
    """The greedy policy and one rate policy per fraction, thresholds set on these evaluation ``scores``.

    With a ``bout`` ``model`` and the ``ready`` mask of the logged rows, a rate policy's threshold is set
    on the ready rows' scores so that :func:`onset_fraction` of them are chosen.
    """
    if len(scores) == 0:
        raise ParameterError("no evaluation steps to set the laugh-rate thresholds on")
    for f in fractions:
        if not 0 < f < 1:
            raise ParameterError(f"laugh fraction {f!r} must be in (0, 1)")
    policies = [TargetPolicy("greedy", "greedy", 0.5, float(np.mean(scores > 0.5)), confidence)]
    bout = model is not None and model.config.kind == "bout" and ready is not None and bool(np.any(ready))
    pool = scores[np.asarray(ready, bool)] if bout else scores
    ordered = np.sort(pool)[::-1]
    for f in fractions:
        # chosen ready steps start a laugh with probability lambda
        share = min(1.0, onset_fraction(f, model) / model.config.onset_rate) if bout and model is not None else f
        k = max(1, int(round(share * len(pool))))
        threshold = float(ordered[k - 1])
        policies.append(TargetPolicy(f"rate-{f:g}", "rate", threshold, float(f), confidence))
    return policies


class ReferenceOnset:
    """The onset probability of a reference policy at ready steps (picklable, for the truth's processes).

    ``never``: exploration alone; ``random``: the data's onset rate; ``oracle``: the target mixture on
    the user's open opportunities (which only the simulator's hidden state shows).
    """

    def __init__(self, model: ActionModel, kind: str) -> None:
        if kind not in ("never", "random", "oracle"):
            raise ParameterError(f"ReferenceOnset kind={kind!r} must be never|random|oracle")
        self.model, self.kind = model, kind

    def __call__(self, view: object) -> np.ndarray:
        user = view.user  # type: ignore[attr-defined]
        if self.kind == "never":
            return self.model.target_onset(np.zeros(len(user)))
        if self.kind == "random":
            return np.full(len(user), self.model.base_onset)
        return self.model.target_onset(view.hidden.opportunity[np.arange(len(user)), user])  # type: ignore[attr-defined]


class GatedPolicy:
    """A reference policy under the bout model: ``onset(view) -> P(onset)`` at ready steps, through the gate.

    The oracle (``onset`` = the target mixture on the user's open opportunities), random bouts and
    never laughing are these, so that they act in the simulator exactly as they are evaluated.
    """

    needs_observation = False

    def __init__(self, model: ActionModel, onset: object) -> None:
        self.model, self.onset = model, onset
        self.gate = Gate(model)

    def reset(self, n: int) -> None:
        self.gate.reset(n)

    def __call__(self, view: object) -> np.ndarray:
        self.gate.observe(view.agent_laughing)  # type: ignore[attr-defined]
        return self.gate.laugh_probability(np.asarray(self.onset(view), np.float64))  # type: ignore[operator]
