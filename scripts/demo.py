"""The demo: speak a short dialog turn with espeak-ng, extract its states, and summarise them.

Until the simulated corpus lands this is the main job on built-in data: audio -> 19 frame features
-> 209-dim states, batch and streaming, with the figures a user checks first.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from backchannel import StreamingExtractor, extract_file, frame_feature_names, read_audio
from backchannel.features import extract_frames, write_table

LINES = [
    ("en-us+m3", 150, 40, "So I told him the cat had eaten the homework, and he actually believed me."),
    ("en+f2", 175, 75, "No! He did not. Oh my goodness, that is hilarious."),
    ("en-us+m3", 150, 40, "I know, right? I could hardly keep a straight face."),
]


def speak(folder: Path) -> Path:
    exe = shutil.which("espeak-ng")
    if exe is None:
        sys.exit("error: espeak-ng is not installed (make demo installs it with apt-get)")
    import soundfile as sf

    parts = []
    for i, (voice, speed, pitch, text) in enumerate(LINES):
        wav = folder / f"line{i}.wav"
        subprocess.run([exe, "-v", voice, "-s", str(speed), "-p", str(pitch), "-w", str(wav), text], check=True)
        y = read_audio(wav).samples
        parts += [y, np.zeros(8000, np.float32)]
        wav.unlink()
    out = folder / "speech.wav"
    sf.write(out, np.concatenate(parts), 16000, subtype="PCM_16")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo-output"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    wav = speak(args.out)
    start = time.perf_counter()
    table = extract_file(wav)
    seconds = time.perf_counter() - start
    write_table(table, args.out / "states.npy")
    audio = read_audio(wav).samples
    frames = extract_frames(audio)
    write_table(extract_file(wav, frames=True), args.out / "frames.csv")

    ex = StreamingExtractor()
    streamed = np.concatenate([ex.push(audio[i : i + 400]) for i in range(0, len(audio), 400)])

    duration = len(audio) / 16000
    voiced = frames[:, 14] > 0
    print(f"demo: {duration:.1f} s of espeak-ng speech -> {wav}")
    print(f"  states: {table.values.shape[0]} x {table.values.shape[1]} (first at {table.times[0]:.3f} s, every 25 ms)")
    print(f"  batch extraction: {seconds * 1000:.0f} ms including start-up")
    print(f"  streaming (25 ms chunks) equals batch: {np.array_equal(streamed, table.values)}")
    print(
        f"  voiced frames: {100 * voiced.mean():.0f} %, F0 {np.percentile(frames[voiced, 14], 5):.0f}-"
        f"{np.percentile(frames[voiced, 14], 95):.0f} Hz (5-95 %)"
    )
    print("  frame features (mean / std over the recording):")
    names = frame_feature_names()
    for i in (0, 1, 2, 13, 14, 15):
        print(f"    {names[i]:<12} {frames[:, i].mean():9.2f} {frames[:, i].std():9.2f}")
    print(f"  wrote {args.out / 'states.npy'} (+ .json) and {args.out / 'frames.csv'} (+ .json)")


if __name__ == "__main__":
    main()
