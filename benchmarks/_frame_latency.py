"""The framework adapters' benchmarks' figures (pipecat_processor.py, livekit_adapter.py): each audio frame's time
on the audio path, without and with the adapter, in alternating rounds of one run."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


def arguments(doc: str | None) -> argparse.Namespace:
    """The benchmark's options: seconds of speech per round, rounds of each, a JSON file for the figures."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0, help="speech per round")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of each (alternating)")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    return parser.parse_args()


def round_figures(latency_s: list[float], adapter: Any | None, audio_ended: float) -> dict[str, float]:
    """One round's frames and their p50, p99 and max time on the audio path (ms); with an adapter, the steps its
    agent decided and how long after the audio's end (``time.perf_counter``) the round ended."""
    latency = np.array(latency_s) * 1e3
    out = {"frames": len(latency), "p50_ms": float(np.median(latency)), "p99_ms": float(np.percentile(latency, 99))}
    out["max_ms"] = float(latency.max())
    if adapter is not None:
        out["steps"] = adapter.agent.steps
        out["last_decision_lag_ms"] = (time.perf_counter() - audio_ended) * 1e3
    return out


def report(
    rounds: dict[str, list[dict[str, float]]], labels: dict[str, str], seconds: float, json_path: Path | None
) -> None:
    """The table of the rounds ``without`` and ``with`` (the worst round of each), what the adapter added at the p99,
    and whether its decisions kept up (its rounds' ``steps`` and ``last_decision_lag_ms``); also as JSON if asked."""
    figures: dict[str, Any] = {}
    print(f"{'audio path':<34} {'frames':>7} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for name, runs in rounds.items():
        frames = sum(r["frames"] for r in runs)
        p50, p99, top = (max(r[k] for r in runs) for k in ("p50_ms", "p99_ms", "max_ms"))
        figures[name] = {"frames": frames, "p50_ms": p50, "p99_ms": p99, "max_ms": top}
        print(f"{labels[name]:<34} {frames:>7} {p50:>8.3f} {p99:>8.3f} {top:>8.3f}")
    added = figures["with"]["p99_ms"] - figures["without"]["p99_ms"]
    steps = [r["steps"] for r in rounds["with"]]
    lag = max(r["last_decision_lag_ms"] for r in rounds["with"])
    print(f"added at the p99 (the worst round of each): {added:.3f} ms per frame (goal: < 1 ms)")
    print(f"steps decided per round: {steps} of {int(seconds / 0.025)}")
    print(f"the audio ended and every step was decided at most {lag:.0f} ms after the last audio frame")
    figures["added_p99_ms"] = added
    if json_path:
        json_path.write_text(json.dumps(figures, indent=2))
