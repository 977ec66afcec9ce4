"""Small file-system helpers shared by the boxes that write artefacts."""

from __future__ import annotations

import os
import struct
from pathlib import Path

from backchannel.errors import DataError

__all__ = ["check_wav_complete", "publish"]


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


def check_wav_complete(path: Path) -> None:
    """A WAV whose data chunk declares more bytes than the file holds is truncated.

    libsndfile reads such a file without complaint and returns fewer samples, which would silently
    shorten a dialog; here it is an error. Streamed WAVs (declared size 0 or 0xFFFFFFFF) pass.
    """
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return
        offset = 12
        while offset + 8 <= size:
            f.seek(offset)
            chunk_id, chunk_size = struct.unpack("<4sI", f.read(8))
            if chunk_id == b"data":
                available = size - offset - 8
                if chunk_size not in (0, 0xFFFFFFFF) and chunk_size > available:
                    raise DataError(
                        f"{path}: truncated WAV: the header declares {chunk_size} bytes of samples, "
                        f"the file holds {available}"
                    )
                return
            offset += 8 + chunk_size + (chunk_size & 1)
