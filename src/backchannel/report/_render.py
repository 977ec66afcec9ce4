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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_write
from backchannel.config import config_from_dict
from backchannel.errors import CheckpointError
from backchannel.evaluate import (
    Deployment,
    Evaluation,
    OPEResult,
    TruthResult,
    load_results,
    plot_ope_protocols,
    plot_ope_sweep,
    regret_text,
    run_selections,
    spearman_ceiling,
    truth_table,
)
from backchannel.learn import TrainConfig
from backchannel.report._baselines import LAUGHS, best_laugh_only
from backchannel.report._experiment import Experiment, ReproduceConfig, RunSpec, train_command
from backchannel.report._figures import curves, line_figure, plot_truth
from backchannel.report._page import Commands, Figure, Section, Table, columns, write_page
from backchannel.sim import SimConfig

__all__ = ["PAPER", "render_report"]

PAPER = {"fc-lstm-80": 30.7, "mlp": 24.8, "batch data": 21.47}
"""the paper's OPE values (its Fig. 4): the best FC-LSTM and MLP policies, and the batch data"""

TITLE = "Batch recurrent Q-learning for backchannel generation: reproduction"


def _stamp(root: Path) -> tuple[ReproduceConfig, str]:
    """The config and corpus that ``reproduce`` stamped into ``REPORT/work/experiment.json``."""
    stamp = root / "work" / "experiment.json"
    if not stamp.exists():
        raise CheckpointError(f"{root}: no experiment here (work/experiment.json is missing)")
    experiment = json.loads(stamp.read_text())
    return config_from_dict(ReproduceConfig, experiment["config"], f"{stamp}: config"), str(experiment["corpus"])


def _folds(folder: Path) -> tuple[int, ...]:
    """The folds evaluated in ``folder`` (its foldK/results.json)."""
    return tuple(sorted(int(p.name[4:]) for p in folder.glob("fold*") if (p / "results.json").exists()))


@dataclass(frozen=True)
class _Experiment:
    """The paper's experiment in a REPORT: its config and corpus, and every fold's evaluation."""

    root: Path
    config: ReproduceConfig
    corpus: str
    folds: tuple[int, ...]
    evaluations: tuple[Evaluation, ...]
    protocol: tuple[Evaluation, ...] | None
    """the same folds under the paper's own protocol (None when not all were evaluated)"""

    @classmethod
    def read(cls, root: Path, config: ReproduceConfig, corpus: str) -> _Experiment | None:
        work = root / "work"
        folds = _folds(work / "eval")
        if not folds:
            return None
        paper = [work / "eval-paper" / f"fold{k}" for k in folds]
        return cls(
            root,
            config,
            corpus,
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

    def train_config(self, spec: RunSpec, fold: int) -> TrainConfig:
        return dataclasses.replace(self.config, experiments=("paper",)).plan(self.corpus)[0].train_config(spec, fold)


@dataclass(frozen=True)
class _Kinds:
    """The experiment of several kinds in a REPORT (``work/kinds``): per fold, the evaluation of several
    kinds (with the laugh-only policies and the oracles replayed beside), the one of laughs alone, and the
    deployments of the selected policy, the best laugh-only one and the oracle."""

    root: Path
    experiment: Experiment
    folds: tuple[int, ...]
    evaluations: tuple[Evaluation, ...]
    deployed: tuple[Mapping[str, Deployment], ...]

    @classmethod
    def read(cls, root: Path, config: ReproduceConfig) -> _Kinds | None:
        home = root / "work" / "kinds"
        folds = _folds(home / "eval")
        if not folds:
            return None
        deployed = []
        for k in folds:
            path = home / "deploy" / f"fold{k}.json"
            found = json.loads(path.read_text()) if path.exists() else {}
            deployed.append({role: Deployment(**d) for role, d in found.items()})
        experiment = dataclasses.replace(config, experiments=("kinds",)).plan()[0]
        evaluations = tuple(load_results(home / "eval" / f"fold{k}") for k in folds)
        return cls(root, experiment, folds, evaluations, tuple(deployed))


def render_report(out: str | os.PathLike[str]) -> Path:
    """Write ``report.md``, ``index.html`` and the PNGs of the experiments in ``out/work``; returns index.html."""
    root = Path(out)
    config, corpus = _stamp(root)
    exp, kinds = _Experiment.read(root, config, corpus), _Kinds.read(root, config)
    if exp is None and kinds is None:
        raise CheckpointError(f"{root}: no fold has been evaluated yet; run reproduce first")
    figures = root / "figures"
    figures.mkdir(exist_ok=True)
    sections = []
    if exp is not None:
        sections += [
            _recommended(exp),
            _memory_question(exp),
            _paper_values(exp, figures),
            _training_curves(exp, figures),
            *_conservative(exp, figures),
            *_ground_truth(exp, figures),
            *_behaviour(exp, figures),
        ]
    if kinds is not None:
        sections += [_kinds_selected(kinds), _kinds_truth(kinds, figures)]
    folds = exp.folds if exp is not None else kinds.folds if kinds is not None else ()
    return write_page(root, TITLE, _intro(root, config, corpus, folds), sections)


def _recommended(exp: _Experiment) -> Section:
    """Per fold, the policy off-policy evaluation recommends, and what the simulated world says of it."""
    rows = []
    for e in exp.evaluations:
        s = e.selected
        if s is None:
            rows.append((str(e.fold), "none supported", "", "", "", "", "", "", "", ""))
            continue
        est = s.estimate
        gain = "" if s.gain is None else f"{s.gain:+.2f} [{s.gain_low:+.2f}, {s.gain_high:+.2f}]"
        if s.gain is None and e.truth_table is not None:
            gain = "not replayed (the truth replays the greedy and the truth_fractions rate policies)"
        regret = "" if s.regret is None else f"{regret_text(s)} ({s.best}, {s.best_gain:+.2f})"
        support = f"{est.ess_last:.0f} of {est.n_windows} windows"
        rate = "" if s.onsets_per_minute is None else f"{s.onsets_per_minute:.2f}"
        rows.append(
            (
                str(e.fold),
                f"{s.run} / {s.policy}",
                _interval(est),
                support,
                rate,
                f"{s.behaviour_estimate:.2f}",
                gain,
                regret,
                *_deployed_against_ceiling(e),
            )
        )
    header = columns(
        f"fold | recommended policy | {exp.head} [95 % CI] | effective windows | laughs / min | recorded behaviour, "
        "estimated | true gain over the behaviour [95 % CI] | regret (best candidate) | deployed gain [95 % CI] | "
        "memory ceiling deployed (share)"
    )
    first = exp.evaluations[0]
    text = (
        "The product of the pipeline: per fold, the learned policy chosen by off-policy evaluation alone, "
        "the highest lower end of the interval (the lower of the headline estimate's and per-decision IS's) among "
        "the supported estimates. Where the "
        "simulated world replayed the candidates, its truth scores the choice: the pick's gain over the "
        "recorded behaviour on the same windows, and the share of the best candidate's gain it leaves; then "
        "deployed over whole new dialogs of the fold's held-out persons, acting on its own choice as the agent "
        "does, its gain paired with the recorded behaviour's on the same dialogs, beside the memory ceiling's "
        "(what a classifier of the hidden opportunities from the last 5 s of states gains)."
        + _deployed_summary(exp.evaluations)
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


def _ceiling_deployed(e: Evaluation) -> TruthResult | None:
    ref = e.runs.get("reference")
    ceiling = None if ref is None else ref.policies.get("ceiling-memory")
    return None if ceiling is None else ceiling.deployed_acting


def _deployed_against_ceiling(e: Evaluation) -> tuple[str, str]:
    """(the pick's deployed gain with its interval, the memory ceiling's and the pick's share of it)."""
    s, ceiling = e.selected, _ceiling_deployed(e)
    if s is None or s.deployed_gain is None:
        return "", ""
    low, high = s.deployed_gain_low, s.deployed_gain_high
    mine = f"{s.deployed_gain:+.2f} [{low:+.2f}, {high:+.2f}] ({s.deployed_dialogs} dialogs)"
    if ceiling is None or ceiling.gain is None:
        return mine, ""
    share = f" ({100 * s.deployed_gain / ceiling.gain:.0f} %)" if ceiling.gain > 0 else ""
    return mine, f"{ceiling.gain:+.2f}{share}"


def _deployed_summary(evaluations: Sequence[Evaluation]) -> str:
    """One sentence over the folds: on how many the pick's deployed gain is above 0, its mean against the ceiling's."""
    picks = [(e.selected, _ceiling_deployed(e)) for e in evaluations if e.selected is not None]
    deployed = [(s, c) for s, c in picks if s.deployed_gain is not None and s.deployed_gain_low is not None]
    if not deployed:
        return ""
    above = sum(1 for s, _ in deployed if s.deployed_gain_low is not None and s.deployed_gain_low > 0)
    mean = float(np.mean([s.deployed_gain for s, _ in deployed]))
    text = f" Deployed, the pick gains more than the behaviour (95 %) on {above} of {len(deployed)} folds"
    text += f", {mean:+.2f} on average"
    ceilings = [c.gain for _, c in deployed if c is not None and c.gain is not None]
    if len(ceilings) == len(deployed) and np.mean(ceilings) > 0:
        text += f", {100 * mean / float(np.mean(ceilings)):.0f} % of the memory ceiling's mean {np.mean(ceilings):+.2f}"
    return text + "."


_Z95 = 1.959963984540054
_MEMORYLESS = ("mlp", "linear", "supervised")
_MEMORY = {
    "fc-lstm": "recurrent (LSTM)",
    "lstm2": "recurrent (LSTM)",
    "history": "4 s of past states",
    "leaky": "recurrent (leaky integrators)",
    "mlp": "none",
    "linear": "none",
    "supervised": "none",
}


def _memory_question(exp: _Experiment) -> Section:
    """The paper's question, as a user meets it: each run's own pick by off-policy evaluation, deployed."""
    gains: dict[str, list[TruthResult]] = {}
    rows = []
    for e in exp.evaluations:
        for name, pick in run_selections(e).items():
            acting = e.runs[name].policies[pick.policy].deployed_acting
            if acting is None or acting.gain is None or acting.gain_sem is None:
                continue
            gains.setdefault(name, []).append(acting)
            kind = e.runs[name].model
            rows.append((str(e.fold), name, kind, _MEMORY.get(kind, ""), pick.policy, _paired(acting)))
    header = columns("fold | run | network | memory | its pick by off-policy evaluation | deployed gain [95 % CI]")
    text = (
        "Does memory help, as the paper argues? Each run's own pick (chosen as the recommended policy is, among "
        "its supported policies), deployed over whole new dialogs of the fold's "
        "held-out persons acting on its own choice, its gain paired with the recorded behaviour's."
    )
    means = {name: _mean_gain(g) for name, g in gains.items() if len(g) == len(exp.evaluations)}
    kind_of = {spec.name: spec.model for spec in exp.config.models}
    families = (
        ("recurrent (LSTM)", ("fc-lstm", "lstm2")),
        ("recurrent (leaky integrators)", ("leaky",)),
        ("4 s history", ("history",)),
        ("memoryless", _MEMORYLESS),
    )
    for label, kinds in families:
        mine = {n: m for n, m in means.items() if kind_of.get(n) in kinds}
        if mine:
            best = max(mine, key=lambda n: mine[n][0])
            mean, low, high = mine[best]
            text += f" The best {label} run over the folds: {best}, {mean:+.2f} [{low:+.2f}, {high:+.2f}]."
    return Section("The paper's question: does memory help?", text, (Table(header, tuple(rows)),))


def _paired(t: TruthResult) -> str:
    assert t.gain is not None and t.gain_sem is not None
    return f"{t.gain:+.2f} [{t.gain - _Z95 * t.gain_sem:+.2f}, {t.gain + _Z95 * t.gain_sem:+.2f}] ({t.count} dialogs)"


def _mean_gain(truths: Sequence[TruthResult]) -> tuple[float, float, float]:
    """The mean of the folds' deployed gains and its 95 % interval (the folds' dialogs independent)."""
    gain = np.array([t.gain for t in truths], np.float64)
    sem = float(np.sqrt(np.sum(np.array([t.gain_sem for t in truths], np.float64) ** 2))) / len(truths)
    mean = float(gain.mean())
    return mean, mean - _Z95 * sem, mean + _Z95 * sem


def _interval(est: OPEResult) -> str:
    return f"{est.value:.2f} [{est.ci_low:.2f}, {est.ci_high:.2f}]" if np.isfinite(est.ci_low) else f"{est.value:.2f}"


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
        train_command(exp.train_config(s, k), "REPORT/work/dataset", f"REPORT/recomputed/runs/fold{k}/{s.name}")
        for s in specs
    )


def _evaluate_line(root: Path, folder: str, runs: list[str], dataset: str, fold: int, truth: bool) -> str:
    """The evaluation ``folder``/foldK (under REPORT) of ``runs`` with the settings it was made with (its
    evaluate.toml, where it wrote one), into REPORT/recomputed."""
    where = f"{folder}/fold{fold}"
    settings = f" --config REPORT/{where}/evaluate.toml" if (root / where / "evaluate.toml").exists() else ""
    listed = " ".join(f"REPORT/{run}" for run in runs)
    out = where.replace("work/", "recomputed/", 1)
    line = f"backchannel evaluate {listed} --dataset REPORT/{dataset} --fold {fold}{settings}"
    return f"{line}{' --truth' if truth else ''} --out REPORT/{out}"


def _paper_evaluate(exp: _Experiment, folder: str = "eval") -> str:
    """The evaluation of the first fold's runs (``eval``, or ``eval-paper``: the paper's protocol)."""
    k = exp.folds[0]
    runs = [f"work/runs/fold{k}/{s.name}" for s in exp.config.models]
    return _evaluate_line(exp.root, f"work/{folder}", runs, "work/dataset", k, folder == "eval" and exp.has_truth(k))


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
    lines = (*_train_lines(exp, exp.config.models), _paper_evaluate(exp))
    if exp.protocol is not None:
        lines += (_paper_evaluate(exp, "eval-paper"),)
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
                Commands((*_train_lines(exp, specs), _paper_evaluate(exp), _REDRAW)),
            ),
        )
    ]


def _pm(truth: TruthResult | None) -> str:
    return "" if truth is None else f"{truth.value:.2f} ± {truth.sem:.2f}"


_ESTIMATORS = columns(
    "estimator | fold | policies | bias | bias / mean truth | RMSE | Spearman | supported | Spearman, supported | "
    "pairs the truth resolves | ordered right | resolved pairs, supported | ordered right, supported | "
    "resolved pairs, supported, paired by window | ordered right, paired | "
    "bootstrap SE / spread | RMSE / spread | test data needed"
)


_ESTIMATOR_CELLS = (
    "{policies}|{bias:+.3g}|{relative_bias:+.1%}|{rmse:.3g}|{spearman:.2f}|{supported}|{spearman_supported:.2f}|"
    "{resolved_pairs}|{resolved_concordance:.0%}|{resolved_pairs_supported}|{resolved_concordance_supported:.0%}|"
    "{resolved_pairs_paired}|{resolved_concordance_paired:.0%}|"
    "{se_over_spread:.2f}|{rmse_over_spread:.2f}|{data_needed:.0f}×"
)
"""an estimator's row of _ESTIMATORS after its name and fold, the cells split at |"""


def _estimator_rows(evaluation: Evaluation) -> list[tuple[str, ...]]:
    """The truth table recomputed (older results lack the newer columns), with the paired columns as stored
    (they need the truth's per-window values); nan (nothing to score) as "–"."""
    stored: Any = evaluation.truth_table or {}
    unpaired = {"resolved_pairs_paired": float("nan"), "resolved_concordance_paired": float("nan")}
    rows = []
    for estimator, t in truth_table(evaluation).items():
        cells = _ESTIMATOR_CELLS.format(**(unpaired | stored.get(estimator, {}) | t)).split("|")
        rows.append((estimator, str(evaluation.fold), *("–" if "nan" in c else c for c in cells)))
    return rows


def _quality_row(evaluation: Evaluation) -> tuple[str, ...]:
    q: Any = evaluation.truth_quality
    ceiling = spearman_ceiling(q["split_half_spearman"])
    cells = (
        "{windows}|{rollouts}|{policies}|{spread:.3g}|{median_sem:.3g}|{sem_over_spread:.2f}|{split_half_spearman:.2f}"
    )
    return (str(evaluation.fold), *cells.format(**q).split("|"), f"{ceiling:.2f}")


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


def _ground_truth(exp: _Experiment, figures: Path) -> list[Section]:
    refereed = [e for e in exp.evaluations if e.truth_table is not None]
    if not refereed:
        return []
    plot_truth(refereed, figures / "truth.png")
    quality = Table(
        columns(
            "fold | windows | rollouts | policies | spread of true values | median SE | SE / spread | "
            "split-half Spearman | Spearman ceiling"
        ),
        tuple(_quality_row(e) for e in refereed if e.truth_quality),
    )
    estimators = Table(_ESTIMATORS, tuple(row for e in refereed for row in _estimator_rows(e)))
    rows, missed = [], []
    for e in refereed:
        r, m = _policy_rows(e)
        rows += r
        missed += m
    counted = sum(p.truth is not None for e in refereed for _, p in e.policies())
    policies = Table(
        columns(
            f"run | policy | laughs | {exp.head} [95 % CI] | true, same windows | inside the CI? | true, deployed | "
            "deployed, acting on its choice"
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
            (Figure("figures/truth.png"), quality, estimators, policies, Commands((_paper_evaluate(exp), _REDRAW))),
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
            (Figure("figures/calibration.png"), Commands((_paper_evaluate(exp), _REDRAW))),
        )
    ]


def _intro(root: Path, config: ReproduceConfig, corpus: str, folds: tuple[int, ...]) -> str:
    work = root / "work"
    sizes = {"paper": config.samples, "kinds": config.kinds.samples}
    samples = ", ".join(f"{sizes[name]:,} ({name})" for name in config.experiments)
    text = (
        f"Reproduced with `{config.command(corpus, 'REPORT')}`, where REPORT is this report's folder "
        f"(folds {','.join(map(str, folds))}; training samples per run: {samples}). Each section's "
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


def _gain(truth: TruthResult | None, behaviour: TruthResult | None) -> str:
    """A true value on the same windows as the gain over the behaviour's, with its 95 % interval."""
    if truth is None or behaviour is None:
        return ""
    gain, half = truth.value - behaviour.value, 1.96 * truth.sem
    return f"{gain:+.2f} [{gain - half:+.2f}, {gain + half:+.2f}]"


def _deployed(d: Deployment | None) -> str:
    return "" if d is None else f"{d.gain:+.2f} [{d.gain_low:+.2f}, {d.gain_high:+.2f}]"


def _shares(shares: Mapping[str, float] | None, kinds: tuple[str, ...]) -> str:
    return "" if shares is None else " / ".join(f"{100 * shares.get(k, float('nan')):.1f} %" for k in kinds)


def _kinds_selected(kinds: _Kinds) -> Section:
    """Per fold, the policy of several kinds that off-policy evaluation selects, against the best laugh-only
    one and the recorded behaviour: on the same windows and deployed over new dialogs."""
    rows = []
    for e, deployed in zip(kinds.evaluations, kinds.deployed, strict=True):
        s, b = e.selected, e.behavior.truth
        pick = None if s is None else e.runs[s.run].policies[s.policy]
        best = best_laugh_only(e)
        laugh = None if best is None or e.extra_truth is None else e.extra_truth[best]
        mine, theirs = deployed.get("selected"), deployed.get("laughs only")
        beats = mine is not None and theirs is not None and mine.gain_low > 0 and mine.gain > theirs.gain
        rows.append(
            (
                str(e.fold),
                "none supported" if s is None else f"{s.run} / {s.policy}",
                "" if s is None else _interval(s.estimate),
                "" if pick is None else _shares(pick.realised_share, e.kinds),
                _gain(None if pick is None else pick.truth, b),
                _deployed(mine),
                (best or "").removeprefix(LAUGHS),
                _gain(laugh, b),
                _deployed(theirs),
                _deployed(deployed.get("oracle")),
                "yes" if beats else "no",
            )
        )
    e = kinds.evaluations[0]
    header = columns(
        f"fold | selected policy of several kinds | {e.headline_estimator} [95 % CI] | its shares "
        f"({' / '.join(e.kinds)}) | true gain, same windows [95 % CI] | deployed gain [95 % CI] | best laugh-only "
        "policy (by the truth) | its true gain, same windows | its deployed gain | oracle of five kinds, deployed "
        "gain | beats both, deployed"
    )
    w = kinds.experiment.world or SimConfig()
    text = (
        'Policies that choose among laugh, nod, head shake, smile and "mm-hmm" (docs/kinds.md), in the simulated '
        f"world of five kinds ({w.dialogs} dialogs of {w.minutes:g} min), with a dataset "
        "of the five kinds and one of laughs alone built from its corpus and the same learners on both. Per fold, "
        "the policy of several kinds selected by off-policy evaluation alone (as the recommended policy is "
        "chosen), and the best laugh-only learned policy by the truth on "
        "the same windows (each laugh run's greedy and best rate policy, replayed in the world of five kinds). "
        "Gains are over the recorded behaviour: on the same windows, and deployed over "
        f"{kinds.experiment.deployed_dialogs} new dialogs of new persons, acting on their own choice, paired "
        "with the behaviour on the same dialogs. "
        "It beats both where its deployed gain's interval lies above 0 and its gain exceeds the laugh-only one's."
    )
    return Section("Beyond laughs: the selected policy of several kinds", text, (Table(header, tuple(rows)),))


def _kinds_lines(kinds: _Kinds) -> tuple[str, ...]:
    """The first fold's trainings and evaluations, as made (``backchannel train`` has no option for
    decision transitions: those runs are recomputed by the experiment's own command)."""
    e, k = kinds.experiment, kinds.folds[0]
    lines = []
    for dataset, _ in e.datasets:
        for s in e.models:
            if s.transitions == "step":
                out = f"REPORT/recomputed/kinds/{e.runs(dataset)}/fold{k}/{s.name}"
                lines.append(train_command(e.train_config(s, k), f"REPORT/work/kinds/{dataset}", out))
    for stage in e.stages:
        runs = [f"work/kinds/{e.runs(stage.dataset)}/fold{k}/{s.name}" for s in e.models]
        where = f"work/kinds/{stage.folder}"
        lines.append(_evaluate_line(kinds.root, where, runs, f"work/kinds/{stage.dataset}", k, k in stage.truth_folds))
    return (*lines, _REDRAW)


def _kinds_truth(kinds: _Kinds, figures: Path) -> Section:
    """Every estimator against the truth over the policies of several kinds; the data's and the pick's
    shares of each kind; the oracles, the laugh-only policies and the references on the same windows."""
    plot_truth(list(kinds.evaluations), figures / "kinds_truth.png")
    estimators = Table(_ESTIMATORS, tuple(row for e in kinds.evaluations for row in _estimator_rows(e)))
    kinds_of = kinds.evaluations[0].kinds
    shares, beside = [], []
    for e in kinds.evaluations:
        shares.append((str(e.fold), "recorded behaviour", _shares(e.data_action_share, kinds_of)))
        if e.selected is not None:
            pick = e.runs[e.selected.run].policies[e.selected.policy]
            shares.append((str(e.fold), f"{e.selected.run} / {pick.name}", _shares(pick.realised_share, kinds_of)))
        b = e.behavior.truth
        references = [(p.name, p.truth) for run, p in e.policies() if run.is_reference]
        for name, t in [*(e.extra_truth or {}).items(), *references]:
            beside.append((str(e.fold), name, _pm(t), _gain(t, b)))
    text = (
        "The headline estimate of every policy of several kinds (greedy, at a share of the ready steps, each kind "
        "alone) against its truth on the same windows, and each estimator's agreement with the truth. Beside "
        "them, without estimates, the oracles that see the user's openings (of five kinds, of laughs only, and "
        "timing right with the wrong kind), the laugh-only learned policies and the references, replayed on the "
        "same windows."
    )
    return Section(
        "Beyond laughs: the estimates against the truth, the kinds, the oracles",
        text,
        (
            Figure("figures/kinds_truth.png"),
            estimators,
            Table(("fold", "policy", f"share of the steps ({' / '.join(kinds_of)})"), tuple(shares)),
            Table(("fold", "beside", "true, same windows", "gain over the behaviour [95 % CI]"), tuple(beside)),
            Commands(_kinds_lines(kinds)),
        ),
    )
