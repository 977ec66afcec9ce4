"""The report of a reproduction: figures and tables from ``REPORT/work``, as ``report.md`` and ``index.html``.

Everything here reads what the experiment wrote (``work/experiment.json``, the runs' metrics, the
evaluations' ``results.json``), so ``backchannel report REPORT`` redraws it without recomputing
anything, and every number it shows comes from a file whose command the report prints, with the
settings that made it (each evaluation's ``evaluate.toml``, the experiment's ``reproduce.toml``).
One function per section, each from the :class:`~backchannel.evaluate.Evaluation` records.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_write
from backchannel.config import config_from_dict
from backchannel.errors import CheckpointError
from backchannel.evaluate import (
    Evaluation,
    PolicyResult,
    TruthResult,
    load_results,
    plot_ope_protocols,
    plot_ope_sweep,
    spearman_ceiling,
    truth_table,
)
from backchannel.report._experiment import ReproduceConfig, RunSpec, train_command
from backchannel.report._figures import curves, line_figure, plot_truth
from backchannel.report._page import Commands, Figure, Section, Table, write_page

__all__ = ["PAPER", "render_report"]

PAPER = {"fc-lstm-80": 30.7, "mlp": 24.8, "batch data": 21.47}
"""the paper's OPE values (its Fig. 4): the best FC-LSTM and MLP policies, and the batch data"""

TITLE = "Batch recurrent Q-learning for backchannel generation: reproduction"


@dataclass(frozen=True)
class _Experiment:
    """What one REPORT holds: the experiment's config and corpus, and every fold's evaluation."""

    root: Path
    config: ReproduceConfig
    corpus: str
    folds: tuple[int, ...]
    evaluations: tuple[Evaluation, ...]
    protocol: tuple[Evaluation, ...] | None
    """the same folds under the paper's own protocol (None when not all were evaluated)"""

    @classmethod
    def read(cls, root: Path) -> _Experiment:
        work = root / "work"
        if not (work / "experiment.json").exists():
            raise CheckpointError(f"{root}: no experiment here (work/experiment.json is missing)")
        experiment = json.loads((work / "experiment.json").read_text())
        config = config_from_dict(ReproduceConfig, experiment["config"], f"{work / 'experiment.json'}: config")
        folds = tuple(sorted(int(p.name[4:]) for p in (work / "eval").glob("fold*") if (p / "results.json").exists()))
        if not folds:
            raise CheckpointError(f"{root}: no fold has been evaluated yet; run reproduce first")
        paper = [work / "eval-paper" / f"fold{k}" for k in folds]
        return cls(
            root,
            config,
            str(experiment.get("corpus", "sim")),
            folds,
            tuple(load_results(work / "eval" / f"fold{k}") for k in folds),
            tuple(load_results(p) for p in paper) if all((p / "results.json").exists() for p in paper) else None,
        )

    @property
    def head(self) -> str:
        return self.evaluations[0].headline_estimator

    def names(self, section: str) -> list[str]:
        return [s.name for s in self.config.models if s.section == section]

    def has_truth(self, fold: int) -> bool:
        return self.corpus == "sim" and fold in self.config.truth_folds


def render_report(out: str | os.PathLike[str]) -> Path:
    """Write ``report.md``, ``index.html`` and the PNGs of the experiment in ``out/work``; returns index.html."""
    exp = _Experiment.read(Path(out))
    figures = exp.root / "figures"
    figures.mkdir(exist_ok=True)
    sections = [
        _recommended(exp),
        _paper_values(exp, figures),
        _training_curves(exp, figures),
        *_conservative(exp, figures),
        *_ground_truth(exp, figures),
        *_behaviour(exp, figures),
        *_beyond_laughs(exp, figures),
    ]
    return write_page(exp.root, TITLE, _intro(exp), sections)


def _recommended(exp: _Experiment) -> Section:
    """Per fold, the policy off-policy evaluation recommends, and what the simulated world says of it."""
    rows = []
    for e in exp.evaluations:
        s = e.selected
        if s is None:
            rows.append((str(e.fold), "none supported", "", "", "", "", ""))
            continue
        est = s.estimate
        interval = (
            f"{est.value:.2f} [{est.ci_low:.2f}, {est.ci_high:.2f}]" if np.isfinite(est.ci_low) else f"{est.value:.2f}"
        )
        gain = "" if s.gain is None else f"{s.gain:+.2f} [{s.gain_low:+.2f}, {s.gain_high:+.2f}]"
        if s.gain is None and e.truth_table is not None:
            gain = "not replayed (the truth replays the greedy and the truth_fractions rate policies)"
        regret = "" if s.regret is None else f"{100 * s.regret:.0f} % ({s.best}, {s.best_gain:+.2f})"
        support = f"{est.ess_last:.0f} of {est.n_windows} windows"
        rows.append(
            (str(e.fold), f"{s.run} / {s.policy}", interval, support, f"{s.behaviour_estimate:.2f}", gain, regret)
        )
    header = (
        "fold",
        "recommended policy",
        f"{exp.head} [95 % CI]",
        "effective windows",
        "recorded behaviour, estimated",
        "true gain over the behaviour [95 % CI]",
        "regret (best candidate)",
    )
    first = exp.evaluations[0]
    text = (
        "The product of the pipeline: per fold, the learned policy chosen by off-policy evaluation alone, "
        "the highest lower end of the headline estimate's interval among the supported estimates. Where the "
        "simulated world replayed the candidates, its truth scores the choice: the pick's gain over the "
        "recorded behaviour on the same windows, and the share of the best candidate's gain it leaves."
    )
    items: tuple[Figure | Table | Commands, ...] = (Table(header, tuple(rows)),)
    s = first.selected
    if s is not None:
        run = _report_path(s.path or s.run)
        text += (
            f" Fold {first.fold}'s pick runs live as `backchannel agent run {run} --threshold {s.threshold:.6g} "
            f"--audio USER.wav --out decisions.csv`, or served by `backchannel agent serve {run}` with each "
            f'session\'s "policy": {{"threshold": {s.threshold:.6g}}}; exported for another run-time as below.'
        )
        items += (Commands((f"backchannel export {run} --to onnx --out REPORT/recommended-fold{first.fold}.onnx",)),)
    return Section("The recommended policy", text, items)


def _report_path(path: str) -> str:
    """A run's folder as REPORT/work/runs/... (the report may be redrawn from another place than it ran)."""
    head, sep, tail = path.rpartition("work/runs/")
    return f"REPORT/work/runs/{tail}" if sep else path


def _only(evaluations: tuple[Evaluation, ...], names: list[str]) -> list[Evaluation]:
    """The evaluations with only the runs named (in the order named)."""
    return [dataclasses.replace(e, runs={n: e.runs[n] for n in names if n in e.runs}) for e in evaluations]


def _train_lines(exp: _Experiment, specs: tuple[RunSpec, ...]) -> tuple[str, ...]:
    k = exp.folds[0]
    return tuple(
        train_command(exp.config.train_config(s, k), "REPORT/work/dataset", f"REPORT/recomputed/runs/fold{k}/{s.name}")
        for s in specs
    )


def _evaluate_line(exp: _Experiment, folder: str = "eval") -> str:
    """The evaluation of the first fold's runs with the settings it was made with, into REPORT/recomputed."""
    k = exp.folds[0]
    runs = " ".join(f"REPORT/work/runs/fold{k}/{s.name}" for s in exp.config.models)
    truth = " --truth" if folder == "eval" and exp.has_truth(k) else ""
    settings = f"--config REPORT/work/{folder}/fold{k}/evaluate.toml"
    out = f"REPORT/recomputed/{folder}/fold{k}"
    return f"backchannel evaluate {runs} --dataset REPORT/work/dataset --fold {k} {settings}{truth} --out {out}"


_REDRAW = "backchannel report REPORT"


def _best_rate(evaluations: list[Evaluation], name: str, estimator: str) -> tuple[float, float, float]:
    """Over the swept laugh rates, the best mean (over folds) value by ``estimator``, its laugh fraction and
    the spread over folds of that policy's value."""
    per_policy: dict[str, list[tuple[float, float]]] = {}
    for e in evaluations:
        if name in e.runs:
            for p in e.runs[name].policies.values():
                if p.kind == "rate" and estimator in p.estimates:
                    per_policy.setdefault(p.name, []).append((p.estimates[estimator].value, p.fraction))
    if not per_policy:
        return float("nan"), float("nan"), float("nan")
    means = {p: np.mean(np.array(v), axis=0) for p, v in per_policy.items()}
    best = max(means, key=lambda p: means[p][0])
    values = np.array(per_policy[best])[:, 0]
    return float(means[best][0]), float(means[best][1]), float(values.std(ddof=1)) if len(values) > 1 else 0.0


def _paper_values(exp: _Experiment, figures: Path) -> Section:
    names = exp.names("paper") + exp.names("conservative")
    head, evaluations = exp.head, list(exp.evaluations)
    header = ["model", f"best laugh-rate policy by {head} (mean over folds)", "its laughs", "fold spread (sd)"]
    if exp.protocol is not None:
        header.append("best per-step policy by step-wise WIS, the paper's protocol")
    header.append("the paper (step-wise WIS)")
    rows = []
    for name in names:
        v, f, sd = _best_rate(evaluations, name, head)
        row = [name, f"{v:.2f}", f"{100 * f:.1f} %", f"{sd:.2f}"]
        if exp.protocol is not None:
            row.append(f"{_best_rate(list(exp.protocol), name, 'step_wis')[0]:.2f}")
        rows.append((*row, f"{PAPER[name]:.1f}" if name in PAPER else ""))
    batch = [e.behavior.value.value for e in evaluations]
    row = [
        "batch data",
        f"{np.mean(batch):.2f}",
        f"{100 * np.mean([e.data_action_fraction for e in evaluations]):.1f} %",
    ]
    row.append(f"{np.std(batch, ddof=1) if len(batch) > 1 else 0:.2f}")
    if exp.protocol is not None:
        row.append(f"{np.mean([e.behavior.value.value for e in exp.protocol]):.2f}")
    rows.append((*row, f"{PAPER['batch data']:.2f}"))

    paper = exp.names("paper")
    panels = [
        (f"laugh bouts, {head}, truth as open marks ({len(exp.folds)} folds)", _only(exp.evaluations, paper), head)
    ]
    if exp.protocol is not None:
        panels.insert(
            0,
            ("the paper's protocol: per-step 0.95 / 0.05, kNN, step-wise WIS", _only(exp.protocol, paper), "step_wis"),
        )
    plot_ope_protocols(panels, figures / "ope.png")
    text = (
        f"Each model's best laugh-rate policy by the headline estimator {head} (H = "
        f"{exp.evaluations[0].behavior.value.horizon} steps, laugh bouts of human lengths, 0.95 on the chosen "
        "onset), the mean over folds; the batch data's own value is the same estimate with pi = pi_b."
    )
    if exp.protocol is not None:
        text += (
            " Beside it, the same runs under the paper's own protocol (per-step policies, kNN pi_b, step-wise "
            "WIS), the one its figures come from."
        )
    lines = (*_train_lines(exp, exp.config.models), _evaluate_line(exp))
    if exp.protocol is not None:
        lines += (_evaluate_line(exp, "eval-paper"),)
    return Section(
        "Off-policy values beside the paper's",
        text,
        (Table(tuple(header), tuple(rows)), Figure("figures/ope.png"), Commands((*lines, _REDRAW))),
    )


def _training_curves(exp: _Experiment, figures: Path) -> Section:
    work, folds = exp.root / "work", list(exp.folds)
    q_names = [n for n in exp.names("paper") if n != "supervised"]
    for key, label, what, log in (
        ("test_bellman_residual", "Bellman residual (eq. 5), test split", "Bellman residual", True),
        ("test_mean_q", "mean Q(s, a), test split", "Mean Q", False),
    ):
        title = f"{what} against training samples (mean of {len(folds)} folds)"
        line_figure(
            curves(work, q_names, folds, key), label, title, figures / f"{key.removeprefix('test_')}.png", log=log
        )
    paper = tuple(s for s in exp.config.models if s.name in q_names)
    return Section(
        "Training curves (paper Fig. 2 and 3)",
        "Bellman residual (eq. 5) and mean Q(s, a) on the test split, against training samples.",
        (
            Figure("figures/bellman_residual.png"),
            Figure("figures/mean_q.png"),
            Commands((*_train_lines(exp, paper), _REDRAW)),
        ),
    )


def _conservative(exp: _Experiment, figures: Path) -> list[Section]:
    conservative = exp.names("conservative")
    if not conservative:
        return []
    plot_ope_sweep(
        _only(exp.evaluations, ["mlp", "fc-lstm-80", *conservative]),
        figures / "ope_conservative.png",
        estimator=exp.head,
        title=f"Conservative learners against DQN: {exp.head}",
    )
    specs = tuple(s for s in exp.config.models if s.section == "conservative")
    return [
        Section(
            "Beyond the paper: conservative offline learners",
            f"Discrete CQL and BCQ on the MLP and the FC-LSTM beside the DQN ones: each run's laugh-rate "
            f"policies by {exp.head} against their laugh fraction.",
            (
                Figure("figures/ope_conservative.png"),
                Commands((*_train_lines(exp, specs), _evaluate_line(exp), _REDRAW)),
            ),
        )
    ]


def _pm(truth: TruthResult | None) -> str:
    return "" if truth is None else f"{truth.value:.2f} ± {truth.sem:.2f}"


def _estimator_rows(evaluation: Evaluation) -> list[tuple[str, ...]]:
    rows: list[tuple[str, ...]] = []
    for estimator, t in truth_table(evaluation).items():  # recomputed: older results lack the newer columns
        rows.append(
            (
                estimator,
                str(evaluation.fold),
                str(t["policies"]),
                f"{t['bias']:+.3g}",
                f"{t['relative_bias']:+.1%}",
                f"{t['rmse']:.3g}",
                f"{t['spearman']:.2f}",
                str(t["supported"]),
                f"{t['spearman_supported']:.2f}",
                str(t["resolved_pairs"]),
                f"{t['resolved_concordance']:.0%}",
                f"{t['se_over_spread']:.2f}",
                f"{t['rmse_over_spread']:.2f}",
                f"{t['data_needed']:.0f}×",
            )
        )
    return rows


def _quality_row(evaluation: Evaluation) -> tuple[str, ...]:
    q: Any = evaluation.truth_quality
    return (
        str(evaluation.fold),
        str(q["windows"]),
        str(q["rollouts"]),
        str(q["policies"]),
        f"{q['spread']:.3g}",
        f"{q['median_sem']:.3g}",
        f"{q['sem_over_spread']:.2f}",
        f"{q['split_half_spearman']:.2f}",
        f"{spearman_ceiling(q['split_half_spearman']):.2f}",
    )


def _policy_rows(evaluation: Evaluation) -> tuple[list[tuple[str, ...]], list[str]]:
    """Every policy with a truth: its estimate, its truth on the same windows and deployed; and the policies
    whose interval misses the truth."""
    b = evaluation.behavior
    rows: list[tuple[str, ...]] = [
        (
            "batch data",
            "recorded",
            f"{100 * evaluation.data_action_fraction:.1f} %",
            f"{b.value.value:.2f}",
            _pm(b.truth),
            "",
            _pm(b.deployed),
            "",
        )
    ]
    missed = []
    for run, p in evaluation.policies():
        if p.truth is None:
            continue
        e = p.estimates[evaluation.headline_estimator]
        inside = bool(e.ci_low <= p.truth.value <= e.ci_high)  # False without an interval (nan)
        flag = "" if e.supported else " (unsupported)"
        interval = f"{e.value:.2f} [{e.ci_low:.2f}, {e.ci_high:.2f}]"
        rows.append(
            (
                run.name,
                p.name + flag,
                f"{100 * p.fraction:.1f} %",
                interval,
                _pm(p.truth),
                "yes" if inside else "NO",
                _pm(p.deployed),
                _pm(p.deployed_acting),
            )
        )
        if not inside:
            missed.append(f"{run.name}/{p.name} ({e.value:.2f} estimated, {p.truth.value:.2f} true)")
    return rows, missed


def _with_truth(policies: list[tuple[Any, PolicyResult]]) -> int:
    return sum(p.truth is not None for _, p in policies)


def _ground_truth(exp: _Experiment, figures: Path) -> list[Section]:
    refereed = [e for e in exp.evaluations if e.truth_table is not None]
    if not refereed:
        return []
    plot_truth(refereed, figures / "truth.png")
    quality = Table(
        (
            "fold",
            "windows",
            "rollouts",
            "policies",
            "spread of true values",
            "median SE",
            "SE / spread",
            "split-half Spearman",
            "Spearman ceiling",
        ),
        tuple(_quality_row(e) for e in refereed if e.truth_quality),
    )
    estimators = Table(
        (
            "estimator",
            "fold",
            "policies",
            "bias",
            "bias / mean truth",
            "RMSE",
            "Spearman",
            "supported",
            "Spearman, supported",
            "pairs the truth resolves",
            "ordered right",
            "bootstrap SE / spread",
            "RMSE / spread",
            "test data needed",
        ),
        tuple(row for e in refereed for row in _estimator_rows(e)),
    )
    rows, missed = [], []
    for e in refereed:
        r, m = _policy_rows(e)
        rows += r
        missed += m
    counted = sum(_with_truth(list(e.policies())) for e in refereed)
    policies = Table(
        (
            "run",
            "policy",
            "laughs",
            f"{exp.head} [95 % CI]",
            "true, same windows",
            "inside the CI?",
            "true, deployed",
            "deployed, acting on its choice",
        ),
        tuple(rows),
    )
    listed = "" if not missed else " (" + ", ".join(missed[:8]) + (" ..." if len(missed) > 8 else "") + ")"
    text = (
        "The same policies, and the reference policies (never, random bouts at the data's rate, the oracle that "
        "sees the user's opportunities), replayed on a sample of the same windows (branch rollouts of the "
        "simulator, the network hearing the user's audio): a policy's truth over every window is the batch "
        "data's value plus its mean paired gain over the replayed behaviour (same windows, same random numbers). "
        "Estimates flagged unsupported (ESS below 30 or 5 % of the windows, or ten windows carrying half the "
        "weight) are listed but not ranked. Beside it, the greedy policies deployed over whole new dialogs of the "
        "test session's persons (as evaluated and acting on their choice alone): another question, not compared "
        f"with the window estimates. The headline estimator's interval misses the true value for {len(missed)} of "
        f"the {counted} policies with a truth{listed}. The truth quality table says how far the truth itself can "
        "rank: its Spearman ceiling (from the split-half Spearman by Spearman-Brown) is what a perfect estimator "
        "would expect. Pairs the truth resolves (true values more than two standard errors of their difference "
        "apart) and the share ordered right score only the order the truth can referee. The estimator's bootstrap "
        "SE over the spread of true values is what its interval claims, its RMSE over the spread what it "
        "achieves, and the test data needed the factor at which that RMSE would fall to a quarter of the spread."
    )
    return [
        Section(
            "Ground truth: the estimates against the simulated world",
            text,
            (Figure("figures/truth.png"), quality, estimators, policies, Commands((_evaluate_line(exp), _REDRAW))),
        )
    ]


def _behaviour(exp: _Experiment, figures: Path) -> list[Section]:
    k = exp.folds[0]
    calibration = exp.root / "work" / "eval" / f"fold{k}" / "calibration.png"
    if not calibration.exists():
        return []
    atomic_write(figures / "calibration.png", lambda tmp: shutil.copyfile(calibration, tmp))
    b = exp.evaluations[0].behavior
    how = {
        "bout": "an onset hazard at the steps where the agent may start a laugh ({onset}, chosen by held-out "
        "log-loss), and inside a laugh the data's own length hazard",
        "knn": "the paper's k nearest neighbours over the training states, per step",
        "oracle": "the simulator's true propensity",
    }.get(b.source or "", "an estimate")
    onset = (b.onset_model or {}).get("kind", "")
    cal: Any = b.calibration or {}
    return [
        Section(
            "The behaviour policy",
            f"pi_b(laugh | s): {how.format(onset=onset)}; its calibration on the test steps of fold {k}: "
            f"Brier score {float(cal.get('brier', float('nan'))):.4f} (a constant at the base rate: "
            f"{float(cal.get('base_rate_brier', float('nan'))):.4f}).",
            (Figure("figures/calibration.png"), Commands((_evaluate_line(exp), _REDRAW))),
        )
    ]


def _intro(exp: _Experiment) -> str:
    work = exp.root / "work"
    text = (
        f"Reproduced with `{exp.config.command(exp.corpus, 'REPORT')}`, where REPORT is this report's folder "
        f"(folds {','.join(map(str, exp.folds))}; {exp.config.samples:,} training samples per run). Each section's "
        "commands recompute its numbers into REPORT/recomputed; `backchannel report REPORT` redraws it."
    )
    timings = json.loads((work / "timings.json").read_text()) if (work / "timings.json").exists() else {}
    stages, cpu = timings.get("stages", {}), timings.get("cpu", {})
    if not stages:
        return text

    def took(stage: str) -> str:
        wall = stages[stage]
        busy = f" ({cpu[stage] / wall:.1f} cores busy)" if stage in cpu and wall > 0 else ""
        return f"{stage} {wall:.0f} s{busy}" if wall < 90 else f"{stage} {wall / 60:.1f} min{busy}"

    first = ("corpus", "dataset", "training")  # the pipeline's order, then the evaluations
    ordered = [k for k in first if k in stages] + sorted(k for k in stages if k not in first)
    n = timings.get("invocations", 0)
    return text + (
        f" Wall time per stage, summed over {n} invocation{'s' if n != 1 else ''}: "
        + ", ".join(took(k) for k in ordered)
        + f"; in all {sum(stages.values()) / 60:.1f} min."
    )


def _beyond_laughs(exp: _Experiment, figures: Path) -> list[Section]:
    folder = exp.root / "beyond-laughs"
    if not (folder / "beyond_laughs.json").is_file():
        return []
    return [beyond_laughs_section(folder, figures, quick=exp.config == ReproduceConfig.quick())]


def beyond_laughs_section(folder: Path, figures: Path, *, quick: bool = False) -> Section:
    """The section "Beyond laughs" from what ``backchannel beyond-laughs`` (or ``reproduce --kinds``) wrote."""
    summary = json.loads((folder / "beyond_laughs.json").read_text())
    if (folder / "beyond_laughs.png").is_file():
        atomic_write(figures / "beyond_laughs.png", lambda tmp: shutil.copyfile(folder / "beyond_laughs.png", tmp))
    header = (
        "fold",
        "headline Spearman: all / supported (ceiling)",
        "bias",
        "K-kind policy ranked first",
        "its realised shares",
        "its truth",
        "best laugh-only learned (truth)",
        "behaviour (truth)",
        "beats both",
    )
    rows = []
    for f in summary["folds"]:
        shares = f.get("ope_pick_shares", {})
        rows.append(
            (
                str(f["fold"]),
                f"{f['spearman']:+.2f} / {f.get('spearman_supported', float('nan')):+.2f} ({f['ceiling']:.2f})",
                f"{f['bias_percent']:+.1f} %",
                " ".join(f["ope_pick"]),
                ", ".join(f"{k} {v:.1%}" for k, v in shares.items() if k != "none"),
                f"{f['ope_pick_truth']:.2f}",
                f"{f['best_laugh_only_truth']:.2f} ({f['best_laugh_only']})",
                f"{f['behaviour_truth']:.2f}",
                "yes" if f["beats_laughs_and_behaviour"] else "no",
            )
        )
    text = (
        'Policies that choose among laugh, nod, head shake, smile and "mm-hmm" in the simulated world of five '
        "kinds (its own corpus; docs/kinds.md): every K-kind policy estimated off-policy and replayed on the "
        "same windows, beside the laugh-only learned policies and the oracles; every policy's per-kind rates, "
        "estimates and truth are in beyond-laughs/beyond_laughs.md."
    )
    items: tuple[Figure | Table | Commands, ...] = ()
    if (figures / "beyond_laughs.png").is_file():
        items += (Figure("figures/beyond_laughs.png"),)
    items += (
        Table(header, tuple(rows)),
        Commands((f"backchannel beyond-laughs{' --quick' if quick else ''} --out REPORT/beyond-laughs",)),
    )
    return Section("Beyond laughs", text, items)
