"""Test signals: real synthetic speech (espeak-ng), noise, silence and a laugh-like signal.

Speech is spoken by espeak-ng in the test run itself (several voices and pitches), so the pitch and
MFCC checks see real formant speech, not sines.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import soundfile as sf

SR = 16000

SENTENCES = [
    ("en-us+m3", 150, 40, "Did you hear what happened at the office yesterday? It was unbelievable."),
    ("en+f2", 170, 70, "Oh really, tell me everything, I want to know all about it."),
    ("en-gb+m1", 130, 25, "Well, the printer caught fire and everybody just stood there watching."),
    ("en-us+f4", 190, 80, "No way! That is the funniest thing I have heard all week, honestly."),
]


def espeak(text: str, path: Path, *, voice: str = "en-us", speed: int = 160, pitch: int = 50) -> Path:
    """Speak ``text`` to a WAV file (22.05 kHz, 16-bit) with espeak-ng."""
    exe = shutil.which("espeak-ng")
    if exe is None:
        raise RuntimeError("espeak-ng is not installed; `make test` installs it (apt-get install espeak-ng)")
    subprocess.run([exe, "-v", voice, "-s", str(speed), "-p", str(pitch), "-w", str(path), text], check=True)
    return path


def speech_file(folder: Path) -> Path:
    """Several voices in one 22.05 kHz WAV, with short pauses between sentences."""
    parts = []
    rate = 22050
    for i, (voice, speed, pitch, text) in enumerate(SENTENCES):
        wav = espeak(text, folder / f"sentence{i}.wav", voice=voice, speed=speed, pitch=pitch)
        y, rate = sf.read(wav, dtype="float32")
        parts += [y, np.zeros(int(0.3 * rate), np.float32)]
    out = folder / "speech.wav"
    sf.write(out, np.concatenate(parts), rate, subtype="PCM_16")
    return out


def laugh(seconds: float = 3.0, *, seed: int = 0) -> np.ndarray:
    """A laugh-like signal: bursts ("ha") of breathy glottal pulses at 250-450 Hz, 4-5 bursts a second."""
    rng = np.random.default_rng(seed)
    n = int(seconds * SR)
    t = np.arange(n) / SR
    y = np.zeros(n)
    start = 0.2
    while start < seconds - 0.3:
        dur = rng.uniform(0.08, 0.14)
        f0 = rng.uniform(250, 450)
        seg = (t >= start) & (t < start + dur)
        tt = t[seg] - start
        phase = 2 * np.pi * f0 * (tt + 0.3 * tt**2)
        pulses = sum(np.sin(h * phase) / h for h in range(1, 12))
        env = np.sin(np.pi * tt / dur) ** 2
        y[seg] += env * (0.5 * pulses + 0.15 * rng.standard_normal(seg.sum()))
        start += dur + rng.uniform(0.08, 0.15)
    y += 0.002 * rng.standard_normal(n)
    return (0.6 * y / np.abs(y).max()).astype(np.float32)


def noise(seconds: float = 3.0, *, seed: int = 1, level: float = 0.1) -> np.ndarray:
    """White Gaussian noise."""
    return (level * np.random.default_rng(seed).standard_normal(int(seconds * SR))).astype(np.float32)
