"""``agent run``: a recording processed as if live, the decisions written as CSV (and, optionally, heard).

The recording's chosen channel (the *user*) is pushed to an :class:`Agent` in 10 ms chunks, as a
microphone would deliver it (``realtime``: paced at 1x by the wall clock). Every decision becomes one
CSV row: step, the step's end in stream time, the action (laughing), whether a laugh starts there,
the policy's choice and the two Q-values, then the action's name and the kind starting there (and, for
a model of several kinds, the Q-value of each other kind). ``mix`` writes a stereo WAV: the user on the
left, the agent's laughs (a synthetic voiced "ha" pulse train at each laugh's steps) and "mm-hmm"s (a
nasal hum over each ``verbal`` bout) on the right, so a person can *listen* to the policy; nods, head
shakes and smiles are silent.
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from backchannel._io import atomic_path, atomic_text
from backchannel.agent._agent import Agent, Decision
from backchannel.errors import DataError
from backchannel.features import read_audio

__all__ = ["MMHMM_S", "SOUNDED", "Replay", "laugh_sound", "mmhmm_sound", "onset_sound", "run_recording"]

CHUNK_S = 0.010
MMHMM_S = 0.4
"""the length of the demo page's "mm-hmm" (a verbal bout's median length)"""
LAUGH_S = 0.9
"""the length of the demo page's laugh"""
SOUNDED = ("laugh", "verbal")
"""the kinds with a sound of their own (nods, head shakes and smiles are silent)"""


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


def mmhmm_sound(n: int, rate: int, *, f0: tuple[float, float] = (115.0, 175.0)) -> np.ndarray:
    """A quiet synthetic "mm-hmm" of ``n`` samples: a nasal hum in two syllables, its pitch rising.

    Voiced harmonics of a fundamental gliding from ``f0[0]`` to ``f0[1]`` Hz (the second syllable's
    rise is the listener's "go on"), their level falling 12 dB an octave, through a nasal murmur
    resonance near 250 Hz, lips closed (no formants above it), under a two-bump envelope.
    """
    from scipy.signal import lfilter

    t = np.arange(n) / rate
    span = max(n / rate, 1e-9)
    pitch = f0[0] + (f0[1] - f0[0]) * (t / span) ** 2  # flat at first, rising in the "hmm"
    phase = 2 * np.pi * np.cumsum(pitch) / rate
    source = sum(np.sin(h * phase) / h**2 for h in range(1, 9))
    r = math.exp(-math.pi * 100.0 / rate)  # the nasal murmur: a resonance at 250 Hz, 100 Hz wide
    hum = lfilter([1 - r], [1.0, -2 * r * math.cos(2 * math.pi * 250.0 / rate), r * r], source)
    x = t / span
    envelope = np.sin(np.pi * np.clip(x / 0.45, 0, 1)) ** 2 * (x < 0.45)  # "mm"
    envelope += np.sin(np.pi * np.clip((x - 0.5) / 0.5, 0, 1)) ** 2 * (x >= 0.5)  # "hmm"
    out = hum * envelope
    return np.asarray(0.15 * out / (np.abs(out).max() + 1e-9), np.float32)


def onset_sound(kind: str, rate: int) -> np.ndarray:
    """The sound played at an onset of ``kind`` (one of :data:`SOUNDED`) by the demo page and the Pipecat
    processor: a :data:`LAUGH_S` laugh faded in and out over 20 ms, or an :data:`MMHMM_S` "mm-hmm"."""
    if kind == "verbal":
        return mmhmm_sound(int(MMHMM_S * rate), rate)
    n = int(LAUGH_S * rate)
    fade = np.minimum(1.0, np.minimum(np.arange(n), n - 1 - np.arange(n)) / (0.02 * rate))
    return (laugh_sound(n, rate) * fade * 2.5).astype(np.float32)


@dataclass(frozen=True)
class Replay:
    """What ``agent run`` did with a recording."""

    out: Path
    """the decisions' CSV"""
    steps: int
    seconds: float
    acting: float
    """the share of steps the agent spent in a bout (of any kind)"""
    onsets: dict[str, int]
    """the bouts started, per kind"""
    compute_ms_p99: float
    """p99 of the compute per 10 ms chunk"""

    def text(self) -> str:
        onsets = ", ".join(f"{kind} {n}" for kind, n in self.onsets.items())
        return (
            f"{self.out}: {self.steps:,} decisions over {self.seconds:.1f} s, acting {100 * self.acting:.1f} % "
            f"of the steps; onsets: {onsets}; p99 compute per 10 ms chunk {self.compute_ms_p99:.2f} ms"
        )


def run_recording(
    agent: Agent,
    audio_path: str | os.PathLike[str],
    out_csv: str | os.PathLike[str],
    *,
    channel: int | None = None,
    realtime: bool = False,
    mix: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> Replay:
    """Stream one channel of ``audio_path`` through ``agent``; write the decisions to ``out_csv``.

    ``progress`` shows a bar over the recording's seconds (stderr).
    """
    from tqdm import tqdm

    rate = agent.model.features.sample_rate
    audio = read_audio(audio_path, channel=channel, sample_rate=rate)
    x = audio.samples
    hop = agent.model.features.hop_length
    if len(x) < hop:
        raise DataError(
            f"{audio_path}: audio is {len(x)} samples ({len(x) / rate:.3f} s) long; a decision needs one step "
            f"of {hop} ({hop / rate:.3f} s)"
        )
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
    _write_csv(Path(out_csv), decisions, agent.action_names)
    if mix is not None:
        _write_mix(Path(mix), x, decisions, rate, agent.step_s)
    return Replay(
        out=Path(out_csv),
        steps=len(decisions),
        seconds=len(x) / rate,
        acting=float(np.mean([d.action != "none" for d in decisions])) if decisions else 0.0,
        onsets={k: sum(d.kind_onset == k for d in decisions) for k in agent.action_names[1:]},
        compute_ms_p99=float(np.percentile(compute, 99) * 1e3) if compute else 0.0,
    )


def _q(value: float) -> str:
    return "" if math.isnan(value) else f"{value:.6g}"


def _write_csv(path: Path, decisions: list[Decision], names: tuple[str, ...]) -> None:
    """One row per step: the laugh's columns as always, then the action's name and the kind starting
    there (empty: none), and for several kinds each other kind's Q-value (``q_nod``, ...)."""
    others = [n for n in names[1:] if n != "laugh"]
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_text(path) as f:
        w = csv.writer(f)
        header = ["step", "time_s", "laughing", "onset", "chosen", "q_silent", "q_laugh", "action", "kind_onset"]
        w.writerow(header + [f"q_{n}" for n in others])
        for d in decisions:
            row = [d.step, f"{d.time_s:.3f}", int(d.laughing), int(d.onset), int(d.chosen), _q(d.q_silent)]
            row += [_q(d.q_laugh), d.action, d.kind_onset or ""]
            w.writerow(row + [_q(d.q.get(n, math.nan)) for n in others])


def _bouts(decisions: list[Decision], kind: str) -> list[tuple[int, int]]:
    """(first, past the last) step of each bout of ``kind``."""
    doing = np.array([d.action == kind for d in decisions], np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], doing, [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _write_mix(path: Path, user: np.ndarray, decisions: list[Decision], rate: int, step_s: float) -> None:
    """The user left; right the agent's laughs ("ha" pulses) and "mm-hmm"s over their bouts' steps."""
    hop = int(round(step_s * rate))
    agent = np.zeros_like(user)
    for k, (a, b) in enumerate(_bouts(decisions, "laugh")):
        lo, hi = a * hop, min(len(user), b * hop)
        if hi > lo:
            agent[lo:hi] = laugh_sound(hi - lo, rate, seed=k)
    for a, b in _bouts(decisions, "verbal"):
        lo, hi = a * hop, min(len(user), b * hop)
        if hi > lo:
            agent[lo:hi] = mmhmm_sound(hi - lo, rate)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:  # the temporary's suffix is .tmp: the format is named
        sf.write(tmp, np.stack([user, agent], axis=1), rate, subtype="PCM_16", format="WAV")
