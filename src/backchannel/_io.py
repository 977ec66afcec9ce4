"""Small file-system helpers shared by the boxes that write artefacts.

Every artefact the package writes goes through one writer (:func:`atomic_path` and the helpers built
on it): a temporary file in the target's folder (a unique name, ``.NAME.XXXXXXXX.tmp``), written,
flushed to disk, given the permissions the umask says, renamed over the target, and the folder's
entry flushed too. A reader (or a process resuming after ``kill -9``) sees the old file or the new
one, never a partial one; an exception removes the temporary. Folders written whole (a dialog of a
corpus, a training checkpoint) have the same in :func:`atomic_folder`.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import struct
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, TextIO

from backchannel.errors import DataError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "TEMPORARY_SUFFIX",
    "atomic_binary",
    "atomic_folder",
    "atomic_path",
    "atomic_savefig",
    "atomic_text",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_wav_complete",
    "is_temporary",
    "previous_folder",
    "publish",
    "remove_temporaries",
]

TEMPORARY_SUFFIX = ".tmp"
"""how the name of every temporary the writers make ends (they all start with a dot)"""

_ASIDE_SUFFIX = ".old"
"""a folder being replaced by :func:`atomic_folder` is moved aside to ``.NAME.old`` for a moment"""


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


def is_temporary(name: str) -> bool:
    """Whether an entry's name is one of the writers' temporaries (left behind only by a killed process)."""
    return name.startswith(".") and name.endswith((TEMPORARY_SUFFIX, _ASIDE_SUFFIX))


def remove_temporaries(folder: str | os.PathLike[str]) -> None:
    """Delete the temporaries a killed writer left in ``folder`` (its own entries only, not below).

    Only a process that resumes the folder's only writer may call it: a live writer's temporary
    looks the same.
    """
    root = Path(folder)
    if not root.is_dir():
        return
    for entry in sorted(root.iterdir()):
        if not is_temporary(entry.name):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDWR)  # writable: Windows' _commit refuses a read-only descriptor
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(path: Path) -> None:
    """Flush a folder's entries (a rename in it) to disk, where the platform can (POSIX; not Windows)."""
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse to fsync a folder; the rename itself is still atomic
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike[str]) -> Iterator[Path]:
    """The path of an empty temporary file beside ``target``; once the block ends it replaces ``target``.

    For writers that want a path (``safetensors``, ``h5py``, a NumPy memory map filled in place):
    write the temporary inside the block and close it. On leaving the block the temporary is flushed
    to disk (fsync), given the umask's permissions, renamed over ``target`` (atomically: a reader
    sees the old file or the new one) and the rename flushed; if the block raises, the temporary is
    removed and ``target`` is left as it was. The temporary's name ends in ``.tmp``, not in the
    target's suffix: a writer that chooses a format by suffix must be told the format.
    """
    dest = Path(target)
    fd, name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=TEMPORARY_SUFFIX, dir=dest.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        _fsync_file(tmp)
        publish(tmp)
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(dest.parent)


def atomic_write(target: str | os.PathLike[str], write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary path and put the result at ``target`` atomically (:func:`atomic_path`)."""
    with atomic_path(target) as tmp:
        write(tmp)
    return Path(target)


@contextlib.contextmanager
def atomic_binary(target: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """A binary file open for writing whose content replaces ``target`` atomically when the block ends.

    ``np.save`` and ``np.savez`` given a file object write exactly what they would to ``target``
    (given a name they would append ``.npy`` / ``.npz`` to the temporary's).
    """
    with atomic_path(target) as tmp, tmp.open("wb") as f:
        yield f


@contextlib.contextmanager
def atomic_text(target: str | os.PathLike[str]) -> Iterator[TextIO]:
    """A UTF-8 text file open for writing whose content replaces ``target`` atomically when the block ends.

    Newlines are written as given (no translation, as the ``csv`` module wants): an artefact has the
    same bytes on every platform.
    """
    with atomic_path(target) as tmp, tmp.open("w", encoding="utf-8", newline="") as f:
        yield f


def atomic_write_text(target: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``target`` atomically."""
    with atomic_text(target) as f:
        f.write(text)
    return Path(target)


def atomic_write_bytes(target: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``target`` atomically."""
    with atomic_binary(target) as f:
        f.write(data)
    return Path(target)


def atomic_savefig(fig: Figure, target: str | os.PathLike[str], **options: Any) -> Path:
    """``fig.savefig(target, **options)``, atomically: a figure is never seen half drawn.

    The format is the target's suffix (``.png``, ``.pdf``, ``.svg``), as ``savefig`` would choose it,
    unless ``format`` is given.
    """
    dest = Path(target)
    options.setdefault("format", dest.suffix[1:].lower() or None)
    with atomic_binary(dest) as f:
        fig.savefig(f, **options)
    return dest


@contextlib.contextmanager
def atomic_folder(target: str | os.PathLike[str]) -> Iterator[Path]:
    """An empty temporary folder beside ``target``; once the block ends it becomes ``target``, whole.

    Its files are flushed to disk and it gets the umask's permissions before the rename. A folder
    already at ``target`` is moved aside (``.NAME.old``) and then deleted, so at every moment the
    old folder or the new one is complete on disk; :func:`previous_folder` finds an old one that a
    kill left aside. If the block raises, the temporary folder is removed and ``target`` is untouched.
    """
    dest = Path(target)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=TEMPORARY_SUFFIX, dir=dest.parent))
    aside = previous_folder(dest)
    try:
        yield tmp
        for sub, _, files in os.walk(tmp):
            for name in files:
                _fsync_file(Path(sub) / name)
        _fsync_folder(tmp)
        publish(tmp)
        if dest.exists():
            if aside.exists():  # left by a writer killed after its rename, before its clean-up
                shutil.rmtree(aside)
            os.replace(dest, aside)
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_folder(dest.parent)
    shutil.rmtree(aside, ignore_errors=True)


def previous_folder(target: str | os.PathLike[str]) -> Path:
    """Where :func:`atomic_folder` puts the folder it replaces while it renames the new one in.

    After a kill between its two renames, the old folder is there and none at ``target``.
    """
    dest = Path(target)
    return dest.with_name(f".{dest.name}{_ASIDE_SUFFIX}")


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
