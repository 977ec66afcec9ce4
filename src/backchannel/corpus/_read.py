"""One entry point for every corpus format: ``read_corpus(path, format="auto")``."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from backchannel.corpus._folder import CORPUS_FILE, read_folder_corpus
from backchannel.corpus._iemocap import IemocapConfig, find_iemocap_root, read_iemocap
from backchannel.corpus._model import Corpus
from backchannel.corpus._overlay import overlay_annotations
from backchannel.errors import DataError, ParameterError

__all__ = ["CorpusFormat", "detect_format", "read_corpus"]

CorpusFormat = Literal["auto", "iemocap", "folder"]


def detect_format(path: Path) -> Literal["iemocap", "folder"]:
    """``folder`` when ``path`` holds a corpus.toml, ``iemocap`` when it holds IEMOCAP's sessions."""
    if (path / CORPUS_FILE).is_file():
        return "folder"
    if find_iemocap_root(path) is not None:
        return "iemocap"
    if not path.exists():
        raise DataError(f"{path}: no such corpus folder")
    raise DataError(
        f"{path}: expected a {CORPUS_FILE} (folder format) or IEMOCAP's Session*/dialog folders, found neither"
    )


def read_corpus(
    path: str | Path,
    *,
    format: CorpusFormat = "auto",
    overlay: str | Path | None = None,
    iemocap: IemocapConfig | None = None,
    strict: bool = False,
) -> Corpus:
    """Read a corpus; problems are collected (``corpus.all_problems()``), or raised with ``strict``.

    Parameters
    ----------
    format : {"auto", "iemocap", "folder"}
    overlay : path, optional
        A folder of per-dialog user annotations laid over the corpus (see :func:`overlay_annotations`).
    strict : bool
        Turn the first problem of any kind into a :class:`DataError`.
    """
    base = Path(path)
    kind = detect_format(base) if format == "auto" else format
    if kind == "folder":
        corpus = read_folder_corpus(base)
    elif kind == "iemocap":
        corpus = read_iemocap(base, config=iemocap)
    else:
        raise ParameterError(f"format={format!r} must be auto, iemocap or folder")
    if overlay is not None:
        corpus = overlay_annotations(corpus, overlay)
    if strict:
        problems = corpus.all_problems()
        if problems:
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            raise DataError(f"{problems[0]}{more}")
    return corpus
