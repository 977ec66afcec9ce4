"""The paper's question over evaluations with the truth: per fold, each memory family's best run by its own
pick (off-policy evaluation alone, as ``reproduce`` picks), deployed acting on its own choice, gain over the
recorded behaviour with a 95 % interval; then the recommendation of all the runs taken together.

Runs evaluated apart (a new run beside a finished ``reproduce``) join their fold when the evaluation used
the same config (``backchannel evaluate RUN ... --truth --config REPORT/work/eval/foldF/evaluate.toml``):
the same windows, behaviour model and deployed dialogs, so the picks and the regret compare.

    python scripts/memory_question.py REPORT [--extra NAME=EVAL_FOLD0,EVAL_FOLD1,...]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from backchannel.evaluate import Evaluation, load_results, run_selections, select_policy
from backchannel.report._render import _MEMORY


def merged(evaluation: Evaluation, extra: dict[str, Evaluation]) -> Evaluation:
    """``evaluation`` with each extra evaluation's one run added under the given name."""
    runs = dict(evaluation.runs)
    for name, other in extra.items():
        (run,) = [r for n, r in other.runs.items() if n != "reference"]
        runs[name] = dataclasses.replace(run, name=name)
    return dataclasses.replace(evaluation, runs=runs)


def fold_lines(evaluation: Evaluation) -> list[str]:
    best: dict[str, tuple[float, float, str, int]] = {}
    for name, pick in run_selections(evaluation).items():
        acting = evaluation.runs[name].policies[pick.policy].deployed_acting
        if acting is None or acting.gain is None or acting.gain_sem is None:
            continue
        family = _MEMORY.get(evaluation.runs[name].model, evaluation.runs[name].model).replace("none", "memoryless")
        row = (acting.gain, 1.959963984540054 * acting.gain_sem, f"{name} {pick.policy}", acting.count)
        if family not in best or row[0] > best[family][0]:
            best[family] = row
    lines = [f"  {f}: {p} {g:+.2f} ± {h:.2f} ({n} dialogs)" for f, (g, h, p, n) in sorted(best.items())]
    s = select_policy(evaluation)
    if s is not None:
        deployed = (
            "" if s.deployed_gain is None else f", deployed {s.deployed_gain:+.2f} ({s.deployed_dialogs} dialogs)"
        )
        regret = "" if s.regret is None else f", regret@1 {100 * s.regret:.0f} % (best {s.best} {s.best_gain:+.2f})"
        lines.append(f"  recommended: {s.run} {s.policy}, window gain {s.gain:+.2f}{regret}{deployed}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("report", type=Path)
    parser.add_argument("--extra", action="append", default=[], help="NAME=EVAL_FOLD0,EVAL_FOLD1,... (one per fold)")
    args = parser.parse_args()
    extras = {name: folders.split(",") for name, _, folders in (e.partition("=") for e in args.extra)}
    for fold, path in enumerate(sorted((args.report / "work" / "eval").glob("fold*"))):
        evaluation = merged(load_results(path), {n: load_results(f[fold]) for n, f in extras.items()})
        print(f"fold {evaluation.fold}:")
        print("\n".join(fold_lines(evaluation)))


if __name__ == "__main__":
    main()
