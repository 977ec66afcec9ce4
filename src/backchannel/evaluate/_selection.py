"""One recommended policy per evaluation, chosen by off-policy evaluation alone; then scored by the truth.

The candidates are the learned policies (every run's greedy and rate policies, not the references)
whose headline estimate is supported (enough effective windows, no few windows carrying the weight).
The pick has the highest lower end of the bootstrap interval, the lower of two: per-decision importance
sampling's and causal WIS's (the headline and the other of the two, where the evaluation ran it). A
policy is recommended for what the data can vouch for, not for a high estimate with a wide interval,
and only for what two estimators with different failures vouch for: causal WIS is self-normalised, so an
estimated pi_b that under-predicts the logged onsets somewhere inflates the policies that act there;
per-decision IS is not normalised (unbiased where pi_b is right) and pays in variance instead. In the full ``reproduce``
of the built-in corpus causal WIS's lower end alone picked a DQN policy on one fold of five (true gain
-0.33, regret 391 %); the lower of the two picked within 12 % of the best candidate on every fold
(``docs/learning.md``). Without intervals (``--bootstrap 0``) the estimates themselves decide.

Where the simulated world replayed the candidates on the same windows, the truth says how good the
choice was: the pick's paired gain over the recorded behaviour with a 95 % interval, and its regret
against the best candidate, as a share of that candidate's gain (regret@1), with a 95 % interval where the
per-window gains are given (the two replayed on the same windows: their paired difference, the best's gain
held fixed; two candidates within the truth's noise of each other give an interval that spans 0); and,
deployed over whole new dialogs acting on its own choice as the agent acts, its gain paired with the
behaviour's on the same dialogs.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np

from backchannel.evaluate._ope import OPEResult
from backchannel.evaluate._results import Evaluation, PolicyResult, RunResult, Selection

__all__ = ["recommendation", "regret_text", "run_selections", "select_policy", "with_selection"]

_Z95 = 1.959963984540054
VOUCHING = ("per_decision_is", "causal_wis")
"""the two estimators whose lower ends a pick must both have high (where the evaluation ran them)"""


def check_estimator(headline: str) -> str:
    """The second estimator whose lower end a pick must also have high: the other of the two vouching ones
    (per-decision IS for any headline but itself)."""
    return VOUCHING[1] if headline == VOUCHING[0] else VOUCHING[0]


def _lower(e: OPEResult) -> float:
    return e.ci_low if math.isfinite(e.ci_low) else e.value


def _score(p: PolicyResult, estimator: str) -> float:
    check = p.estimates.get(check_estimator(estimator))
    head = _lower(p.estimates[estimator])
    return head if check is None or not math.isfinite(check.value) else min(head, _lower(check))


def select_policy(
    evaluation: Evaluation, run: str | None = None, window_gains: Mapping[str, np.ndarray] | None = None
) -> Selection | None:
    """The recommended policy of ``evaluation``, or of the one ``run`` alone (None when no learned policy has a
    supported estimate); ``window_gains``: each replayed policy's (``run:policy``) gain over the behaviour per
    window of the truth, for the regret's interval."""
    head = evaluation.headline_estimator
    candidates = [
        (r, p)
        for r, p in evaluation.policies(references=False)
        if (run is None or r.name == run) and p.supported(head) and math.isfinite(p.estimates[head].value)
    ]
    if not candidates:
        return None
    best_run, pick = max(candidates, key=lambda c: _score(c[1], head))
    chosen = Selection(
        best_run.name,
        pick.name,
        head,
        pick.estimates[head],
        threshold=_agent_threshold(pick),
        path=best_run.path,
        candidates=len(candidates),
        behaviour_estimate=evaluation.behavior.value.value,
        onsets_per_minute=pick.onsets_per_minute,
        criterion=_criterion(head, pick),
    )
    return _scored(chosen, pick, candidates, window_gains or {})


def _criterion(head: str, pick: PolicyResult) -> str:
    check = check_estimator(head)
    if check in pick.estimates:
        return f"the lower of the lower ends of {head} and {check}, among supported estimates"
    return f"lower end of the {head} interval, among supported estimates"


def run_selections(evaluation: Evaluation) -> dict[str, Selection]:
    """Each learned run's own pick by off-policy evaluation (the runs without a supported estimate left out):
    how the model families compare when each is used as the toolkit recommends."""
    picks = {name: select_policy(evaluation, name) for name in evaluation.runs if name != "reference"}
    return {name: pick for name, pick in picks.items() if pick is not None}


def _agent_threshold(p: PolicyResult) -> float:
    """The agent's score threshold, sigmoid(advantage), that makes the choice ``p`` made when evaluated."""
    if p.kind != "rate":
        return 0.5
    if p.choice is not None:  # several kinds: the threshold is on the best kind's advantage
        return 1.0 / (1.0 + math.exp(-float(p.choice["threshold"])))
    return float(p.threshold) if p.threshold is not None else 0.5


def _gain(p: PolicyResult) -> float | None:
    return None if p.truth is None else p.truth.gain


def _scored(
    chosen: Selection,
    pick: PolicyResult,
    candidates: list[tuple[RunResult, PolicyResult]],
    window_gains: Mapping[str, np.ndarray],
) -> Selection:
    """``chosen`` with the truth's verdict, where the pick and the other candidates were replayed."""
    refereed = [(run, p, g) for run, p in candidates if (g := _gain(p)) is not None]
    gain = _gain(pick)
    if gain is None or pick.truth is None or not refereed:
        return chosen
    best_run, best, best_gain = max(refereed, key=lambda c: c[2])
    sem = pick.truth.sem
    acting = pick.deployed_acting
    if acting is not None and acting.gain is not None and acting.gain_sem is not None:
        chosen = dataclasses.replace(
            chosen,
            deployed_gain=acting.gain,
            deployed_gain_low=acting.gain - _Z95 * acting.gain_sem,
            deployed_gain_high=acting.gain + _Z95 * acting.gain_sem,
            deployed_dialogs=acting.count,
        )
    regret = (best_gain - gain) / best_gain if best_gain > 0 else None
    pick_label, best_label = f"{chosen.run}:{chosen.policy}", f"{best_run.name}:{best.name}"
    interval = _regret_interval(window_gains, pick_label, best_label, best_gain)
    return dataclasses.replace(
        chosen,
        gain=gain,
        gain_low=gain - _Z95 * sem,
        gain_high=gain + _Z95 * sem,
        best=f"{best_run.name}/{best.name}",
        best_gain=best_gain,
        regret=regret,
        regret_low=None if regret is None or interval is None else interval[0],
        regret_high=None if regret is None or interval is None else interval[1],
    )


def _regret_interval(
    window_gains: Mapping[str, np.ndarray], pick: str, best: str, best_gain: float
) -> tuple[float, float] | None:
    """The 95 % interval of the regret from the best candidate's and the pick's paired gains per window."""
    if pick == best:
        return 0.0, 0.0
    if pick not in window_gains or best not in window_gains or best_gain <= 0:
        return None
    shortfall = np.asarray(window_gains[best], np.float64) - np.asarray(window_gains[pick], np.float64)
    if len(shortfall) < 2:
        return None
    half = _Z95 * float(shortfall.std(ddof=1)) / math.sqrt(len(shortfall))
    mean = float(shortfall.mean())
    return (mean - half) / best_gain, (mean + half) / best_gain


def recommendation(evaluation: Evaluation) -> list[str]:
    """What the recommendation says, line by line: the pick, its estimate, the truth's verdict, the commands."""
    s = evaluation.selected
    if s is None:
        return ["No recommendation: no learned policy has a supported estimate (too few effective windows)."]
    e = s.estimate
    interval = f" [{e.ci_low:.2f}, {e.ci_high:.2f}]" if math.isfinite(e.ci_low) else ""
    lines = [
        f"Recommended: {s.run} / {s.policy}, chosen by off-policy evaluation alone ({s.criterion}; "
        f"{s.candidates} candidates): {s.estimator} {e.value:.2f}{interval}, effective windows {e.ess_last:.0f} "
        f"of {e.n_windows}, against the recorded behaviour's {s.behaviour_estimate:.2f}."
    ]
    if s.gain is not None:
        regret = "" if s.regret is None else f"; regret {regret_text(s)} of the best candidate's gain"
        lines.append(
            f"The simulated world's verdict: a true gain over the behaviour of {s.gain:+.2f} "
            f"[{s.gain_low:+.2f}, {s.gain_high:+.2f}] on the same windows (best candidate {s.best}: "
            f"{s.best_gain:+.2f}){regret}."
        )
    if s.deployed_gain is not None:
        lines.append(
            f"Deployed over {s.deployed_dialogs} new dialogs, acting on its own choice as the agent does: a gain "
            f"over the behaviour of {s.deployed_gain:+.2f} [{s.deployed_gain_low:+.2f}, {s.deployed_gain_high:+.2f}]."
        )
    run = s.path or s.run
    lines += [
        f"Export it: backchannel export {run} --to onnx --out {s.run}.onnx",
        f"Run it on a recording: backchannel agent run {run} --threshold {s.threshold:.6g} --audio USER.wav "
        "--out decisions.csv",
        f'Serve it: backchannel agent serve {run} (each session\'s "policy": {{"threshold": {s.threshold:.6g}}})',
    ]
    return lines


def regret_text(s: Selection) -> str:
    """The regret as a share, with its interval where known: ``44 % [-36 %, 124 %]``."""
    assert s.regret is not None
    if s.regret_low is None or s.regret_high is None:
        return f"{100 * s.regret:.0f} %"
    return f"{100 * s.regret:.0f} % [{100 * s.regret_low:.0f} %, {100 * s.regret_high:.0f} %]"


def with_selection(evaluation: Evaluation, window_gains: Mapping[str, np.ndarray] | None = None) -> Evaluation:
    """``evaluation`` with its ``selected`` policy (``window_gains``: as :func:`select_policy` takes them)."""
    return dataclasses.replace(evaluation, selected=select_policy(evaluation, window_gains=window_gains))
