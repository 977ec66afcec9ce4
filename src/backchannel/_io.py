"""Small file-system helpers shared by the boxes that write artefacts."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["publish"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publish(path: str | os.PathLike[str]) -> None:
    """Give a temporary file (mode 0600) or folder (0700) the permissions a normal one would have.

    ``tempfile.mkstemp`` and ``mkdtemp`` create private entries; an artefact renamed from them
    should be as readable as if it had been written in place (0666 / 0777 less the umask).
    """
    p = Path(path)
    os.chmod(p, (0o777 if p.is_dir() else 0o666) & ~_umask())
