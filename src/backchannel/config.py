"""Typed, documented configuration, written next to every artefact it produced.

Each configurable part of the pipeline has one frozen dataclass here. Every field has a default that
follows ``docs/design.md`` (and through it the paper), a one-line docstring, and is validated when the
object is built, so a misconfigured extractor fails at start-up rather than mid-conversation.
Configs round-trip through plain JSON (:meth:`FeatureConfig.to_dict` / :meth:`FeatureConfig.from_dict`)
so that a saved artefact can rebuild the exact pipeline that made it.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import hashlib
import inspect
import itertools
import json
import textwrap
import typing
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

from backchannel.errors import ParameterError, field_error_if

__all__ = ["FeatureConfig", "config_from_dict", "config_hash", "config_to_dict", "field_docs"]

_C = TypeVar("_C")


def config_to_dict(config: Any) -> dict[str, Any]:
    """Return a config dataclass as a JSON-ready dict (with its class name under ``"type"``)."""
    return {"type": type(config).__name__, **dataclasses.asdict(config)}


def config_from_dict(cls: type[_C], data: dict[str, Any], where: str | None = None) -> _C:
    """Rebuild a config of class ``cls`` from :func:`config_to_dict` output (or a TOML table).

    Unknown keys are an error (they mean the file was written by another version or for another
    part, or a typo); missing keys take their defaults; a nested table is the nested config, a list
    of tables a tuple of them. ``where`` names the place in errors (default: the class name).
    """
    where = where or cls.__name__
    data = dict(data)
    kind = data.pop("type", cls.__name__)
    if kind != cls.__name__:
        raise ParameterError(f"{where}: expected a {cls.__name__}, found a {kind}")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ParameterError(f"{where} has no field(s) {', '.join(unknown)}")
    hints = typing.get_type_hints(cls)
    for name, value in data.items():
        data[name] = _typed(value, hints[name], f"{where}.{name}")
    return cls(**data)


def _typed(value: Any, hint: Any, where: str) -> Any:
    """``value`` as the field type ``hint`` wants (an int is a float; a list is a tuple), or a ParameterError.

    A config file is typed text: ``n_mels = "40"`` or ``window_s = true`` must be refused where it is
    read, naming the field, not fail (or worse, pass) somewhere deep in the pipeline.
    """
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return config_from_dict(hint, value, where)  # type: ignore[arg-type]
    if origin is Literal:
        if value in typing.get_args(hint) and not isinstance(value, bool):
            return value
        expected = "|".join(map(str, typing.get_args(hint)))
    elif origin is tuple:
        item = typing.get_args(hint)[0]
        if isinstance(value, list | tuple):
            return tuple(_typed(v, item, f"{where}[{i}]") for i, v in enumerate(value))
        expected = f"a list of {getattr(item, '__name__', item)}"
    elif hint is bool:
        if isinstance(value, bool):
            return value
        expected = "true or false"
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        expected = "a whole number"
    elif hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        expected = "a number"
    elif hint is str:
        if isinstance(value, str):
            return value
        expected = "a string"
    else:  # a type this checker does not know: left to the dataclass's own validation
        return value
    raise ParameterError(f"{where}={value!r}: expected {expected}, found {type(value).__name__}")


def config_hash(config: Any) -> str:
    """A short, stable hash of a config's content (sha256 of its sorted JSON, 16 hex digits)."""
    text = json.dumps(config_to_dict(config), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def field_docs(cls: type) -> dict[str, str]:
    """Each field's attribute docstring (the string literal under it in the class body), by field name,
    its whitespace folded to single spaces; a field without one is absent."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0]
    assert isinstance(tree, ast.ClassDef)
    docs = {}
    for field, doc in itertools.pairwise(tree.body):
        if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name) and isinstance(doc, ast.Expr):
            if isinstance(doc.value, ast.Constant) and isinstance(doc.value.value, str):
                docs[field.target.id] = " ".join(doc.value.value.split())
    return docs


@dataclass(frozen=True)
class FeatureConfig:
    r"""How audio becomes 19 frame features per 25 ms step and 209-dim states.

    Frame features, per step :math:`t` (frame :math:`t` ends at sample :math:`(t+1) \cdot hop`, so it
    never looks ahead): 13 MFCCs, intensity (dB), F0 (Hz, 0 when unvoiced), pitch confidence in
    [0, 1], and the causal differences :math:`x_t - x_{t-1}` of the last three. The state at step
    :math:`t` is 11 functionals of each frame feature over frames :math:`t-39 .. t` (the past 1 s),
    feature-major.

    The MFCC is librosa's definition with ``center=False`` on a signal padded with
    ``frame_length - hop_length`` zeros at the start, a periodic Hamming window, a power spectrum,
    a mel filterbank (Slaney or HTK scale), ``10 log10(max(S, log_floor))`` with no ``top_db`` clip
    (that clip depends on the whole signal and so cannot stream), and an orthonormal DCT-II.

    Pitch is a causal autocorrelation tracker after Boersma (1993), the method of Praat's
    ``To Pitch (ac)``: a Hann window of ``pitch_periods`` periods of ``f0_min`` ending with the
    frame, autocorrelation normalised by the window's own, parabolic peak interpolation, Praat's
    octave cost, and Praat's voicing rule with the global peak replaced by the running peak of the
    audio so far (Praat's is the whole file's, which no streaming extractor can know).

    References:
        P. Boersma, "Accurate short-term analysis of the fundamental frequency and the
        harmonics-to-noise ratio of a sampled sound", IFA Proceedings 17, 1993.
        N. Hussain et al., "Batch Recurrent Q-Learning for Backchannel Generation Towards Engaging
        Agents", ACII 2019 (the 19 features and 11 functionals).
    """

    sample_rate: int = 16000
    """Hz; audio at any other rate is resampled to this one before analysis"""
    hop_length: int = 400
    """samples per step (400 at 16 kHz = 25 ms, 40 Hz)"""
    frame_length: int = 640
    """samples in the MFCC and intensity window (640 at 16 kHz = 40 ms)"""
    n_fft: int = 640
    """FFT size of the MFCC spectrum (>= frame_length; zero-padded)"""
    n_mfcc: int = 13
    """cepstral coefficients kept, c0 included"""
    n_mels: int = 40
    """mel bands of the filterbank"""
    mel_fmin: float = 0.0
    """Hz, lowest edge of the mel filterbank"""
    mel_fmax: float = 8000.0
    """Hz, highest edge of the mel filterbank (<= sample_rate / 2)"""
    mel_scale: Literal["slaney", "htk"] = "slaney"
    """mel scale: Slaney's (librosa's default) or HTK's 2595 log10(1 + f / 700)"""
    mel_norm: Literal["slaney", "none"] = "slaney"
    """filter normalisation: Slaney's equal-area triangles (librosa's default) or none"""
    log_floor: float = 1e-10
    """floor of the mel power before 10 log10 (librosa's amin)"""
    intensity_reference: float = 2e-5
    """intensity is 10 log10(mean square / reference^2): 2e-5 reads full scale as 1 Pa, as Praat does"""
    f0_min: float = 60.0
    """Hz, lowest F0 searched (also sets the pitch window)"""
    f0_max: float = 600.0
    """Hz, highest F0 searched; laughter goes well above speech"""
    pitch_periods: float = 3.0
    """pitch window length in periods of f0_min (Praat's 3 for the AC method)"""
    pitch_decimation: int = 2
    """pitch is tracked at sample_rate / this (a causal low-pass FIR first; 1 = full rate)"""
    voicing_threshold: float = 0.45
    """normalised autocorrelation a frame needs to count as voiced (Praat's default)"""
    silence_threshold: float = 0.03
    """frames whose peak is below this fraction of the running peak lean unvoiced (Praat's rule)"""
    octave_cost: float = 0.01
    """per octave, favours higher F0 candidates so that subharmonics lose (Praat's default)"""
    window_frames: int = 40
    """frames in the functional window (40 x 25 ms = the past 1 s)"""

    def __post_init__(self) -> None:
        field_error_if(not (self.sample_rate >= 8000), self, "sample_rate", "must be >= 8000")
        field_error_if(not (self.hop_length > 0), self, "hop_length", "must be > 0")
        field_error_if(
            not (self.frame_length >= self.hop_length), self, "frame_length", f"must be >= hop_length={self.hop_length}"
        )
        field_error_if(
            not (self.n_fft >= self.frame_length), self, "n_fft", f"must be >= frame_length={self.frame_length}"
        )
        field_error_if(not (self.n_mels >= 2), self, "n_mels", "must be >= 2")
        field_error_if(not (1 <= self.n_mfcc <= self.n_mels), self, "n_mfcc", f"must be in 1..n_mels={self.n_mels}")
        field_error_if(
            not (0 <= self.mel_fmin < self.mel_fmax <= self.sample_rate / 2),
            self,
            "mel_fmax",
            f"must satisfy 0 <= mel_fmin={self.mel_fmin} < mel_fmax <= sample_rate/2",
        )
        field_error_if(self.mel_scale not in ("slaney", "htk"), self, "mel_scale", "must be slaney|htk")
        field_error_if(self.mel_norm not in ("slaney", "none"), self, "mel_norm", "must be slaney|none")
        field_error_if(not (self.log_floor > 0), self, "log_floor", "must be > 0")
        field_error_if(not (self.intensity_reference > 0), self, "intensity_reference", "must be > 0")
        field_error_if(
            not (0 < self.f0_min < self.f0_max <= self.sample_rate / 4),
            self,
            "f0_max",
            f"must satisfy 0 < f0_min={self.f0_min} < f0_max <= sample_rate/4",
        )
        field_error_if(not (self.pitch_periods >= 1.5), self, "pitch_periods", "must be >= 1.5")
        field_error_if(
            not (
                self.pitch_decimation >= 1
                and self.hop_length % self.pitch_decimation == 0
                and self.f0_max <= self.sample_rate / self.pitch_decimation / 4
            ),
            self,
            "pitch_decimation",
            "must be >= 1, divide hop_length, and leave f0_max <= (sample_rate / pitch_decimation) / 4",
        )
        field_error_if(not (0 < self.voicing_threshold < 1), self, "voicing_threshold", "must be in (0, 1)")
        field_error_if(not (0 <= self.silence_threshold < 1), self, "silence_threshold", "must be in [0, 1)")
        field_error_if(not (self.octave_cost >= 0), self, "octave_cost", "must be >= 0")
        field_error_if(not (self.window_frames >= 2), self, "window_frames", "must be >= 2")

    # Derived sizes: computed (once, then cached), never stored, so a config cannot disagree with itself.

    @functools.cached_property
    def pitch_rate(self) -> float:
        """Hz at which pitch is tracked."""
        return self.sample_rate / self.pitch_decimation

    @functools.cached_property
    def pitch_window(self) -> int:
        """Samples (at :attr:`pitch_rate`) in the pitch window: ``pitch_periods / f0_min`` seconds."""
        return int(round(self.pitch_periods * self.pitch_rate / self.f0_min))

    @functools.cached_property
    def decimator_taps(self) -> int:
        """Length of the causal low-pass FIR applied before decimating for pitch (1: none)."""
        return 16 * self.pitch_decimation if self.pitch_decimation > 1 else 1

    @functools.cached_property
    def context(self) -> int:
        """Samples of history before a block's first step that its analysis windows reach back.

        A multiple of ``pitch_decimation``, so that every step ends on a decimated sample.
        """
        d = self.pitch_decimation
        reach = max(self.frame_length, d * self.pitch_window + self.decimator_taps) - self.hop_length
        return -(-reach // d) * d

    @functools.cached_property
    def step_seconds(self) -> float:
        """Seconds per step (25 ms by default)."""
        return self.hop_length / self.sample_rate

    @functools.cached_property
    def n_frame_features(self) -> int:
        """Frame features per step: the MFCCs plus six prosodic features (19 by default)."""
        return self.n_mfcc + 6

    @functools.cached_property
    def n_state_features(self) -> int:
        """State dimension: 11 functionals per frame feature (209 by default)."""
        return 11 * self.n_frame_features

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict, the inverse of :meth:`from_dict`."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureConfig:
        """Rebuild from :meth:`to_dict` output; unknown keys are a :class:`ParameterError`."""
        return config_from_dict(cls, data)
