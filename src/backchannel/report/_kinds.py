"""Beyond laughs: the experiment of several backchannel kinds, end to end, resumable (``backchannel beyond-laughs``).

Reads top to bottom, each stage resumable (its output is its marker):

1. the simulated world of five kinds (``SimConfig(kinds=ACTION_KINDS)``: nods welcome after a plain
   turn, head shakes after a negative statement, "mm-hmm" in a turn-internal pause, smiles while a
   joke is told, laughs after it) written as a corpus;
2. two datasets of it: the five kinds (``[kinds] actions = [...]``) and laughs alone (the paper's);
3. per fold, the same learners trained on both (MLP: supervised, Double DQN, CQL);
4. per fold, every K-kind policy (greedy, rate, each kind alone) estimated off-policy and its truth
   replayed on the same windows, beside the laugh-only learned policies and the oracles
   (:func:`backchannel.evaluate.evaluate_kinds`);
5. per fold, the headline policies deployed over new dialogs: the behaviour, the K-kind policy the
   headline estimator ranks first, the one the truth ranks first, the best laugh-only learned
   policy (by the truth), and the oracles;
6. ``OUT/beyond_laughs.md`` (the section "beyond laughs" of the report), ``beyond_laughs.json`` and
   ``beyond_laughs.png``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_write_text

__all__ = ["QUICK_KINDS", "BeyondLaughsConfig", "beyond_laughs"]


@dataclass(frozen=True)
class BeyondLaughsConfig:
    """The size of the experiment."""

    dialogs: int = 60
    minutes: float = 3.0
    folds: int = 5
    """the first this many of the 5 leave-one-session-out folds"""
    samples: int = 1_000_000
    """training transitions per run (the paper's)"""
    learners: tuple[str, ...] = ("supervised", "double-dqn", "cql", "supervised@decision", "double-dqn@decision")
    """MLP learners on both datasets; ``@decision``: on decision transitions (the semi-MDP of bouts)"""
    deploy_dialogs: int = 20
    truth_per_trajectory: int = 8
    seed: int = 0
    workers: int | None = None


QUICK_KINDS = BeyondLaughsConfig(
    dialogs=20, minutes=1.5, folds=2, samples=100_000, deploy_dialogs=8, truth_per_trajectory=4
)


def _train_config(learner: str, fold: int, samples: int) -> Any:
    """The run of ``learner`` (supervised, dqn, double-dqn, cql, bcq; ``@decision``: on decision transitions)."""
    from backchannel.learn import LearnerConfig, TrainConfig

    name, _, transitions = learner.partition("@")
    common: dict[str, Any] = {
        "fold": fold,
        "samples": samples,
        "eval_every": samples,
        "checkpoint_every": samples,
        "transitions": transitions or "step",
    }
    if name == "supervised":
        return TrainConfig(model="supervised", **common)
    return TrainConfig(model="mlp", learner=LearnerConfig(kind=name), **common)  # type: ignore[arg-type]


def _laugh_candidates(runs: list[Path], dataset: Path, fold: int) -> dict[str, Any]:
    """The laugh-only learned policies of each laugh run: greedy and at 1x and 2x the data's laugh rate."""
    from backchannel.actions import ActionModel, gate_trace
    from backchannel.dataset import Dataset
    from backchannel.learn import NetworkPolicy, load_policy, q_values, target_policies

    ds = Dataset(dataset)
    test, train = ds.split(fold, "test"), ds.split(fold, "train")
    train_rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train])
    model = ActionModel.fit(np.asarray(ds.actions[train_rows]), np.array([t.length for t in train]))
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in test])
    lengths = np.array([t.length for t in test])
    actions = np.asarray(ds.actions[rows])
    current, _, silent = gate_trace(actions, lengths)
    ready = model.ready(current, silent)
    rate = float(np.mean(actions))
    out: dict[str, Any] = {}
    for run in runs:
        net = load_policy(run)
        for policy in target_policies(q_values(net, ds, test), ready, model, fractions=(rate, 2 * rate)):
            label = "greedy" if policy.kind == "greedy" else ("rate x1" if policy.fraction == rate else "rate x2")
            out[f"laughs only: {run.name.split('-fold')[0]} {label}"] = NetworkPolicy(net, model, choice=policy)
    return out


def _fold(
    out: Path,
    config: BeyondLaughsConfig,
    fold: int,
    kinds_ds: Path,
    laugh_ds: Path,
    log: Callable[[str], None],
    progress: bool,
) -> dict[str, Any]:
    from backchannel.actions import ActionsConfig, KindModel, KindsConfig
    from backchannel.dataset import Dataset
    from backchannel.evaluate import EvaluateConfig, evaluate_runs, load_results
    from backchannel.learn import train_many
    from backchannel.sim import Oracle

    runs: dict[str, list[Path]] = {"kinds": [], "laugh": []}
    for key, path in (("kinds", kinds_ds), ("laugh", laugh_ds)):
        todo = []
        for learner in config.learners:
            run = out / "runs" / key / f"{learner.replace('@', '-')}-fold{fold}"
            runs[key].append(run)
            if not (run / "model" / "model.json").is_file():
                todo.append((run, _train_config(learner, fold, config.samples)))
        if todo:
            log(f"fold {fold}: training {len(todo)} runs on the {key} dataset")
            train_many(path, todo, resume=True, tensorboard=False, workers=config.workers, threads=1, progress=progress)
    eval_dir = out / "eval" / f"fold{fold}"
    laughs: dict[str, Any] = {}  # the laugh-only candidates, scored once for both stages below
    if (eval_dir / "results.json").is_file():
        results: dict[str, Any] = load_results(eval_dir).to_dict()
    else:
        ds = Dataset(kinds_ds)
        train = ds.split(fold, "train")
        rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in train])
        codes, lengths, speaking = (
            np.asarray(ds.actions[rows]),
            np.array([t.length for t in train]),
            ds.agent_speaking(rows),
        )
        model = KindModel.fit(
            codes, lengths, speaking, config=ActionsConfig().with_kinds(ds.kinds), step_s=train[0].step_s
        )
        laugh = model.kinds.actions.index("laugh")
        laugh_model = KindModel(KindsConfig(), base_onset=(model.base_onset[laugh],), lengths=(model.lengths[laugh],))
        laughs = _laugh_candidates(runs["laugh"], laugh_ds, fold)
        extra = {
            "oracle: 5 kinds": Oracle(model=model, onset=4 * model.config.onset_rate),
            "oracle: laughs only": Oracle(model=laugh_model, onset=4 * laugh_model.config.onset_rate),
            "oracle timing, wrong kind": Oracle(model=model, onset=4 * model.config.onset_rate, wrong=True),
            **laughs,
        }
        shares = (0.02, 0.05, 0.1, 0.3)
        evaluation = EvaluateConfig(
            estimators=("causal_wis", "trajectory_wis", "step_wis", "behavior_value"),
            fractions=shares,
            truth_fractions=shares,
            truth_per_trajectory=config.truth_per_trajectory,
            deployed_dialogs=0,
            truth_workers=1,
            progress=progress,
        )
        results = evaluate_runs(
            runs["kinds"], kinds_ds, fold, eval_dir, evaluation, truth=True, extra=extra, log=log
        ).to_dict()
    deployed_path = eval_dir / "deployed.json"
    if not deployed_path.is_file():
        laughs = laughs or _laugh_candidates(runs["laugh"], laugh_ds, fold)
        deployed = _deploy(results, runs["kinds"], laughs, kinds_ds, fold, config, log, progress)
        atomic_write_text(deployed_path, json.dumps(deployed, indent=1) + "\n")
    results["deployed"] = json.loads(deployed_path.read_text())
    return results


def _learned(results: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        (run, name, record)
        for run, entry in results["runs"].items()
        if run != "reference"
        for name, record in entry["policies"].items()
    ]


@dataclass(frozen=True)
class _Picks:
    ope: tuple[str, str]
    truth: tuple[str, str]
    laugh: str


def _picks(results: dict[str, Any]) -> _Picks:
    """The K-kind policy the headline ranks first (supported only), the truth's first, the best laugh-only."""
    headline = results["headline_estimator"]
    learned = _learned(results)
    supported = [x for x in learned if x[2]["estimates"][headline].get("supported", True)] or learned
    by_estimate = max(supported, key=lambda x: x[2]["estimates"][headline]["value"])
    by_truth = max(learned, key=lambda x: x[2]["truth"]["value"])
    laughs = {k: v for k, v in results.get("extra_truth", {}).items() if k.startswith("laughs only")}
    best_laugh = max(laughs, key=lambda k: laughs[k]["value"]) if laughs else ""
    return _Picks((by_estimate[0], by_estimate[1]), (by_truth[0], by_truth[1]), best_laugh)


def _headline_vs_truth(t: dict[str, Any]) -> dict[str, Any]:
    """The headline's row of the truth table under the names this report reads."""
    keys = {"spearman": "spearman", "spearman_supported": "spearman_supported", "supported_policies": "supported"}
    keys |= {"rmse": "rmse", "resolved_pairs": "resolved_pairs", "resolved_ordered_right": "resolved_concordance"}
    return {mine: t[theirs] for mine, theirs in keys.items()} | {"bias_percent": 100 * t["relative_bias"]}


def _supported_spearman(results: dict[str, Any]) -> dict[str, Any]:
    """Spearman of the headline against the truth over the supported K-kind policies (flagged ones aside)."""
    from backchannel.evaluate import spearman

    h = results["headline_estimator"]
    records = [rec for _, _, rec in _learned(results)] + list(results["runs"]["reference"]["policies"].values())
    ok = [rec for rec in records if rec["estimates"][h].get("supported", True)]
    rho = spearman([rec["estimates"][h]["value"] for rec in ok], [rec["truth"]["value"] for rec in ok])
    return {"spearman_supported": rho, "supported_policies": len(ok)}


def _deploy(
    results: dict[str, Any],
    kind_runs: list[Path],
    laughs: dict[str, Any],
    kinds_ds: Path,
    fold: int,
    config: BeyondLaughsConfig,
    log: Callable[[str], None],
    progress: bool,
) -> dict[str, Any]:
    """The headline policies acting on their choices over new dialogs of the test session(s)."""
    from backchannel.actions import KindModel
    from backchannel.dataset import Dataset
    from backchannel.evaluate._truth import _places, simulated_origin
    from backchannel.learn import Choice, NetworkPolicy, load_policy
    from backchannel.sim import Oracle
    from backchannel.sim._truth import deployed_values_many

    ds = Dataset(kinds_ds)
    origin = simulated_origin(ds)
    model = KindModel.from_dict(results["action_model"])
    picks = _picks(results)
    by_run = {p.name: p for p in kind_runs}
    policies: dict[str, Any] = {"behaviour": None}
    for label, (run, name) in (("ope", picks.ope), ("truth", picks.truth)):
        rec = results["runs"][run]["policies"][name]
        only = model.names.index(name[len("only-") :]) if name.startswith("only-") else 0
        choice = Choice(name, "rate" if rec["kind"] == "rate" else "greedy", rec["threshold"], only)
        net = load_policy(by_run[run])
        policies[f"5 kinds: {run} {name} (first by {label})"] = NetworkPolicy(
            net, model, choice=choice, deterministic=True
        )
    if picks.laugh:
        best = laughs[picks.laugh]
        best.deterministic = True
        policies[f"{picks.laugh} (best laugh-only by truth)"] = best
    policies["oracle: 5 kinds"] = Oracle(model=model, onset=4 * model.config.onset_rate)
    sessions = sorted({place.session for place in _places(ds.split(fold, "test"), origin.config)})
    log(f"fold {fold}: {len(policies)} policies deployed over {config.deploy_dialogs} new dialogs")
    values = deployed_values_many(
        list(policies.values()),
        config=origin.config,
        dialogs=config.deploy_dialogs,
        seed=origin.seed + 1000 + fold,
        sessions=sessions,
        reward=ds.reward_config,
        progress=progress,
    )
    out = {}
    for name, v in zip(policies, values, strict=True):
        gain = v - values[0]
        out[name] = {
            "value": float(v.mean()),
            "gain": float(gain.mean()),
            "gain_sem": float(gain.std(ddof=1) / np.sqrt(len(gain))) if len(gain) > 1 else float("nan"),
            "dialogs": len(v),
        }
    return out


def _section(folds: list[dict[str, Any]], config: BeyondLaughsConfig) -> tuple[str, dict[str, Any]]:
    """The markdown section and its summary numbers."""
    lines = [
        "## Beyond laughs",
        "",
        f"The world of five kinds ({config.dialogs} dialogs of {config.minutes:g} min; "
        f"{', '.join(config.learners)} on MLPs, {config.samples:,} samples; `backchannel beyond-laughs`). "
        "Truth: the mean value of a window (200 steps) replayed in the simulator from the same recorded "
        "states, as the behaviour value plus the paired gain; deployed: acting on its choices over new "
        "dialogs of the test session, the gain over the behaviour on the same dialogs.",
        "",
    ]
    summary: dict[str, Any] = {"folds": []}
    for r in folds:
        fold = r["fold"]
        h = r["headline_estimator"]
        picks = _picks(r)
        share = r["data_action_share"]
        lines += [
            f"### Fold {fold}",
            "",
            "The data's action shares: " + ", ".join(f"{k} {share[k]:.2%}" for k in r["actions"]) + ".",
            "",
            f"| policy | realised shares ({' / '.join(r['actions'][1:])}) | {h} | ESS | truth ± SE |",
            "|---|---|---|---|---|",
        ]
        for run, name, rec in _learned(r) + [
            ("reference", n, rec) for n, rec in r["runs"]["reference"]["policies"].items()
        ]:
            shares = rec.get("realised_share")
            s = " / ".join(f"{shares[k]:.1%}" for k in r["actions"][1:]) if shares else ""
            e = rec["estimates"][h]
            t = rec["truth"]
            flag = "" if e.get("supported", True) else " (unsupported)"
            lines.append(
                f"| {run} {name} | {s} | {e['value']:.2f}{flag} | {e['ess_last']:.0f} | "
                f"{t['value']:.2f} ± {t['sem']:.2f} |"
            )
        behaviour = r["behavior"]["truth"]["value"]
        lines.append(f"| behaviour (the data) | | {r['behavior']['value']['value']:.2f} | | {behaviour:.2f} |")
        for name, t in r.get("extra_truth", {}).items():
            lines.append(f"| {name} | | | | {t['value']:.2f} ± {t['sem']:.2f} |")
        q, hv = r["truth_quality"], r.get("headline_vs_truth") or _headline_vs_truth(r["truth_table"][h])
        if "spearman_supported" not in hv:  # an evaluation from before the supported-only figure
            hv = {**hv, **_supported_spearman(r)}
        ope_pick = r["runs"][picks.ope[0]]["policies"][picks.ope[1]]
        laugh_best = r["extra_truth"].get(picks.laugh, {"value": float("nan"), "sem": float("nan")})
        lines += [
            "",
            f"The headline against the truth over the {len(_learned(r)) + 2} K-kind policies: Spearman "
            f"**{hv['spearman']:+.2f}**, over the {hv['supported_policies']} it supports "
            f"**{hv['spearman_supported']:+.2f}** (the truth's ceiling {q['spearman_ceiling']:.2f}, split-half "
            f"{q['split_half_spearman']:.2f}), bias {hv['bias_percent']:+.1f} %, RMSE {hv['rmse']:.2f} against a "
            f"spread of {q['spread']:.2f}; "
            + (
                f"{hv['resolved_ordered_right']:.0%} of the {hv['resolved_pairs']} pairs the truth resolves "
                "ordered right."
                if hv["resolved_pairs"]
                else "the truth resolves no pair of them."
            ),
            "",
            f"The K-kind policy the headline ranks first ({picks.ope[0]} {picks.ope[1]}): truth "
            f"**{ope_pick['truth']['value']:.2f}** against the best laugh-only learned policy's "
            f"{laugh_best['value']:.2f} ({picks.laugh}) and the behaviour's {behaviour:.2f}.",
            "",
            "| deployed | value | gain over the behaviour ± SE |",
            "|---|---|---|",
        ]
        for name, d in r["deployed"].items():
            lines.append(f"| {name} | {d['value']:.2f} | {d['gain']:+.2f} ± {d['gain_sem']:.2f} |")
        lines.append("")
        summary["folds"].append(
            {
                "fold": fold,
                "spearman": hv["spearman"],
                "spearman_supported": hv["spearman_supported"],
                "supported_policies": hv["supported_policies"],
                "ceiling": q["spearman_ceiling"],
                "bias_percent": hv["bias_percent"],
                "ope_pick": list(picks.ope),
                "ope_pick_truth": ope_pick["truth"]["value"],
                "ope_pick_shares": {k: ope_pick["realised_share"][k] for k in r["actions"]},
                "best_laugh_only": picks.laugh,
                "best_laugh_only_truth": laugh_best["value"],
                "behaviour_truth": behaviour,
                "beats_laughs_and_behaviour": bool(ope_pick["truth"]["value"] > max(laugh_best["value"], behaviour)),
            }
        )
    met = [f["beats_laughs_and_behaviour"] for f in summary["folds"]]
    rho = [f["spearman"] for f in summary["folds"]]
    rho_ok = [f["spearman_supported"] for f in summary["folds"]]
    lines += [
        "### The goals",
        "",
        f"- The K-kind policy chosen by the headline beats the best laugh-only learned policy and the behaviour "
        f"(window truth) on **{sum(met)} of {len(met)}** folds.",
        f"- The headline ranks the K-kind policies with Spearman {', '.join(f'{x:+.2f}' for x in rho)}; "
        f"the supported ones {', '.join(f'{x:+.2f}' for x in rho_ok)} (goal: >= 0.9 on every fold).",
        "",
    ]
    return "\n".join(lines), summary


def _figure(folds: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(folds))
    rows = -(-len(folds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.4 * rows), squeeze=False)
    for ax in axes.flat[len(folds) :]:
        ax.set_visible(False)
    for ax, r in zip(axes.flat, folds, strict=False):
        h = r["headline_estimator"]
        records = [rec for _, _, rec in _learned(r)] + list(r["runs"]["reference"]["policies"].values())
        est = np.array([rec["estimates"][h]["value"] for rec in records])
        tru = np.array([rec["truth"]["value"] for rec in records])
        ok = np.array([rec["estimates"][h].get("supported", True) for rec in records])
        ax.scatter(tru[ok], est[ok], s=18, color="#1e88e5", label="K-kind policies")
        ax.scatter(tru[~ok], est[~ok], s=18, facecolors="none", edgecolors="#1e88e5", label="(unsupported)")
        lo, hi = float(min(est.min(), tru.min())), float(max(est.max(), tru.max()))
        ax.plot([lo, hi], [lo, hi], color="#999", lw=1, ls="--")
        for name, t in r.get("extra_truth", {}).items():
            color = "#e53935" if name.startswith("oracle") else "#43a047"
            ax.axvline(t["value"], color=color, lw=0.8, alpha=0.6)
        ax.axvline(r["behavior"]["truth"]["value"], color="black", lw=1.2, label="behaviour")
        ax.set_xlabel("true value (same windows)")
        ax.set_ylabel(f"{h} estimate")
        ax.set_title(f"fold {r['fold']}: red oracles, green laugh-only learned", fontsize=9)
    axes[0][0].legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def _claim(root: Path, config: BeyondLaughsConfig) -> None:
    """Make ``root`` this experiment's folder, or refuse one that is something else (its identity, the
    config less the worker count, is stamped in ``experiment.json`` so a rerun resumes only its own)."""
    import dataclasses

    from backchannel.errors import CheckpointError, ParameterError

    if root.exists() and not root.is_dir():
        raise ParameterError(f"{root}: --out must be a folder, found a file")
    identity = json.loads(json.dumps({"beyond_laughs": dataclasses.replace(config, workers=None).__dict__}))
    stamp = root / "experiment.json"
    if stamp.is_file():
        try:
            same = json.loads(stamp.read_text()) == identity
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            same = False
        if not same:
            raise CheckpointError(f"{stamp}: holds another experiment (other size or learners); choose another --out")
        return
    if root.is_dir() and any(root.iterdir()):
        raise CheckpointError(f"{root}: exists and holds no beyond-laughs experiment; choose another --out")
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_text(stamp, json.dumps(identity, indent=1, sort_keys=True) + "\n")


def beyond_laughs(
    out: str | os.PathLike[str],
    config: BeyondLaughsConfig | None = None,
    *,
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> Path:
    """Run the experiment of several kinds into ``out`` (resuming what is there); returns ``out/beyond_laughs.md``.

    ``progress`` shows bars over the corpus, the trainings, the truth's replays and the deployments."""
    from backchannel.actions import ACTION_KINDS, KindsConfig
    from backchannel.dataset import DatasetConfig, build_dataset
    from backchannel.sim import SimConfig, simulate_corpus
    from backchannel.sim._corpus import _complete

    c = config or BeyondLaughsConfig()
    root = Path(out)
    _claim(root, c)
    world = SimConfig(kinds=ACTION_KINDS, dialogs=c.dialogs, minutes=c.minutes)
    log(f"1. the world of five kinds: {c.dialogs} dialogs of {c.minutes:g} min")
    corpus = root / "corpus"
    if not _complete(corpus, world, c.seed):
        simulate_corpus(corpus, config=world, seed=c.seed, workers=c.workers, overwrite=True, progress=progress)
    log("2. datasets: five kinds, laughs only")
    kinds_config = DatasetConfig(kinds=KindsConfig(actions=ACTION_KINDS))
    kinds_ds = build_dataset(
        corpus, root / "dataset-kinds", config=kinds_config, workers=c.workers, warn=log, progress=progress
    )
    laugh_ds = build_dataset(corpus, root / "dataset-laugh", workers=c.workers, warn=lambda _: None, progress=progress)
    folds = []
    for fold in range(c.folds):
        log(f"3-5. fold {fold}")
        folds.append(_fold(root, c, fold, kinds_ds, laugh_ds, log, progress))
    text, summary = _section(folds, c)
    _figure(folds, root / "beyond_laughs.png")
    text += "\n![the headline against the truth](beyond_laughs.png)\n"
    atomic_write_text(root / "beyond_laughs.json", json.dumps({"config": c.__dict__, **summary}, indent=1) + "\n")
    atomic_write_text(root / "beyond_laughs.md", text)
    log(f"6. {root / 'beyond_laughs.md'}")
    return root / "beyond_laughs.md"
