"""Which selection rule picks well: per fold of evaluations with the truth, each rule's pick and its true gain.

A rule scores every learned policy whose headline estimate is supported and that the truth replayed on the
evaluation's windows; the pick is the highest score. Printed per fold: the best candidate's true gain on
the windows, and each rule's pick with its own (the regret@1 of a rule is (best - its gain) / best).
The rules are those ``docs/learning.md`` ("Choosing the pick") compares; the toolkit's is
``evaluate.select_policy`` (the lower of causal WIS's and per-decision IS's lower ends).

    python scripts/selection_rules.py REPORT_OR_EVAL...   # a reproduce REPORT (its work/eval/fold*) or EVAL folders
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from backchannel.evaluate import PolicyResult, load_results, select_policy

SUBSET = ("causal_wis", "step_wis", "trajectory_wis", "per_decision_is")


def _lower(p: PolicyResult, estimator: str) -> float:
    e = p.estimates.get(estimator)
    return -1e9 if e is None else e.ci_low


RULES: dict[str, Callable[[PolicyResult], float]] = {
    "causal WIS": lambda p: _lower(p, "causal_wis"),
    "causal WIS, true pi_b": lambda p: _lower(p, "causal_wis@oracle_pi_b"),
    "step-wise WIS": lambda p: _lower(p, "step_wis"),
    "trajectory WIS": lambda p: _lower(p, "trajectory_wis"),
    "per-decision IS": lambda p: _lower(p, "per_decision_is"),
    "lowest of four": lambda p: min(_lower(p, k) for k in SUBSET),
    "lower of causal WIS, per-decision IS": lambda p: min(_lower(p, k) for k in ("causal_wis", "per_decision_is")),
    "causal WIS, twice the half-interval": lambda p: 2 * _lower(p, "causal_wis") - p.estimates["causal_wis"].value,
}


def folders(arguments: list[str]) -> list[Path]:
    found = []
    for a in map(Path, arguments):
        found += sorted((a / "work").glob("eval/fold*")) if (a / "work").is_dir() else [a]
    return found


def main() -> None:
    for folder in folders(sys.argv[1:]):
        e = load_results(folder)
        head = e.headline_estimator
        refereed = [(r.name, p) for r, p in e.policies(references=False) if p.supported(head) and p.truth is not None]
        if not refereed:
            print(f"{folder}: no candidate with the truth")
            continue
        best = max(p.truth.gain for _, p in refereed)
        pick = select_policy(e)
        print(f"{folder}: best candidate's true gain {best:+.2f}; the toolkit's pick {pick.run}/{pick.policy}")
        for name, rule in RULES.items():
            run, pick = max(refereed, key=lambda c: rule(c[1]))
            print(f"  {name:40s} {run}/{pick.name}: {pick.truth.gain:+.2f}")


if __name__ == "__main__":
    main()
