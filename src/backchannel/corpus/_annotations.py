"""ELAN (.eaf) and Praat TextGrid annotation tiers, mapped to (speaker, kind) events.

A corpus says how its tiers map in ``[tiers]`` of ``corpus.toml``: a tier name maps to a speaker and
an event kind; a name may hold ``{speaker}``, which matches either speaker id of the dialog. Tiers that
match nothing are reported, not guessed at.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from backchannel.corpus._model import EVENT_KINDS, Problem
from backchannel.errors import DataError

__all__ = ["AnnotatedEvent", "TierRule", "read_annotation_file", "resolve_tier"]


@dataclass(frozen=True)
class TierRule:
    """``pattern`` (a tier name, possibly with ``{speaker}``) -> events of ``kind`` for ``speaker``."""

    pattern: str
    kind: str
    speaker: str | None = None
    """fixed speaker id; None when the pattern names it with ``{speaker}``"""

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise DataError(
                f"tier {self.pattern!r}: unknown kind {self.kind!r}; expected one of {', '.join(EVENT_KINDS)}"
            )
        if self.speaker is None and "{speaker}" not in self.pattern:
            raise DataError(f"tier {self.pattern!r}: give a speaker, or put {{speaker}} in the tier name")


@dataclass(frozen=True)
class AnnotatedEvent:
    """One annotation before it becomes an :class:`Event`: tier, times, value and source."""

    tier: str
    start: float
    end: float
    value: str
    source: str


def resolve_tier(tier: str, rules: Sequence[TierRule], speakers: Sequence[str]) -> tuple[str, str] | None:
    """The (speaker, kind) a tier maps to, or None."""
    for rule in rules:
        if rule.speaker is not None and rule.pattern == tier:
            return rule.speaker, rule.kind
        if "{speaker}" in rule.pattern:
            regex = "^" + re.escape(rule.pattern).replace(re.escape("{speaker}"), "(?P<speaker>.+?)") + "$"
            m = re.match(regex, tier)
            if m and m.group("speaker") in speakers:
                return m.group("speaker"), rule.kind
    return None


def _read_eaf(path: Path) -> list[AnnotatedEvent]:
    from pympi import Elan

    try:
        eaf = Elan.Eaf(str(path))
    except Exception as exc:  # pympi raises bare exceptions for malformed XML
        raise DataError(f"{path}: expected an ELAN .eaf file ({type(exc).__name__}: {exc})") from None
    out = []
    for tier in eaf.get_tier_names():
        for k, annotation in enumerate(sorted(eaf.get_annotation_data_for_tier(tier))):
            start_ms, end_ms, value = annotation[0], annotation[1], annotation[2]
            out.append(AnnotatedEvent(tier, start_ms / 1000.0, end_ms / 1000.0, str(value), f"{path}:{tier}#{k + 1}"))
    return out


def _read_textgrid(path: Path) -> list[AnnotatedEvent]:
    from praatio import textgrid

    try:
        grid = textgrid.openTextgrid(str(path), includeEmptyIntervals=False)
    except Exception as exc:  # praatio raises several kinds for malformed files
        raise DataError(f"{path}: expected a Praat TextGrid ({type(exc).__name__}: {exc})") from None
    out = []
    for name in grid.tierNames:
        tier = grid.getTier(name)
        for k, entry in enumerate(tier.entries):
            if len(entry) == 3:  # Interval(start, end, label)
                start, end, label = entry
            else:  # Point(time, label)
                start, label = entry
                end = start
            out.append(AnnotatedEvent(name, float(start), float(end), str(label), f"{path}:{name}#{k + 1}"))
    return out


def read_annotation_file(path: Path) -> list[AnnotatedEvent]:
    """All annotations of an ``.eaf`` or ``.TextGrid`` file, tier by tier."""
    if not path.exists():
        raise DataError(f"{path}: no such annotation file")
    suffix = path.suffix.lower()
    if suffix == ".eaf":
        return _read_eaf(path)
    if suffix == ".textgrid":
        return _read_textgrid(path)
    raise DataError(f"{path}: expected an .eaf or .TextGrid annotation file, found {suffix or 'no suffix'!r}")


def map_annotations(
    annotations: Sequence[AnnotatedEvent], rules: Sequence[TierRule], speakers: Sequence[str], where: Path
) -> tuple[list[tuple[str, str, AnnotatedEvent]], list[Problem]]:
    """(speaker, kind, annotation) for every annotation on a mapped tier; a problem per unmapped tier."""
    mapped: list[tuple[str, str, AnnotatedEvent]] = []
    problems: list[Problem] = []
    unmapped: dict[str, int] = {}
    cache: Mapping[str, tuple[str, str] | None] = {}
    cache = {a.tier: resolve_tier(a.tier, rules, speakers) for a in annotations}
    for a in annotations:
        target = cache[a.tier]
        if target is None:
            unmapped[a.tier] = unmapped.get(a.tier, 0) + 1
        else:
            mapped.append((target[0], target[1], a))
    for tier, count in unmapped.items():
        problems.append(
            Problem(str(where), f"tier {tier!r} maps to no speaker and kind in [tiers]; {count} annotations ignored")
        )
    return mapped, problems
