"""What a folder holds, byte for byte: to check that a refused command changed nothing."""

from __future__ import annotations

import hashlib
from pathlib import Path


def snapshot(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` (folders as ``/``), symlinks not followed."""
    found: dict[str, str] = {}
    if not root.exists():
        return found
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    for path in sorted(root.rglob("*")):
        rel = str(path.relative_to(root))
        found[rel] = "/" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return found
