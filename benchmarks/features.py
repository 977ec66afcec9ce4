"""Speech features: our extractor against the pipeline a researcher would write, side by side.

On 10 minutes of speech, one thread: audio -> 209-dim states by (a) backchannel's batch extractor and
(b) the peer pipeline (librosa MFCC + parselmouth/Praat pitch and intensity + pandas rolling
functionals), each the median of 3 timed runs after a warm-up; their real-time factors and ratio.
Then the streaming extractor's latency per 25 ms step (median and p99 over a minute pushed step by
step). Prints a table; `--json` also writes the figures.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from backchannel import StreamingExtractor, extract_states  # noqa: E402

from _speech import speech  # noqa: E402


def peer_states(y: np.ndarray) -> np.ndarray:
    """librosa MFCC + Praat pitch/intensity + pandas rolling functionals: the same 209 numbers' recipe."""
    import librosa
    import pandas as pd
    import parselmouth

    mfcc = librosa.feature.mfcc(
        y=y, sr=16000, n_mfcc=13, n_fft=640, win_length=640, hop_length=400, window="hamming", n_mels=40
    ).T
    sound = parselmouth.Sound(y.astype(np.float64), sampling_frequency=16000)
    pitch = sound.to_pitch_ac(time_step=0.025, pitch_floor=60.0, pitch_ceiling=600.0)
    intensity = sound.to_intensity(minimum_pitch=100.0, time_step=0.025)
    t = np.arange(mfcc.shape[0]) * 0.025
    selected = pitch.selected_array
    prosody = np.stack(
        [
            np.interp(t, intensity.xs(), intensity.values[0]),
            np.interp(t, pitch.xs(), selected["frequency"]),
            np.interp(t, pitch.xs(), selected["strength"]),
        ],
        axis=1,
    )
    frames = np.concatenate([mfcc, prosody, np.diff(prosody, axis=0, prepend=prosody[:1])], axis=1)
    rolling = pd.DataFrame(frames).rolling(40)
    q1, q3, lo, hi = rolling.quantile(0.25), rolling.quantile(0.75), rolling.min(), rolling.max()
    stats = [rolling.mean(), rolling.std(ddof=0), rolling.skew(), rolling.kurt(), hi - lo, lo, hi, q1, q3]
    stats += [rolling.median(), q3 - q1]
    return np.stack([s.to_numpy() for s in stats], axis=2).reshape(len(frames), -1)[39:]


def timed(fn, y: np.ndarray, repeats: int = 3) -> float:
    fn(y[: 16000 * 30])  # warm-up (JIT, caches)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(y)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def streaming_latency(y: np.ndarray) -> tuple[float, float]:
    ex = StreamingExtractor()
    for i in range(0, 16000 * 5, 400):  # warm-up
        ex.push(y[i : i + 400])
    ex.reset()
    lat = []
    for i in range(0, len(y) - 399, 400):
        start = time.perf_counter()
        ex.push(y[i : i + 400])
        lat.append(time.perf_counter() - start)
    us = np.array(lat[40:]) * 1e6  # from the first state on
    return float(np.median(us)), float(np.percentile(us, 99))


def many_streams(y: np.ndarray, rows: int = 1000, steps: int = 200) -> tuple[float, float]:
    """Microseconds per row-step: ``rows`` streams through their own extractors, and through one batch."""
    from backchannel.features import BatchStreamingExtractor

    chunks = np.stack([np.roll(y, 977 * r)[: steps * 400] for r in range(rows)]).astype(np.float32)
    singles = [StreamingExtractor() for _ in range(rows)]
    start = time.perf_counter()
    for k in range(steps):
        for r, ex in enumerate(singles):
            ex.push(chunks[r, k * 400 : (k + 1) * 400])
    own = (time.perf_counter() - start) / (rows * steps) * 1e6
    batch = BatchStreamingExtractor(rows=rows)
    start = time.perf_counter()
    for k in range(steps):
        batch.push(chunks[:, k * 400 : (k + 1) * 400])
    together = (time.perf_counter() - start) / (rows * steps) * 1e6
    return own, together


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()

    y = speech(args.minutes)
    seconds = len(y) / 16000
    ours = timed(extract_states, y)
    peer = timed(peer_states, y)
    median_us, p99_us = streaming_latency(y[: 16000 * 60])
    own_us, batch_us = many_streams(y[: 16000 * 60])
    figures = {
        "audio_s": seconds,
        "ours_s": ours,
        "peer_s": peer,
        "ours_rtf": seconds / ours,
        "peer_rtf": seconds / peer,
        "speedup_vs_peer": peer / ours,
        "stream_median_us": median_us,
        "stream_p99_us": p99_us,
        "many_streams_own_us": own_us,
        "many_streams_batch_us": batch_us,
    }
    print(f"features on {seconds / 60:.0f} min of espeak-ng speech, 1 thread (median of 3 runs)")
    print(f"{'pipeline':<58} {'time s':>8} {'x real time':>12}")
    print(f"{'backchannel extract_states (audio -> 209-dim states)':<58} {ours:>8.3f} {seconds / ours:>12.0f}")
    print(f"{'peer: librosa MFCC + Praat pitch/intensity + pandas rolling':<58} {peer:>8.3f} {seconds / peer:>12.0f}")
    print(f"speed-up over the peer pipeline: {peer / ours:.1f}x   (goals: >= 1000x real time, >= 5x the peer)")
    print(f"StreamingExtractor per 25 ms step: median {median_us:.0f} us, p99 {p99_us:.0f} us   (goal: p99 <= 200 us)")
    print(
        f"1,000 streams in lock step (the truth's rollouts), per row-step: own extractors {own_us:.0f} us, "
        f"one BatchStreamingExtractor {batch_us:.0f} us ({own_us / batch_us:.1f}x)"
    )
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
