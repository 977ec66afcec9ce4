"""A byte-faithful miniature of IEMOCAP_full_release with every quirk of iemocap.md section 11.

``make_iemocap(root)`` writes the tree and returns the ground truth the reader must recover. Speech
is espeak-ng's, laughs are the laugh-like signal, each speaker on the channel the fixture says
(one dialog has them swapped), with a little crosstalk. Content the spec marks unknown is written
as clearly fake placeholders (``GUESSED``) that the reader must not depend on.
"""

from __future__ import annotations

import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import soundfile as sf

from backchannel.features import read_audio

from signals import laugh as laugh_signal

SR = 16000
MARKERS = (
    "CH1 CH2 CH3 FH1 FH2 FH3 LC1 LC2 LC3 LC4 LC5 LC6 LC7 LC8 RC1 RC2 RC3 RC4 RC5 RC6 RC7 RC8 LLID RLID MH MNOSE "
    "LNSTRL TNOSE RNSTRL LBM0 LBM1 LBM2 LBM3 RBM0 RBM1 RBM2 RBM3 LBRO1 LBRO2 LBRO3 LBRO4 RBRO1 RBRO2 RBRO3 RBRO4 "
    "Mou1 Mou2 Mou3 Mou4 Mou5 Mou6 Mou7 Mou8 LHD RHD"
).split()


@dataclass
class Utt:
    """One transcription line of the fixture."""

    utt: str | None  # None: an untimed line
    speaker: str  # F or M
    start: float
    end: float
    text: str
    laugh: tuple[float, float] | None = None  # utterance-relative laugh span in the wdseg
    wdseg: bool = True  # write the forced alignment (False: the real corpus's missing files)
    line: str | None = None  # a verbatim line, when the format itself is the quirk


@dataclass
class DialogTruth:
    """What the reader must find in one dialog."""

    id: str
    session: int
    wearer: str
    channels: dict[str, int]
    utts: list[Utt]
    nods: list[tuple[float, float]] = field(default_factory=list)
    shakes: list[tuple[float, float]] = field(default_factory=list)
    duration: float = 0.0
    laughs: dict[str, list[tuple[float, float, str]]] = field(default_factory=dict)  # speaker -> (start, end, how)
    backchannels: dict[str, list[str]] = field(default_factory=dict)  # speaker -> utt ids
    emotions: dict[str, str] = field(default_factory=dict)


def _dialogs() -> list[DialogTruth]:
    d1 = DialogTruth(
        "Ses01F_impro01",
        1,
        "F",
        {"F": 0, "M": 1},
        [
            Utt("Ses01F_impro01_F000", "F", 1.0, 3.2, "Excuse me."),
            Utt("Ses01F_impro01_M000", "M", 2.8, 5.5, "Do you have your forms?"),  # overlaps F000
            Utt("Ses01F_impro01_F001", "F", 5.9, 6.8, "Yeah."),
            Utt(None, "M", 0, 0, "Yeah.", line="M: Yeah. "),
            Utt(
                "Ses01F_impro01_M001",
                "M",
                7.2,
                10.4,
                "You need to fill out this one, husband.[LAUGHTER]",
                laugh=(2.41, 3.01),
            ),
            Utt("Ses01F_impro01_F002", "F", 10.9, 12.5, "[LAUGHTER]", wdseg=False),  # laughter only, no alignment
            Utt("Ses01F_impro01_F003", "F", 14.0, 17.0, "Oh, that is really funny. [laughter]", laugh=(2.1, 2.91)),
            Utt("Ses01F_impro01_M002", "M", 13.2, 14.6, "Okay."),  # listed after F003: starts out of order
            Utt(None, "F", 0, 0, "[LAUGHTER]", line="F:[LAUGHTER]"),
            Utt("Ses01F_impro01_M003", "M", 18.0, 21.0, "Let me see your identification please."),
            Utt("Ses01F_impro01_F004", "F", 21.5, 24.0, "Here it is."),
        ],
        nods=[(6.0, 6.7), (15.2, 16.3)],
        shakes=[(19.0, 19.9)],
    )
    d2 = DialogTruth(
        "Ses03M_impro05a",
        3,
        "M",
        {"F": 1, "M": 0},  # swapped channels
        [
            Utt("Ses03M_impro05a_M000", "M", 0.8, 3.0, "I got the job!"),
            Utt("Ses03M_impro05a_F000", "F", 3.4, 5.2, "That's wonderful, congratulations."),
            Utt("Ses03M_impro05a_FXX0", "F", 5.4, 6.1, "Uh-huh, uh-huh."),
            Utt("Ses03M_impro05a_M001", "M", 6.5, 9.0, "I start next week."),
            Utt("Ses03M_impro05a_MXX0", "M", 9.3, 11.0, "[LAUGHTER], That's what they say."),
            Utt("Ses03M_impro05a_F001", "F", 11.5, 14.0, "We should celebrate tonight."),
        ],
        nods=[(7.0, 7.8)],
    )
    d3 = DialogTruth(
        "Ses05M_script01_1b",
        5,
        "M",
        {"F": 0, "M": 1},
        [
            Utt("Ses05M_script01_1b_F000", "F", 1.0, 3.5, "Where have you been all night?"),
            Utt("Ses05M_script01_1b_MXX0", "M", 3.8, 4.4, "", line="Ses05M_script01_1b_MXX0 [003.8000-004.4000]: "),
            Utt("Ses05M_script01_1b_M000", "M", 4.6, 7.0, "Out with my friends."),
            Utt(
                "Ses05M_script01_1b_FXX2",
                "F",
                7.4741,
                7.9121,
                "Yeah.",
                line="Ses05M_script01_1b_FXX2 [007.9121-007.4741]: Yeah.",
            ),  # end < start in the file
            Utt("Ses05M_script01_1b_M001", "M", 8.5, 11.0, "It is none of your business."),
        ],
        shakes=[(9.0, 9.8)],
    )
    for d in (d1, d2, d3):
        d.duration = max(u.end for u in d.utts) + 1.0
        d.laughs = {"F": [], "M": []}
        d.backchannels = {"F": [], "M": []}
        for u in d.utts:
            if u.utt is None:
                continue
            if u.laugh is not None:
                d.laughs[u.speaker].append((round(u.start + u.laugh[0], 4), round(u.start + u.laugh[1], 4), "wdseg"))
            elif u.text == "[LAUGHTER]":
                d.laughs[u.speaker].append((u.start, u.end, "utterance"))
            if u.text in ("Yeah.", "Okay.", "Uh-huh, uh-huh."):
                d.backchannels[u.speaker].append(u.utt)
    return [d1, d2, d3]


_SPEECH: dict[tuple[str, str], np.ndarray] = {}


def _speak(text: str, voice: str) -> np.ndarray:
    key = (text, voice)
    if key not in _SPEECH:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "u.wav"
            words = text.replace("[LAUGHTER]", "").replace("[laughter]", "").strip() or "hm"
            subprocess.run(["espeak-ng", "-v", voice, "-w", str(path), words], check=True)
            _SPEECH[key] = read_audio(path).samples
    return _SPEECH[key]


def _render(d: DialogTruth) -> dict[str, np.ndarray]:
    """Each speaker's own track (their speech and laughs at their times)."""
    n = int(d.duration * SR)
    tracks = {"F": np.zeros(n, np.float32), "M": np.zeros(n, np.float32)}
    voice = {"F": "en-us+f2", "M": "en-us+m3"}
    for u in d.utts:
        if u.utt is None or u.end <= u.start:
            continue
        a, b = int(u.start * SR), int(u.end * SR)
        span = b - a
        if u.text == "[LAUGHTER]":
            seg = laugh_signal(span / SR + 0.01, seed=a)[:span]
        else:
            seg = _speak(u.text, voice[u.speaker])[:span]
            if u.laugh is not None:
                la, lb = int(u.laugh[0] * SR), min(span, int(u.laugh[1] * SR))
                seg = np.concatenate([seg, np.zeros(max(0, span - len(seg)), np.float32)])
                seg[la:lb] = laugh_signal((lb - la) / SR + 0.01, seed=la)[: lb - la]
        tracks[u.speaker][a : a + len(seg)] += 0.8 * seg
    return tracks


def _transcription(d: DialogTruth) -> str:
    lines = []
    for u in d.utts:
        if u.line is not None:
            lines.append(u.line)
        else:
            assert u.utt is not None
            lines.append(f"{u.utt} [{u.start:08.4f}-{u.end:08.4f}]: {u.text}")
    return "\n".join(lines) + "\n"


def _emo_evaluation(d: DialogTruth) -> str:
    out = ["% [START_TIME - END_TIME] TURN_NAME EMOTION [V, A, D]\n", "\n"]
    evaluated = [u for u in d.utts if u.utt is not None and "XX" not in u.utt]
    codes = ["neu", "fru", "hap", "exc", "xxx", "sad", "ang"]
    ordered = sorted(evaluated, key=lambda u: (u.speaker, u.utt))  # F first, then M, by index
    for k, u in enumerate(ordered):
        code = codes[k % len(codes)]
        assert u.utt is not None
        d.emotions[u.utt] = code
        out.append("[%.4f - %.4f]\t%s\t%s\t[%.4f, %.4f, %.4f]\n" % (u.start, u.end, u.utt, code, 2.5, 3.0, 2.0))
        out.append("C-E2:\t%s\t(%s)\n" % ("Neutral;", ""))
        out.append("C-E3:\t%s\t(%s)\n" % ("Frustration; Anger;", "mildly annoyed"))
        out.append("C-%s1:\t%s\t(%s)\n" % (u.speaker, "Neutral;", ""))
        dom = "" if k == 1 else "2"  # one missing dom value: 'dom  ;'
        out.append("A-E3:\tval %s; act %s; dom  %s;\t(%s)\n" % ("3", "2", dom, ""))
        out.append("A-%s1:\tval %s; act %s; dom  %s;\t(%s)\n" % (u.speaker, "2", "3", "3", ""))
        out.append("\n")
    return "".join(out)


def _wdseg(u: Utt) -> tuple[str, str]:
    """(.wdseg, .phseg) text for an utterance, frames contiguous and inclusive, 10 ms each."""
    frames = int(round((u.end - u.start) * 100))
    words = [w.strip(".,!?").upper() for w in u.text.replace("[LAUGHTER]", " ").replace("[laughter]", " ").split()]
    words = [w for w in words if w]
    rows: list[tuple[int, int, str, str]] = []
    cursor = 0
    laugh = (int(round(u.laugh[0] * 100)), int(round(u.laugh[1] * 100)) - 1) if u.laugh else None
    speech_end = laugh[0] if laugh else frames - 20
    rows.append((0, 9, "<s>", "SIL"))
    cursor = 10
    per = max(1, (speech_end - 10 - 8) // max(1, len(words)))
    for i, w in enumerate(words):
        token = f"{w}(2)" if i == 1 else w
        rows.append((cursor, cursor + per - 1, token, f"{w[:2] or 'AH'} SIL K b"))
        cursor += per
        if i == 0:
            rows.append((cursor, cursor + 7, "<sil>", "SIL"))
            cursor += 8
    if laugh:
        if cursor < laugh[0]:
            rows.append((cursor, laugh[0] - 1, "<sil>", "SIL"))
        rows.append((laugh[0], laugh[1], "++LAUGHTER++", "+LAUGHTER+"))
        cursor = laugh[1] + 1
    rows.append((cursor, frames - 1, "</s>", "SIL"))
    scores = [-1000 * (r[1] - r[0] + 1) - 17 for r in rows]
    wd = "\t%5s %5s %10s %s\n" % ("SFrm", "EFrm", "SegAScr", "Word")
    ph = "\t SFrm  EFrm   SegAScr Phone\n"
    for (a, b, word, phone), score in zip(rows, scores, strict=True):
        wd += "\t%5d %5d %10d %s\n" % (a, b, score, word)
        ph += "\t%5d %5d %9d %s\n" % (a, b, score, phone)
    wd += " Total score: %11d\n" % sum(scores)
    ph += " Total score: %11d\n" % sum(scores)
    return wd, ph


def _head_motion(d: DialogTruth, rng: np.random.Generator) -> str:
    n = int(d.duration * 120)
    t = np.arange(n) / 120
    pitch = 3 * np.sin(2 * np.pi * 0.05 * t) + 0.15 * rng.standard_normal(n)
    yaw = -2 + 2 * np.sin(2 * np.pi * 0.03 * t + 1) + 0.15 * rng.standard_normal(n)
    roll = 0.15 * rng.standard_normal(n)
    for axis, spans in ((pitch, d.nods), (yaw, d.shakes)):
        for a, b in spans:
            sel = (t >= a) & (t <= b)
            cycles = 2.0
            axis[sel] += 4.0 * np.sin(2 * np.pi * cycles * (t[sel] - a) / (b - a))
    # a short gap (interpolated) inside the first gesture region, a long one elsewhere
    pitch[int(2.0 * 120) : int(2.05 * 120)] = np.nan
    yaw[int(2.0 * 120) : int(2.05 * 120)] = np.nan
    long_gap = slice(int((d.duration - 0.9) * 120), int((d.duration - 0.2) * 120))
    pitch[long_gap] = yaw[long_gap] = roll[long_gap] = np.nan
    lines = ["Frame# Time pitch roll yaw tra_x tra_y tra_z", "GUESSED second header line (content unknown)"]
    for i in range(n):
        values = [pitch[i], roll[i], yaw[i], 10.0, -5.0, 100.0]
        lines.append(f"{i + 1} {t[i]:.5f} " + " ".join("NaN" if np.isnan(v) else f"{v:.5f}" for v in values))
    return "\n".join(lines) + "\n"


def _rotated(rng: np.random.Generator) -> str:
    lines = ["Frame# Time " + " ".join(MARKERS), "GUESSED " + " ".join(f"X{i} Y{i} Z{i}" for i in range(len(MARKERS)))]
    for i in range(120):
        values = " ".join(f"{v:.5f}" for v in rng.standard_normal(3 * len(MARKERS)))
        lines.append(f"{i + 1} {i / 120:.5f} {values}")
    return "\n".join(lines) + "\n"


def make_iemocap(root: Path, *, broken: bool = True) -> dict[str, DialogTruth]:
    """Write the miniature under ``root/IEMOCAP_full_release``; return the truth per dialog."""
    rng = np.random.default_rng(11)
    base = root / "IEMOCAP_full_release"
    (base / "Documentation").mkdir(parents=True)
    (base / "README.txt").write_text("GUESSED placeholder for the corpus README\n")
    (base / "Documentation" / "timeinfo.txt").write_text("GUESSED placeholder\n")
    truths = {}
    for d in _dialogs():
        sess = base / f"Session{d.session}"
        dialog = sess / "dialog"
        for sub in ("wav", "transcriptions", "EmoEvaluation/Categorical", "MOCAP_head", "MOCAP_rotated", "MOCAP_hand"):
            (dialog / sub).mkdir(parents=True, exist_ok=True)
        tracks = _render(d)
        n = len(tracks["F"])
        stereo = np.zeros((n, 2), np.float32)
        for s, ch in d.channels.items():
            other = "M" if s == "F" else "F"
            stereo[:, ch] = tracks[s] + 0.05 * tracks[other]  # a little crosstalk
        stereo += 0.001 * rng.standard_normal(stereo.shape).astype(np.float32)
        sf.write(dialog / "wav" / f"{d.id}.wav", stereo, SR, subtype="PCM_16")
        (dialog / "wav" / f"._{d.id}.wav").write_bytes(b"\x00\x05\x16\x07AppleDouble junk")
        (dialog / "transcriptions" / f"{d.id}.txt").write_text(_transcription(d))
        (dialog / "EmoEvaluation" / f"{d.id}.txt").write_text(_emo_evaluation(d))
        (dialog / "EmoEvaluation" / f"._{d.id}.txt").write_bytes(b"\x00\x05\x16\x07junk")
        (dialog / "EmoEvaluation" / "Categorical" / f"{d.id}_e2_cat.txt").write_text(
            "".join(f"{u.utt} :Neutral state; ()\n" for u in d.utts if u.utt and "XX" not in u.utt)
        )
        (dialog / "MOCAP_head" / f"{d.id}.txt").write_text(_head_motion(d, rng))
        (dialog / "MOCAP_rotated" / f"{d.id}.txt").write_text(_rotated(rng))
        (dialog / "MOCAP_hand" / f"{d.id}.txt").write_text("Frame# Time GUESSED\nGUESSED\n1 0.00000 0.00000\n")
        for s in ("F", "M"):
            lab = dialog / "lab" / f"Ses0{d.session}_{s}"
            lab.mkdir(parents=True, exist_ok=True)
            segs = [u for u in d.utts if u.utt and u.speaker == s]
            (lab / f"{d.id}.lab").write_text(
                "GUESSED first line (content unknown)\n" + "".join(f"{u.start:.4f} {u.end:.4f} {u.utt}\n" for u in segs)
            )
        for u in d.utts:
            if u.utt is None or "XX" in u.utt:
                continue
            wav_dir = sess / "sentences" / "wav" / d.id
            wav_dir.mkdir(parents=True, exist_ok=True)
            ch = d.channels[u.speaker]
            sf.write(wav_dir / f"{u.utt}.wav", stereo[int(u.start * SR) : int(u.end * SR), ch], SR, subtype="PCM_16")
            if u.wdseg:
                fa = sess / "sentences" / "ForcedAlignment" / d.id
                fa.mkdir(parents=True, exist_ok=True)
                wd, ph = _wdseg(u)
                (fa / f"{u.utt}.wdseg").write_text(wd)
                (fa / f"{u.utt}.phseg").write_text(ph)
                (fa / f"{u.utt}.syseg").write_text("SFrm EFrm SegAScr Syllable\n    0     9      -1000 GUESSED\n")
        truths[d.id] = d
    if broken:
        # a dialog whose wav is not audio: reported and skipped, the rest is read
        bad = base / "Session5" / "dialog"
        (bad / "wav" / "Ses05F_impro01.wav").write_bytes(b"RIFF....not really a wave file")
        (bad / "transcriptions" / "Ses05F_impro01.txt").write_text("Ses05F_impro01_F000 [001.0000-002.0000]: Hi.\n")
    return truths
