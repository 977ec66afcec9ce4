"""Speech-like audio for the simulated persons, rendered step by step (numba).

Per person: syllables (a voiced nucleus with a pitch accent, or an unvoiced noise consonant) at a
syllable rate, a sawtooth glottal source through three formant resonators, laughs as bursts ("ha",
4.5 a second) of breathy pulses at about twice the speaking pitch, short nasal "mm" backchannels, and
a noise floor. The humour cue raises and spreads the pitch, adds energy and speeds the syllables;
engagement widens the pitch range and adds energy.

All randomness is a hash of (the person's seed, a counter), never a stateful generator, so a block
of samples is a pure function of the state it starts from: rendering step by step (the Gymnasium
environment) and block by block (the corpus) give the same samples bit for bit.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["RenderState", "render_block"]

# state columns per (row, person)
PHASE, SYL_LEFT, SYL_LEN, SYL_VOICED, SYL_ACCENT, SYL_INDEX, R1A, R1B, R2A, R2B, R3A, R3B = range(12)
COEF = 12  # then 6 resonator coefficients (a1, a2 for each of 3 formants)
LAUGH_T = 18
N_STATE = 19


@numba.njit(cache=True, inline="always")
def _hash(seed: np.uint64, counter: np.uint64) -> float:  # pragma: no cover - compiled
    """splitmix64 of (seed, counter) as a uniform in [0, 1)."""
    z = seed + counter * np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) / 9007199254740992.0


@numba.njit(cache=True)
def _resonator(f: float, bw: float, sr: float) -> tuple[float, float]:  # pragma: no cover - compiled
    r = np.exp(-np.pi * bw / sr)
    return 2.0 * r * np.cos(2.0 * np.pi * f / sr), -r * r


@numba.njit(cache=True)
def render_block(
    speaking: np.ndarray,  # (N, 2, S) bool per step
    laughing: np.ndarray,  # (N, 2, S) bool
    backchannel: np.ndarray,  # (N, 2, S) bool
    cue: np.ndarray,  # (N, 2, S) float
    engagement: np.ndarray,  # (N, 2, S) float
    voice: np.ndarray,  # (N, 2, 4): f0, F1, F2, F3
    seeds: np.ndarray,  # (N, 2) uint64
    first_sample: np.ndarray,  # (N,) int64, global index of the block's first sample
    state: np.ndarray,  # (N, 2, N_STATE) float64, updated in place
    hop: int,
    sr: float,
    syllable_rate: float,
    cue_raise: float,
    cue_spread: float,
    cue_db: float,
    cue_rate: float,
    noise_floor: float,
    out: np.ndarray,  # (N, 2, S * hop) float32
) -> None:  # pragma: no cover - compiled
    n_rows, _, n_steps = speaking.shape
    for i in range(n_rows):
        for p in range(2):
            st = state[i, p]
            seed = np.uint64(seeds[i, p])
            f0_base = voice[i, p, 0]
            for s in range(n_steps):
                laugh = laughing[i, p, s]  # a laugh overrides speech and backchannels
                talk = speaking[i, p, s] and not laugh
                mm = backchannel[i, p, s] and not talk and not laugh
                c = cue[i, p, s]
                e = engagement[i, p, s]
                # the speech level is constant over a step: its power of ten once, not per sample
                level_db = -27.0 if mm else -16.0 + 8.0 * (e - 0.5) + cue_db * c
                gain = 10.0 ** (level_db / 20.0)
                for j in range(hop):
                    k = s * hop + j
                    index = np.uint64(first_sample[i] + k)
                    noise = (
                        _hash(seed, index * np.uint64(2)) + _hash(seed, index * np.uint64(2) + np.uint64(1)) - 1.0
                    ) * 2.45
                    src = 0.0
                    amp = 0.0
                    if talk or mm:
                        if st[SYL_LEFT] <= 0:
                            syl = np.uint64(st[SYL_INDEX]) + np.uint64(1)
                            st[SYL_INDEX] = float(syl)
                            h1 = _hash(seed ^ np.uint64(0xA5A5), syl * np.uint64(4))
                            h2 = _hash(seed ^ np.uint64(0xA5A5), syl * np.uint64(4) + np.uint64(1))
                            h3 = _hash(seed ^ np.uint64(0xA5A5), syl * np.uint64(4) + np.uint64(2))
                            h4 = _hash(seed ^ np.uint64(0xA5A5), syl * np.uint64(4) + np.uint64(3))
                            rate = syllable_rate * (1.0 + (cue_rate - 1.0) * c)
                            length = sr / rate * (0.6 + 0.8 * h1)
                            st[SYL_LEN] = length
                            st[SYL_LEFT] = length
                            st[SYL_VOICED] = 1.0 if (h2 > 0.28 or mm) else 0.0
                            spread = (0.12 + 0.16 * e) * (1.0 + (cue_spread - 1.0) * c)
                            st[SYL_ACCENT] = 1.0 + spread * (2.0 * h3 - 1.0)
                            f1 = voice[i, p, 1] * (0.75 + 0.5 * h4) * (0.55 if mm else 1.0)
                            f2 = voice[i, p, 2] * (0.8 + 0.45 * h3) * (0.8 if mm else 1.0)
                            a, b = _resonator(f1, 90.0, sr)
                            st[COEF], st[COEF + 1] = a, b
                            a, b = _resonator(f2, 110.0, sr)
                            st[COEF + 2], st[COEF + 3] = a, b
                            a, b = _resonator(voice[i, p, 3], 160.0, sr)
                            st[COEF + 4], st[COEF + 5] = a, b
                        pos = 1.0 - st[SYL_LEFT] / st[SYL_LEN]
                        envelope = np.sin(np.pi * pos) ** 0.7
                        st[SYL_LEFT] -= 1.0
                        amp = gain * envelope
                        if st[SYL_VOICED] > 0.5:
                            f0 = f0_base * (1.0 + cue_raise * c) * st[SYL_ACCENT] * (1.0 - 0.08 * pos)
                            if mm:
                                f0 = 0.9 * f0_base
                            st[PHASE] += f0 / sr
                            st[PHASE] -= np.floor(st[PHASE])
                            src = 2.0 * st[PHASE] - 1.0
                        else:
                            src = 0.35 * noise
                    elif laugh:
                        st[LAUGH_T] += 1.0 / sr
                        burst = np.sin(2.0 * np.pi * 4.5 * st[LAUGH_T])
                        envelope = burst * burst if burst > 0 else 0.0
                        f0 = 1.9 * f0_base * (1.0 + 0.12 * np.sin(2.0 * np.pi * 1.3 * st[LAUGH_T]))
                        st[PHASE] += f0 / sr
                        st[PHASE] -= np.floor(st[PHASE])
                        src = 0.7 * (2.0 * st[PHASE] - 1.0) + 0.45 * noise
                        amp = 10.0 ** (-14.0 / 20.0) * envelope
                        if st[COEF] == 0.0:
                            a, b = _resonator(voice[i, p, 1] * 1.2, 120.0, sr)
                            st[COEF], st[COEF + 1] = a, b
                            a, b = _resonator(voice[i, p, 2], 150.0, sr)
                            st[COEF + 2], st[COEF + 3] = a, b
                            a, b = _resonator(voice[i, p, 3], 200.0, sr)
                            st[COEF + 4], st[COEF + 5] = a, b
                    if not laugh:
                        st[LAUGH_T] = 0.0
                    if not (talk or mm):
                        st[SYL_LEFT] = 0.0
                    x = src * amp * 0.08
                    y1 = x + st[COEF] * st[R1A] + st[COEF + 1] * st[R1B]
                    st[R1B] = st[R1A]
                    st[R1A] = y1
                    y2 = y1 * 0.25 + st[COEF + 2] * st[R2A] + st[COEF + 3] * st[R2B]
                    st[R2B] = st[R2A]
                    st[R2A] = y2
                    y3 = y2 * 0.3 + st[COEF + 4] * st[R3A] + st[COEF + 5] * st[R3B]
                    st[R3B] = st[R3A]
                    st[R3A] = y3
                    out[i, p, k] = np.float32(y3 + 0.2 * y1 + noise_floor * noise)


class RenderState:
    """The renderer's memory for N rows of two persons (phases, syllables, filters)."""

    def __init__(self, voices: np.ndarray, seeds: np.ndarray) -> None:
        self.voice = np.ascontiguousarray(voices, dtype=np.float64)  # (N, 2, 4)
        self.seeds = np.ascontiguousarray(seeds, dtype=np.uint64)  # (N, 2)
        self.state = np.zeros((len(voices), 2, N_STATE))
        self.sample = np.zeros(len(voices), np.int64)

    def fork(self, parents: np.ndarray) -> None:
        """Append one row per entry of ``parents``, a copy of that row's memory (see ``World.fork``)."""
        parents = np.asarray(parents, np.int64)
        for name in ("voice", "seeds", "state", "sample"):
            value = getattr(self, name)
            setattr(self, name, np.concatenate([value, value[parents]]))

    @staticmethod
    def concat(parts: list[RenderState], rows: list[np.ndarray]) -> RenderState:
        """Rows of several render states stacked into one (copies)."""
        new = RenderState(
            np.concatenate([p.voice[r] for p, r in zip(parts, rows, strict=True)]),
            np.concatenate([p.seeds[r] for p, r in zip(parts, rows, strict=True)]),
        )
        new.state = np.concatenate([p.state[r] for p, r in zip(parts, rows, strict=True)])
        new.sample = np.concatenate([p.sample[r] for p, r in zip(parts, rows, strict=True)])
        return new
