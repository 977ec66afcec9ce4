"""A timeline of one dialog: both speakers' energy and their event tracks, to look at."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from backchannel._io import atomic_savefig
from backchannel.corpus._model import Dialog
from backchannel.errors import ParameterError

__all__ = ["plot_dialog"]

TRACKS = [
    ("utterance", "#9e9e9e"),
    ("backchannel", "#ff9800"),
    ("laugh", "#e53935"),
    ("smile", "#ec407a"),
    ("nod", "#1e88e5"),
    ("head_shake", "#5e35b1"),
    ("gaze", "#43a047"),
]


def plot_dialog(dialog: Dialog, out: str | os.PathLike[str], *, start: float = 0.0, end: float | None = None) -> Path:
    """Draw ``dialog`` between ``start`` and ``end`` seconds to a PNG (or any format matplotlib writes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    end = dialog.duration if end is None else min(end, dialog.duration)
    if not 0 <= start < end:
        raise ParameterError(f"--start {start} / --end {end} must satisfy 0 <= start < end <= {dialog.duration:.1f}")
    fig, axes = plt.subplots(4, 1, figsize=(14, 7), sharex=True, gridspec_kw={"height_ratios": [2, 2.2, 2, 2.2]})
    for i, speaker in enumerate(dialog.speakers):
        energy_ax, track_ax = axes[2 * i], axes[2 * i + 1]
        y = speaker.audio.read(start=start, stop=end, sample_rate=16000)
        hop = 400
        n = len(y) // hop
        frames = y[: n * hop].reshape(n, hop).astype(np.float64)
        db = 10 * np.log10(np.mean(frames**2, axis=1) + 1e-10)
        energy_ax.plot(start + (np.arange(n) + 0.5) * hop / 16000, db, lw=0.6, color="black")
        energy_ax.set_ylabel("dB")
        energy_ax.set_title(
            f"{speaker.id} (channel {speaker.audio.channel} of {speaker.audio.path.name})", loc="left", fontsize=9
        )
        for row, (kind, color) in enumerate(TRACKS):
            for e in speaker.of(kind):  # type: ignore[arg-type]
                if e.end < start or e.start > end:
                    continue
                width = max(e.end - e.start, 0.05)
                track_ax.broken_barh([(e.start, width)], (row - 0.4, 0.8), color=color)
        track_ax.set_yticks(range(len(TRACKS)), [k for k, _ in TRACKS], fontsize=8)
        track_ax.set_ylim(-0.6, len(TRACKS) - 0.4)
        track_ax.grid(axis="x", alpha=0.3)
    axes[-1].set_xlim(start, end)
    axes[-1].set_xlabel("seconds")
    fig.suptitle(f"{dialog.id} (session {dialog.session})", fontsize=11)
    fig.tight_layout()
    target = atomic_savefig(fig, out, dpi=110)
    plt.close(fig)
    return target
