"""``corpus inspect`` on an IEMOCAP-sized corpus in IEMOCAP's own layout (151 dialogs, ~11 h).

Writes (once, cached in benchmarks/.cache) a synthetic IEMOCAP_full_release: the real 151 dialog
names over 5 sessions, about 4.5 minutes each, stereo 16-bit dialog wavs with each speaker's energy
in their turns, transcriptions with overlaps, XX and untimed lines, forced alignments with laughs,
EmoEvaluation and 120 Hz MOCAP_head files. Then it times reading and summarising the corpus, counts
the audio the channel decision read, and, side by side, the naive way a script would decide channels:
reading every dialog wav whole.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import soundfile as sf

CACHE = Path(__file__).parent / ".cache" / "iemocap_sized"
SR = 16000


def dialog_names() -> list[tuple[int, str]]:
    names = []
    for session in range(1, 6):
        for wearer in "FM":
            scripts = ["script01_1", "script01_2", "script01_3", "script02_1", "script02_2", "script03_1", "script03_2"]
            impro = [f"impro0{i}" for i in range(1, 8 if session == 1 else 9)]
            if session == 3 and wearer == "M":
                impro = [
                    "impro01",
                    "impro02",
                    "impro03",
                    "impro04",
                    "impro05a",
                    "impro05b",
                    "impro06",
                    "impro07",
                    "impro08a",
                    "impro08b",
                ]
            if session == 5 and wearer == "M":
                scripts = [*scripts, "script01_1b"]
            names += [(session, f"Ses0{session}{wearer}_{x}") for x in impro + scripts]
    return names


def build(root: Path, seed: int = 0) -> Path:
    base = root / "IEMOCAP_full_release"
    marker = root / "complete"
    if marker.exists():
        return base
    rng = np.random.default_rng(seed)
    for session, dialog in dialog_names():
        sess = base / f"Session{session}"
        d = sess / "dialog"
        for sub in ("wav", "transcriptions", "EmoEvaluation", "MOCAP_head"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        duration = float(rng.uniform(200, 340))
        t, lines, emo, utts = 0.5, [], ["% [START_TIME - END_TIME] TURN_NAME EMOTION [V, A, D]\n", "\n"], []
        counters = {"F": 0, "M": 0}
        speaker = "F"
        while t < duration - 6:
            length = float(np.clip(rng.lognormal(0.9, 0.5), 0.5, 8.0))
            idx = counters[speaker]
            counters[speaker] += 1
            utt = f"{dialog}_{speaker}{idx:03d}"
            laugh = rng.random() < 0.03
            text = "well I think that is right" + (" [LAUGHTER]" if laugh else "")
            lines.append(f"{utt} [{t:08.4f}-{t + length:08.4f}]: {text}")
            if rng.random() < 0.02:
                lines.append(f"{'M' if speaker == 'F' else 'F'}: Yeah.")
            emo.append(f"[{t:.4f} - {t + length:.4f}]\t{utt}\tneu\t[2.5000, 2.5000, 2.5000]\nC-E2:\tNeutral;\t()\n\n")
            utts.append((utt, speaker, t, length, laugh))
            t += length + float(rng.uniform(-0.4, 0.8))
            speaker = "M" if speaker == "F" else "F"
        (d / "transcriptions" / f"{dialog}.txt").write_text("\n".join(lines) + "\n")
        (d / "EmoEvaluation" / f"{dialog}.txt").write_text("".join(emo))
        n = int(duration * SR)
        audio = rng.normal(0, 30, size=(n, 2))
        swap = rng.random() < 0.4
        for _utt, spk, start, length, _ in utts:
            a, b = int(start * SR), min(n, int((start + length) * SR))
            ch = (0 if spk == "F" else 1) ^ int(swap)
            audio[a:b, ch] += rng.normal(0, 3000, size=b - a)
            audio[a:b, 1 - ch] += rng.normal(0, 150, size=b - a)
        sf.write(d / "wav" / f"{dialog}.wav", np.clip(audio, -32767, 32767).astype(np.int16), SR, subtype="PCM_16")
        fa = sess / "sentences" / "ForcedAlignment" / dialog
        fa.mkdir(parents=True, exist_ok=True)
        for utt, _, _, length, laugh in utts:
            frames = int(length * 100)
            rows = [
                (0, 9, "<s>"),
                (10, frames // 2, "WELL"),
                (frames // 2 + 1, frames - 11, "++LAUGHTER++" if laugh else "RIGHT"),
            ]
            rows.append((frames - 10, frames - 1, "</s>"))
            text = "\t SFrm  EFrm    SegAScr Word\n" + "".join(f"\t{a:5d} {b:5d} {-1000:10d} {w}\n" for a, b, w in rows)
            (fa / f"{utt}.wdseg").write_text(text + f" Total score: {-4000:11d}\n")
        frames = int(duration * 120)
        tt = np.arange(frames) / 120
        head = np.column_stack(
            [
                np.arange(1, frames + 1),
                tt,
                rng.normal(0, 0.3, (frames, 3)) + 3 * np.sin(tt[:, None] * 0.1),
                np.zeros((frames, 3)),
            ]
        )
        np.savetxt(
            d / "MOCAP_head" / f"{dialog}.txt",
            head,
            fmt=["%d"] + ["%.5f"] * 7,
            header="Frame# Time pitch roll yaw tra_x tra_y tra_z\nGUESSED",
            comments="",
        )
    marker.write_text("ok\n")
    return base


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.parse_args()
    from backchannel.corpus import read_corpus, summarize

    start = time.perf_counter()
    base = build(CACHE)
    built = time.perf_counter() - start
    wavs = sorted(base.glob("Session*/dialog/wav/*.wav"))
    audio_bytes = sum(w.stat().st_size for w in wavs)

    start = time.perf_counter()
    corpus = read_corpus(base)
    summary = summarize(corpus)
    inspect_s = time.perf_counter() - start
    probed = sum(d.metadata["channel_decision"]["probed_s"] for d in corpus)
    probed_bytes = probed * SR * 2 * 2

    start = time.perf_counter()
    for w in wavs:
        sf.read(str(w), dtype="float32")
    naive_s = time.perf_counter() - start

    size = f"{audio_bytes / 2**30:.2f} GiB of dialog wavs" + (f", built in {built:.0f} s" if built > 1 else "")
    print(f"IEMOCAP-sized corpus: {summary['dialogs']} dialogs, {summary['hours']:.1f} h ({size})")
    print(f"read_corpus + summarize (= corpus inspect): {inspect_s:.1f} s   (goal: < 30 s)")
    print(
        f"audio read to decide channels: {probed / 3600:.2f} h of {summary['hours']:.1f} h "
        f"({100 * probed_bytes / audio_bytes:.1f} % of the bytes)"
    )
    print(
        f"peer, reading every dialog wav whole (soundfile.read): {naive_s:.1f} s of I/O alone, "
        f"{naive_s / inspect_s:.1f}x the whole inspect"
    )
    decided = [d.metadata["channel_decision"] for d in corpus]
    print(
        f"channel maps decided from data: {sum(x['how'] == 'data' for x in decided)}/{len(decided)}, "
        f"min log-energy ratio {min(x['score'] for x in decided):.1f}"
    )


if __name__ == "__main__":
    main()
