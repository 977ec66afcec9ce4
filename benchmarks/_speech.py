"""Benchmark speech: minutes of espeak-ng sentences in eight voices, made once and cached."""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

from backchannel import read_audio

CACHE = Path(__file__).parent / ".cache"
WORDS = (
    "the a we you they think know really yes no maybe tomorrow yesterday house dog laugh funny story time "
    "people morning always never because little coffee train window summer winter music friend"
).split()
VOICES = ["en", "en-us", "en-gb", "de", "fr", "es", "it", "nl"]
VARIANTS = ["m1", "f2", "m3", "f4", "m5", "f1"]


def speech(minutes: float = 10.0, seed: int = 0) -> np.ndarray:
    """``minutes`` of 16 kHz mono speech with 0.1-0.6 s pauses (espeak-ng; cached as 16-bit WAV)."""
    CACHE.mkdir(exist_ok=True)
    path = CACHE / f"speech_{minutes:g}min_seed{seed}.wav"
    if not path.exists():
        exe = shutil.which("espeak-ng")
        if exe is None:
            raise SystemExit("espeak-ng is needed for the benchmark speech: apt-get install espeak-ng")
        rng = np.random.default_rng(seed)
        parts: list[np.ndarray] = []
        total = 0
        with tempfile.TemporaryDirectory() as tmp:
            i = 0
            while total < minutes * 60 * 16000:
                wav = Path(tmp) / f"{i}.wav"
                voice = f"{VOICES[i % len(VOICES)]}+{VARIANTS[i % len(VARIANTS)]}"
                text = " ".join(rng.choice(WORDS, int(rng.integers(8, 26))))
                args = ["-v", voice, "-s", str(rng.integers(120, 200)), "-p", str(rng.integers(20, 80))]
                subprocess.run([exe, *args, "-w", str(wav), text], check=True)
                y = read_audio(wav).samples
                pause = np.zeros(int(rng.uniform(0.1, 0.6) * 16000), np.float32)
                parts += [y, pause]
                total += len(y) + len(pause)
                i += 1
        sf.write(path, np.concatenate(parts)[: int(minutes * 60 * 16000)], 16000, subtype="PCM_16")
    return read_audio(path).samples
