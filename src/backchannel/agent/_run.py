"""``agent run``: a recording processed as if live, the decisions written as CSV (and, optionally, heard).

The recording's chosen channel (the *user*) is pushed to an :class:`Agent` in 10 ms chunks, as a
microphone would deliver it (``realtime``: paced at 1x by the wall clock). Every decision becomes one
CSV row: step, the step's end in stream time, the action (laughing), whether a laugh starts there,
the policy's choice and the two Q-values. ``mix`` writes a stereo WAV: the user on the left, the
agent's laughs (a synthetic voiced "ha" pulse train at each laugh's steps) on the right, so a person
can *listen* to the policy.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from backchannel._io import atomic_path, atomic_text
from backchannel.agent._agent import Agent, Decision
from backchannel.features import read_audio

__all__ = ["run_recording", "laugh_sound"]

CHUNK_S = 0.010


def laugh_sound(n: int, rate: int, *, f0: float = 220.0, seed: int = 0) -> np.ndarray:
    """A simple synthetic laugh of ``n`` samples: voiced "ha" bursts at about 5 per second, breathy.

    A glottal pulse train at ``f0`` through two vowel-like resonances, gated by a 5 Hz envelope, plus
    some aspiration noise: enough to hear where and how long the agent laughs.
    """
    from scipy.signal import lfilter

    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    pulses = (np.sin(2 * np.pi * f0 * t) > 0.95).astype(np.float32)
    voiced = pulses.copy()
    for freq, bw in ((800.0, 90.0), (1200.0, 110.0)):  # an open "a"
        r = math.exp(-math.pi * bw / rate)
        a = [1.0, -2 * r * math.cos(2 * math.pi * freq / rate), r * r]
        voiced = lfilter([1 - r], a, voiced).astype(np.float32)
    envelope = np.clip(np.sin(2 * np.pi * 5.0 * t), 0, None) ** 2
    noise = 0.3 * rng.standard_normal(n).astype(np.float32)
    out = (voiced / (np.abs(voiced).max() + 1e-9) + noise * 0.2) * envelope
    return np.asarray(0.3 * out, np.float32)


def run_recording(
    agent: Agent,
    audio_path: str | os.PathLike[str],
    out_csv: str | os.PathLike[str],
    *,
    channel: int | None = None,
    realtime: bool = False,
    mix: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Stream one channel of ``audio_path`` through ``agent``; write the decisions to ``out_csv``.

    ``progress`` shows a bar over the recording's seconds (stderr).
    """
    from tqdm import tqdm

    rate = agent.model.features.sample_rate
    audio = read_audio(audio_path, channel=channel, sample_rate=rate)
    x = audio.samples
    agent.reset()
    chunk = int(round(CHUNK_S * rate))
    decisions: list[Decision] = []
    compute = []
    start = time.perf_counter()
    bar = tqdm(total=round(len(x) / rate, 1), unit="s", desc="agent", disable=not progress, leave=False)
    for at in range(0, len(x), chunk):
        if realtime:  # the chunk is "captured" once its last sample's time has passed
            wait = (at + chunk) / rate - (time.perf_counter() - start)
            if wait > 0:
                time.sleep(wait)
        t0 = time.perf_counter()
        decisions += agent.push(x[at : at + chunk])
        compute.append(time.perf_counter() - t0)
        bar.update(CHUNK_S)
    bar.close()
    _write_csv(Path(out_csv), decisions)
    if mix is not None:
        _write_mix(Path(mix), x, decisions, rate, agent.step_s)
    onsets = sum(d.onset for d in decisions)
    return {
        "steps": len(decisions),
        "seconds": len(x) / rate,
        "laughing_fraction": float(np.mean([d.laughing for d in decisions])) if decisions else 0.0,
        "onsets": int(onsets),
        "compute_per_chunk_ms_p99": float(np.percentile(compute, 99) * 1e3) if compute else 0.0,
    }


def _write_csv(path: Path, decisions: list[Decision]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_text(path) as f:
        w = csv.writer(f)
        w.writerow(["step", "time_s", "laughing", "onset", "chosen", "q_silent", "q_laugh"])
        for d in decisions:
            q = ("", "") if math.isnan(d.q_silent) else (f"{d.q_silent:.6g}", f"{d.q_laugh:.6g}")
            w.writerow([d.step, f"{d.time_s:.3f}", int(d.laughing), int(d.onset), int(d.chosen), *q])


def _write_mix(path: Path, user: np.ndarray, decisions: list[Decision], rate: int, step_s: float) -> None:
    hop = int(round(step_s * rate))
    agent = np.zeros_like(user)
    laughing = np.array([d.laughing for d in decisions], bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], laughing.astype(np.int8), [0]])))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        lo, hi = a * hop, min(len(user), b * hop)
        if hi > lo:
            agent[lo:hi] = laugh_sound(hi - lo, rate, seed=k)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:  # the temporary's suffix is .tmp: the format is named
        sf.write(tmp, np.stack([user, agent], axis=1), rate, subtype="PCM_16", format="WAV")
