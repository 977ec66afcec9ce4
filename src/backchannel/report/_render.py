"""The report of a reproduction: figures and tables from ``REPORT/work``, as ``report.md`` and ``index.html``.

Everything here reads what the experiment wrote (training metrics, evaluation results), so
``backchannel report REPORT`` redraws it without recomputing anything, and every number it shows
comes from a file whose command the report prints.
"""

from __future__ import annotations

import csv
import html
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from backchannel._io import atomic_savefig, atomic_write, atomic_write_text
from backchannel.errors import CheckpointError
from backchannel.evaluate import spearman_ceiling, truth_table

__all__ = ["PAPER", "render_report"]

PAPER = {"fc-lstm-80": 30.7, "mlp": 24.8, "batch data": 21.47}
"""the paper's OPE values (its Fig. 4): the best FC-LSTM and MLP policies, and the batch data"""


def _metrics(run: Path) -> dict[str, np.ndarray]:
    with (run / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r["status"] == "ok"]
    keys = ("samples", "train_bellman_residual", "test_bellman_residual", "train_mean_q", "test_mean_q")
    return {k: np.array([float(r[k]) for r in rows]) for k in keys}


def _curves(work: Path, names: list[str], folds: list[int], key: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per run name, samples and the mean of ``key`` over the folds (on the samples all folds share)."""
    out = {}
    for name in names:
        series = [
            _metrics(work / "runs" / f"fold{k}" / name) for k in folds if (work / "runs" / f"fold{k}" / name).exists()
        ]
        series = [s for s in series if len(s["samples"])]
        if not series:
            continue
        n = min(len(s["samples"]) for s in series)
        out[name] = (series[0]["samples"][:n], np.mean([s[key][:n] for s in series], axis=0))
    return out


def _line_figure(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], ylabel: str, title: str, path: Path, log: bool
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, (name, (x, y)) in enumerate(curves.items()):
        ax.plot(x, y, color=f"C{i % 10}", label=name)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("training samples")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120)
    plt.close(fig)


def _head(results: dict[str, Any]) -> str:
    """The estimator an evaluation leads with (the paper's step-WIS for evaluations that name none)."""
    return str(results.get("headline_estimator", "step_wis"))


def _best_rate(results: list[dict[str, Any]], name: str) -> tuple[float, float, float]:
    """The best mean (over folds) step-WIS value over the swept laugh rates, its laugh fraction, and the spread."""
    per_policy: dict[str, list[tuple[float, float]]] = {}
    for r in results:
        entry = r["runs"].get(name)
        if entry is None:
            continue
        for pname, record in entry["policies"].items():
            if record["kind"] == "rate":
                per_policy.setdefault(pname, []).append((record["estimates"][_head(r)]["value"], record["fraction"]))
    if not per_policy:
        return float("nan"), float("nan"), float("nan")
    means = {p: np.mean(np.array(v), axis=0) for p, v in per_policy.items()}
    best = max(means, key=lambda p: means[p][0])
    values = np.array(per_policy[best])[:, 0]
    return float(means[best][0]), float(means[best][1]), float(values.std(ddof=1)) if len(values) > 1 else 0.0


def _plot_truth(results: list[dict[str, Any]], path: Path) -> None:
    """The headline estimate (with its interval) against each policy's true value on the same windows.

    One panel per fold. Open markers: estimates flagged unsupported; squares: the reference policies
    and the batch data. The deployed values answer another question and are not drawn against these.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5.2 * len(results) + 2.4, 4.6), squeeze=False, sharey=True)
    seen: dict[str, Any] = {}
    for ax, r in zip(axes[0], results, strict=True):
        head = _head(r)
        xs: list[float] = []
        b = r["behavior"]
        if "truth" in b:
            ax.plot(b["truth"]["value"], b["value"]["value"], "s", color="k", ms=7)
            ax.annotate(
                "batch",
                (b["truth"]["value"], b["value"]["value"]),
                fontsize=7,
                xytext=(4, -9),
                textcoords="offset points",
            )
            xs.append(b["truth"]["value"])
        names = [n for n in r["runs"] if n != "reference"]
        for name, entry in r["runs"].items():
            color = "k" if name == "reference" else f"C{names.index(name) % 10}"
            for pname, record in entry["policies"].items():
                if "truth" not in record or head not in record["estimates"]:
                    continue
                e, t = record["estimates"][head], record["truth"]
                low = e["ci_low"] if e["ci_low"] is not None else e["value"]
                high = e["ci_high"] if e["ci_high"] is not None else e["value"]
                marker = "s" if name == "reference" else ("o" if record["kind"] == "greedy" else ".")
                handle = ax.errorbar(
                    t["value"],
                    e["value"],
                    xerr=1.96 * t["sem"] if np.isfinite(t["sem"]) else None,
                    yerr=[[e["value"] - low], [high - e["value"]]],
                    fmt=marker,
                    mfc=None if e.get("supported", True) else "none",
                    color=color,
                    alpha=0.8,
                    elinewidth=0.7,
                )
                if name == "reference":
                    ax.annotate(pname, (t["value"], e["value"]), fontsize=7, xytext=(4, 3), textcoords="offset points")
                else:
                    seen.setdefault(name, handle)
                xs.append(t["value"])
        if xs:
            lo, hi = min(xs) - 1, max(xs) + 1
            ax.plot([lo, hi], [lo, hi], color="0.5", lw=0.8, ls="--")
        ax.set_xlabel("true value on the same windows")
        ax.set_title(f"fold {r['fold']}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"{_head(results[0])} estimate [95 % CI]")
    if seen:
        fig.legend(
            list(seen.values()), list(seen), loc="center left", bbox_to_anchor=(0.995, 0.5), fontsize=7, frameon=False
        )
    fig.suptitle(
        "Off-policy estimates against the simulated world's truth "
        "(large: greedy, small: laugh-rate, open: unsupported, squares: references)",
        fontsize=10,
    )
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _table_md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _table_html(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def render_report(out: str | os.PathLike[str], *, command: str | None = None) -> Path:
    """Write ``report.md``, ``index.html`` and the PNGs of the experiment in ``out/work``; returns index.html.

    ``command`` is the command the report says recomputes it; by default the one that made the
    experiment, as ``reproduce`` stamped it in ``work/experiment.json``.
    """
    from backchannel.evaluate._figures import plot_ope_protocols, plot_ope_sweep

    root = Path(out)
    work = root / "work"
    if not (work / "experiment.json").exists():
        raise CheckpointError(f"{root}: no experiment here (work/experiment.json is missing)")
    experiment = json.loads((work / "experiment.json").read_text())
    if command is None:  # as reproduce stamped it; a stamp from before the command: the full experiment's
        corpus = experiment.get("corpus", "sim")
        command = experiment.get("command", f"backchannel reproduce --corpus {corpus} --out REPORT")
    specs = experiment["config"]["models"]
    folds = sorted(int(p.name[4:]) for p in (work / "eval").glob("fold*") if (p / "results.json").exists())
    if not folds:
        raise CheckpointError(f"{root}: no fold has been evaluated yet; run reproduce first")
    results = [json.loads((work / "eval" / f"fold{k}" / "results.json").read_text()) for k in folds]
    paper_names = [s["name"] for s in specs if s["section"] == "paper"]
    conservative = [s["name"] for s in specs if s["section"] == "conservative"]
    figures = root / "figures"
    figures.mkdir(exist_ok=True)
    sections: list[tuple[str, str, list[tuple[str, str]]]] = []  # (title, markdown text, [(kind, payload)])

    # the paper's figures 2 and 3: training curves
    q_names = [n for n in paper_names if n != "supervised"]
    _line_figure(
        _curves(work, q_names, folds, "test_bellman_residual"),
        "Bellman residual (eq. 5), test split",
        f"Bellman residual against training samples (mean of {len(folds)} folds)",
        figures / "bellman_residual.png",
        log=True,
    )
    _line_figure(
        _curves(work, q_names, folds, "test_mean_q"),
        "mean Q(s, a), test split",
        f"Mean Q against training samples (mean of {len(folds)} folds)",
        figures / "mean_q.png",
        log=False,
    )
    paper_models = [{**r, "runs": {n: r["runs"][n] for n in paper_names if n in r["runs"]}} for r in results]
    protocol = [work / "eval-paper" / f"fold{k}" / "results.json" for k in folds]
    panels = [
        (f"laugh bouts, {_head(results[0])}, truth as open marks ({len(folds)} folds)", paper_models, _head(results[0]))
    ]
    if all(p.exists() for p in protocol):
        paper = [json.loads(p.read_text()) for p in protocol]
        paper = [{**r, "runs": {n: r["runs"][n] for n in paper_names if n in r["runs"]}} for r in paper]
        panels.insert(0, ("the paper's protocol: per-step 0.95 / 0.05, kNN, step-wise WIS", paper, "step_wis"))
    plot_ope_protocols(panels, figures / "ope.png")
    if conservative:
        keep = ["mlp", "fc-lstm-80", *conservative]
        plot_ope_sweep(
            [{**r, "runs": {n: r["runs"][n] for n in keep if n in r["runs"]}} for r in results],
            figures / "ope_conservative.png",
            estimator=_head(results[0]),
            title=f"Conservative learners against DQN: {_head(results[0])}",
        )
    calibration = work / "eval" / f"fold{folds[0]}" / "calibration.png"
    if calibration.exists():
        atomic_write(figures / "calibration.png", lambda tmp: shutil.copyfile(calibration, tmp))

    fold_list = ",".join(str(k) for k in folds)
    train_cmd = (
        "backchannel train REPORT/work/dataset --model MODEL --learner LEARNER --fold K "
        f"--samples {experiment['config']['samples']} --lr {experiment['config']['lr']} "
        f"--target-update C (C = {experiment['config']['target_sync_samples']} samples / samples per update) "
        f"--eval-every {experiment['config']['eval_every']} "
        "--out REPORT/work/runs/foldK/NAME"
    )
    eval_cmd = (
        "backchannel evaluate REPORT/work/runs/foldK/* --dataset REPORT/work/dataset --fold K "
        "--out REPORT/work/eval/foldK [--truth]"
    )
    redraw = "backchannel report REPORT"

    # the headline table beside the paper
    header = ["", f"best {_head(results[0])} value (mean over folds)", "at laughs", "fold spread (sd)", "paper"]
    rows = []
    for name in paper_names + conservative:
        v, f, sd = _best_rate(results, name)
        rows.append([name, f"{v:.2f}", f"{100 * f:.1f} %", f"{sd:.2f}", f"{PAPER[name]:.1f}" if name in PAPER else ""])
    batch = [r["behavior"]["value"]["value"] for r in results]
    rows.append(
        ["batch data", f"{np.mean(batch):.2f}", f"{100 * np.mean([r['data_laugh_fraction'] for r in results]):.1f} %"]
        + [f"{np.std(batch, ddof=1) if len(batch) > 1 else 0:.2f}", f"{PAPER['batch data']:.2f}"]
    )
    sections.append(
        (
            "Off-policy values beside the paper's",
            "Each model's best laugh-rate policy by step-wise WIS (paper eq. 6, H = 200, 0.95 on the chosen action), "
            "the mean over folds; the batch data's own value is the same estimate with pi = pi_b.",
            [
                ("table", json.dumps([header, rows])),
                ("figure", "figures/ope.png"),
                ("command", f"{train_cmd}\n{eval_cmd}\n{redraw}"),
            ],
        )
    )
    sections.append(
        (
            "Training curves (paper Fig. 2 and 3)",
            "Bellman residual (eq. 5) and mean Q(s, a) on the test split, against training samples.",
            [
                ("figure", "figures/bellman_residual.png"),
                ("figure", "figures/mean_q.png"),
                ("command", f"{train_cmd}\n{redraw}"),
            ],
        )
    )
    if conservative:
        sections.append(
            (
                "Beyond the paper: conservative offline learners",
                "Discrete CQL and BCQ on the MLP and the FC-LSTM, evaluated the same way.",
                [("figure", "figures/ope_conservative.png"), ("command", f"{train_cmd}\n{eval_cmd}\n{redraw}")],
            )
        )

    # ground truth
    truth_results = [r for r in results if "truth_table" in r]
    if truth_results:
        header_t = ["estimator", "fold", "policies", "bias", "bias / mean truth", "RMSE", "Spearman"]
        header_t += ["supported", "Spearman, supported", "pairs the truth resolves", "ordered right"]
        header_t += ["bootstrap SE / spread", "RMSE / spread", "test data needed"]
        rows_t = []
        for r in truth_results:
            for estimator, t in truth_table(r).items():  # recomputed: older results lack the newer columns
                rows_t.append(
                    [estimator, str(r["fold"]), str(t["policies"])]
                    + [f"{t['bias']:+.3g}", f"{t.get('relative_bias', float('nan')):+.1%}", f"{t['rmse']:.3g}"]
                    + [
                        f"{t['spearman']:.2f}",
                        str(t.get("supported", "")),
                        f"{t.get('spearman_supported', float('nan')):.2f}",
                        str(t.get("resolved_pairs", "")),
                        f"{t.get('resolved_concordance', float('nan')):.0%}",
                        f"{t.get('se_over_spread', float('nan')):.2f}",
                        f"{t.get('rmse_over_spread', float('nan')):.2f}",
                        f"{t.get('data_needed', float('nan')):.0f}×",
                    ]
                )
        header_q = ["fold", "windows", "rollouts", "policies", "spread of true values", "median SE", "SE / spread"]
        header_q += ["split-half Spearman", "Spearman ceiling"]
        rows_q = [
            [str(r["fold"])]
            + [
                str(q["windows"]),
                str(q["rollouts"]),
                str(q["policies"]),
                f"{q['spread']:.3g}",
                f"{q['median_sem']:.3g}",
            ]
            + [f"{q['sem_over_spread']:.2f}", f"{q['split_half_spearman']:.2f}"]
            + [f"{spearman_ceiling(q['split_half_spearman']):.2f}"]
            for r in truth_results
            if (q := r.get("truth_quality"))
        ]
        header_p = ["run", "policy", "laughs", "headline [95 % CI]", "true, same windows", "inside the CI?"]
        header_p += ["true, deployed", "deployed, acting on its choice"]
        rows_p = []
        misleading = []

        def pm(record: dict[str, Any], key: str) -> str:
            return f"{record[key]['value']:.2f} ± {record[key]['sem']:.2f}" if key in record else ""

        for r in truth_results:
            b = r["behavior"]
            rows_p.append(
                ["batch data", "recorded", f"{100 * r['data_laugh_fraction']:.1f} %", f"{b['value']['value']:.2f}"]
                + [pm(b, "truth"), "", pm(b, "deployed"), ""]
            )
            for name, entry in r["runs"].items():
                for pname, record in entry["policies"].items():
                    if "truth" not in record:
                        continue
                    e = record["estimates"][_head(r)]
                    t = record["truth"]
                    inside = e["ci_low"] is not None and e["ci_low"] <= t["value"] <= e["ci_high"]
                    flag = "" if e.get("supported", True) else " (unsupported)"
                    rows_p.append(
                        [name, pname + flag, f"{100 * record['fraction']:.1f} %"]
                        + [f"{e['value']:.2f} [{e['ci_low'] or float('nan'):.2f}, {e['ci_high'] or float('nan'):.2f}]"]
                        + [pm(record, "truth"), "yes" if inside else "NO", pm(record, "deployed")]
                        + [pm(record, "deployed_acting")]
                    )
                    if not inside:
                        misleading.append(f"{name}/{pname} ({e['value']:.2f} estimated, {t['value']:.2f} true)")
        _plot_truth(truth_results, figures / "truth.png")
        verdict = (
            f"Where OPE misleads: the headline estimator's interval misses the true value for {len(misleading)} "
            f"of the policies with a truth ({', '.join(misleading[:8]) + (' ...' if len(misleading) > 8 else '')}). "
            "A rank correlation near or below 0 means the estimates would pick the wrong policy. The truth "
            "quality table says how far the truth itself can rank: its Spearman ceiling (from the split-half "
            "Spearman by Spearman-Brown) is what a perfect estimator would expect. Pairs the truth resolves "
            "(true values more than two standard errors of their difference apart) and the share ordered "
            "right score only the order the truth can referee. The estimator's bootstrap SE over the spread "
            "of true values is what its interval claims, its RMSE over the spread what it achieves, and the "
            "test data needed the factor at which that RMSE would fall to a quarter of the spread."
        )
        sections.append(
            (
                "Ground truth: the estimates against the simulated world",
                "The same policies, and the reference policies (never, random bouts at the data's rate, the "
                "oracle that sees the user's opportunities), replayed on a sample of the same windows (branch "
                "rollouts of the simulator, the network hearing the user's audio): a policy's truth over every "
                "window is the batch data's value plus its mean paired gain over the replayed behaviour (same "
                "windows, same random numbers). Estimates flagged unsupported (ESS below 30 or 5 % of the "
                "windows, or ten windows carrying half the weight) are listed but not ranked. Beside it, the "
                "greedy policies deployed over whole new dialogs of the test session's persons (as evaluated "
                "and acting on their choice alone): another question, not compared with the window estimates. "
                + verdict,
                [
                    ("figure", "figures/truth.png"),
                    ("table", json.dumps([header_q, rows_q])),
                    ("table", json.dumps([header_t, rows_t])),
                    ("table", json.dumps([header_p, rows_p])),
                    ("command", f"{eval_cmd.replace(' [--truth]', ' --truth')}\n{redraw}"),
                ],
            )
        )
    if (figures / "calibration.png").exists():
        cal = results[0]["behavior"]["calibration"]
        brier = cal.get("brier", cal.get("brier_score", float("nan")))
        sections.append(
            (
                "The behaviour policy",
                "pi_b(laugh | s) by nearest neighbours over the training states, on held-out steps of fold "
                f"{folds[0]}: "
                f"Brier score {float(brier):.4f}.",
                [("figure", "figures/calibration.png"), ("command", f"{eval_cmd}\n{redraw}")],
            )
        )
    kinds_dir = root / "beyond-laughs"
    if (kinds_dir / "beyond_laughs.json").is_file():
        sections.append(_beyond_laughs_section(kinds_dir, figures))
    timings = json.loads((work / "timings.json").read_text()) if (work / "timings.json").exists() else {}
    intro = (
        f"Reproduced with `{command}` (folds {fold_list}; "
        f"{experiment['config']['samples']:,} training samples per run). "
        "Redraw with `backchannel report REPORT`."
    )
    stages = timings.get("stages", {})
    if stages:
        n = timings.get("invocations", 0)
        cpu = timings.get("cpu", {})

        def cores(stage: str, wall: float) -> str:
            return f" ({cpu[stage] / wall:.1f} cores busy)" if stage in cpu and wall > 0 else ""

        def took(seconds: float) -> str:
            return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"

        first = ("corpus", "dataset", "training")  # the pipeline's order, then the evaluations
        ordered = [k for k in first if k in stages] + sorted(k for k in stages if k not in first)
        intro += (
            f" Wall time per stage, summed over {n} invocation{'s' if n != 1 else ''}: "
            + ", ".join(f"{k} {took(stages[k])}{cores(k, stages[k])}" for k in ordered)
            + f"; in all {sum(stages.values()) / 60:.1f} min."
        )
    _write(root, intro, sections)
    return root / "index.html"


def _write(root: Path, intro: str, sections: list[tuple[str, str, list[tuple[str, str]]]]) -> None:
    md = ["# Batch recurrent Q-learning for backchannel generation: reproduction", "", intro, ""]
    body = [f"<h1>Batch recurrent Q-learning for backchannel generation: reproduction</h1><p>{html.escape(intro)}</p>"]
    for title, text, items in sections:
        md += [f"## {title}", "", text, ""]
        body.append(f"<h2>{html.escape(title)}</h2><p>{html.escape(text)}</p>")
        for kind, payload in items:
            if kind == "figure":
                md += [f"![{title}]({payload})", ""]
                body.append(f'<p><img src="{payload}" alt="{html.escape(title)}" style="max-width:100%"></p>')
            elif kind == "table":
                header, rows = json.loads(payload)
                md += [_table_md(header, rows), ""]
                body.append(_table_html(header, rows))
            else:
                md += ["Recompute:", "", "```", payload, "```", ""]
                body.append(f"<p>Recompute:</p><pre>{html.escape(payload)}</pre>")
    atomic_write_text(root / "report.md", "\n".join(md))
    style = (
        "body{font-family:sans-serif;max-width:60em;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:.3em .6em;text-align:right}"
        "pre{background:#f4f4f4;padding:.6em;overflow-x:auto}"
    )
    page = "<!doctype html><html><head><meta charset='utf-8'><title>backchannel reproduction</title>"
    page += f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n"
    atomic_write_text(root / "index.html", page)


def _beyond_laughs_section(folder: Path, figures: Path) -> tuple[str, str, list[tuple[str, str]]]:
    """The section "Beyond laughs" from what ``backchannel beyond-laughs`` (or ``reproduce --kinds``) wrote."""
    import shutil

    summary = json.loads((folder / "beyond_laughs.json").read_text())
    if (folder / "beyond_laughs.png").is_file():
        shutil.copyfile(folder / "beyond_laughs.png", figures / "beyond_laughs.png")
    header = [
        "fold",
        "headline Spearman: all / supported (ceiling)",
        "bias",
        "K-kind policy ranked first",
        "its realised shares",
        "its truth",
        "best laugh-only learned (truth)",
        "behaviour (truth)",
        "beats both",
    ]
    rows = []
    for f in summary["folds"]:
        shares = f.get("ope_pick_shares", {})
        rows.append(
            [
                str(f["fold"]),
                f"{f['spearman']:+.2f} / {f.get('spearman_supported', float('nan')):+.2f} ({f['ceiling']:.2f})",
                f"{f['bias_percent']:+.1f} %",
                " ".join(f["ope_pick"]),
                ", ".join(f"{k} {v:.1%}" for k, v in shares.items() if k != "none"),
                f"{f['ope_pick_truth']:.2f}",
                f"{f['best_laugh_only_truth']:.2f} ({f['best_laugh_only']})",
                f"{f['behaviour_truth']:.2f}",
                "yes" if f["beats_laughs_and_behaviour"] else "no",
            ]
        )
    text = (
        'Policies that choose among laugh, nod, head shake, smile and "mm-hmm" in the simulated world of five '
        "kinds (its own corpus; docs/kinds.md): every K-kind policy estimated off-policy and replayed on the "
        "same windows, beside the laugh-only learned policies and the oracles; every policy's per-kind rates, "
        "estimates and truth are in beyond-laughs/beyond_laughs.md."
    )
    items: list[tuple[str, str]] = []
    if (figures / "beyond_laughs.png").is_file():
        items.append(("figure", "figures/beyond_laughs.png"))
    items += [
        ("table", json.dumps([header, rows])),
        ("command", "backchannel beyond-laughs --out REPORT/beyond-laughs"),
    ]
    return ("Beyond laughs", text, items)
