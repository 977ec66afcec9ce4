"""Feature accuracy against the references, the figures behind docs/features.md.

MFCC against librosa; F0, voicing and confidence against Praat's To Pitch (ac) (parselmouth) with
matched settings; intensity against Praat's To Intensity; on espeak-ng speech (the benchmark's 10
minutes), a laugh-like signal, noise, and speech with noise.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent / "tests"))
from _speech import speech  # noqa: E402
from praat import aligned  # noqa: E402
from signals import laugh, noise  # noqa: E402


def row(name: str, y: np.ndarray) -> str:
    a = aligned(y)
    ours_f0, ours_conf = a.ours[:, 14], a.ours[:, 15]
    ov, pv = ours_f0 > 0, a.f0 > 0
    both = ov & pv
    gpe = np.mean(np.abs(ours_f0[both] - a.f0[both]) / a.f0[both] > 0.2) if both.any() else float("nan")
    cents = np.median(1200 * np.abs(np.log2(ours_f0[both] / a.f0[both]))) if both.any() else float("nan")
    like = np.corrcoef(ours_conf, a.best_strength)[0, 1] if a.best_strength.std() > 0 else float("nan")
    sel = np.corrcoef(ours_conf[both], a.strength[both])[0, 1] if both.sum() > 2 else float("nan")
    loud = a.intensity > 40
    icorr = np.corrcoef(a.ours[loud, 13], a.intensity[loud])[0, 1]
    idiff = np.median(np.abs(a.ours[loud, 13] - a.intensity[loud]))
    return (
        f"| {name} | {len(ov)} | {100 * np.mean(ov == pv):.1f} | {100 * pv.mean():.0f} / {100 * ov.mean():.0f} | "
        f"{100 * gpe:.1f} | {cents:.1f} | {like:.3f} | {sel:.3f} | {icorr:.3f} | {idiff:.2f} |"
    )


def main() -> None:
    y = speech(10.0)
    clips = [
        ("speech, 10 min", y),
        ("laugh-like", laugh(20.0)),
        ("white noise", noise(20.0)),
        ("speech + noise (-20 dBFS)", y[: 16000 * 120] + noise(120.0, level=0.01)),
    ]
    print(
        "| signal | frames | voicing agreement % | voiced % Praat / ours | gross errors % | median cents |"
        " conf r (best cand.) | conf r (both voiced) | intensity r | intensity median abs dB |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, clip in clips:
        print(row(name, clip))


if __name__ == "__main__":
    main()
