"""The figures and tables of docs/simulator.md, recomputed: ``python scripts/simulator_figures.py``.

Statistics of the recorded world (60 dialogs of the default config, dynamics only) against the
targets, histograms of turn lengths and gaps, a rendered dialog's timeline, and the true values of
the five reference policies (deployed over 60 dialogs, paired).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from backchannel.corpus import plot_dialog, read_corpus  # noqa: E402
from backchannel.sim import (  # noqa: E402
    Estimate,
    Never,
    Oracle,
    RandomBouts,
    RestrictedOracle,
    SimConfig,
    World,
    deployed_values_many,
    simulate_corpus,
    window_values,
)
from backchannel.sim._people import session_persons  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    parser.add_argument("--dialogs", type=int, default=60)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    c = SimConfig()
    n = args.dialogs

    world = World(c, [session_persons(c, 0, i % c.sessions) for i in range(n)], list(range(n)), log=True)
    laughing = np.zeros((n, 2))
    for _ in range(c.n_steps):
        laughing += world.step().laughing
    world.finish()
    log = world.log
    assert log is not None
    events = [(p, kind, a, b) for row in log.events for p, kind, a, b in row]
    seconds = n * c.n_steps * c.step_s
    turns = np.array([(b - a) * c.step_s for _, k, a, b in events if k == "utterance"])
    gaps = []
    for row in log.events:
        utts = sorted((a, b, p) for p, k, a, b in row if k == "utterance")
        gaps += [(a2 - b1) * c.step_s for (_, b1, p1), (a2, _, p2) in zip(utts, utts[1:], strict=False) if p1 != p2]
    ce = np.concatenate([np.array(r) for r in log.ce])
    values = np.concatenate([window_values(np.array(r), config=c) for r in log.ce])
    opps = [o for row in log.opportunities for o in row]
    rates = {
        k: sum(1 for _, kk, _, _ in events if kk == k) / seconds
        for k in ("laugh", "smile", "nod", "head_shake", "gaze")
    }
    print("| statistic | recorded world | target |")
    print("|---|---|---|")
    print(
        f"| steps with a laugh (per person) | {100 * laughing.sum() / (2 * n * c.n_steps):.2f} % | about 1.5 % (the paper) |"
    )
    print(f"| mean pace | {ce.sum() / seconds:.3f} CE/s | about 0.25 (the paper's 21.47 implies it) |")
    print(f"| mean discounted 200-step return | {values.mean():.2f} | 21.47 (the paper's batch data) |")
    print(
        f"| turn length, median / 95th percentile | {np.median(turns):.2f} / {np.percentile(turns, 95):.2f} s | log-normal |"
    )
    print(
        f"| gaps between speakers: overlaps / median | {100 * np.mean(np.array(gaps) < 0):.0f} % / {np.median(gaps):.2f} s | gaps and overlaps |"
    )
    print(
        f"| opportunities per dialog, taken by the recorded behaviour | {len(opps) / n:.1f}, {100 * np.mean([o[3] for o in opps]):.0f} % | |"
    )
    print("| events per second (both persons): " + ", ".join(f"{k} {v:.3f}" for k, v in rates.items()) + " | | |")

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
    axes[0].hist(turns, bins=60, range=(0, 12), color="#607d8b")
    axes[0].set(title="turn length (s)", ylabel="turns")
    axes[1].hist(gaps, bins=60, range=(-2, 4), color="#8d6e63")
    axes[1].axvline(0, color="k", lw=0.8)
    axes[1].set(title="gap to the partner's turn (s; < 0 overlap)")
    pace = np.convolve(ce, np.ones(600), "valid")[::600] / 15
    axes[2].hist(pace, bins=40, color="#43a047")
    axes[2].set(title="pace over 15 s windows (CE/s)")
    fig.tight_layout()
    fig.savefig(args.out / "sim_statistics.png", dpi=100)
    plt.close(fig)

    policies = {
        "(1) never laugh": Never(),
        "(2) recorded behaviour": None,
        "(3) random bouts, 1.5 % of steps": RandomBouts(c),
        "(4) oracle (sees opportunities)": Oracle(c),
        "(5) oracle limited to the last 1 s of cue": RestrictedOracle(c),
    }
    v = {name: deployed_values_many([p], config=c, dialogs=n, seed=1)[0] for name, p in policies.items()}
    base = v["(2) recorded behaviour"]
    print("\n| policy | true value (deployed, 95 % CI) | minus recorded (paired, 95 % CI) |")
    print("|---|---|---|")
    for name, x in v.items():
        print(f"| {name} | {Estimate.of(x)} | {Estimate.of(x - base) if x is not base else '–'} |")

    tmp = Path(tempfile.mkdtemp())
    simulate_corpus(tmp / "c", config=SimConfig(dialogs=1, sessions=1, minutes=2.0), seed=4, workers=1)
    dialog = read_corpus(tmp / "c").dialogs[0]
    plot_dialog(dialog, args.out / "sim_timeline.png", start=30, end=70)
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
