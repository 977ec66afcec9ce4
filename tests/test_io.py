"""The one atomic writer: the old file or the new one, never a partial one; nothing left on failure."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from backchannel._io import (
    atomic_binary,
    atomic_folder,
    atomic_path,
    atomic_savefig,
    atomic_text,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    previous_folder,
    remove_temporaries,
)


class Boom(Exception):
    pass


@pytest.fixture
def umask() -> Iterator[None]:
    """Restore the process's umask whatever a test sets."""
    mask = os.umask(0o022)
    os.umask(mask)
    yield
    os.umask(mask)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_the_new_content_replaces_the_old_by_a_rename(tmp_path: Path) -> None:
    """During the write the target still holds the old bytes; after it, a reader that opened the old
    file still reads the old bytes (the new file was renamed over it, not written into it)."""
    target = tmp_path / "a.json"
    target.write_bytes(b"old content, longer than the new one\n")
    seen: list[bytes] = []
    with target.open("rb") as reader:

        def write(tmp: Path) -> None:
            tmp.write_bytes(b"new\n")
            seen.append(target.read_bytes())

        assert atomic_write(target, write) == target
        assert reader.read() == b"old content, longer than the new one\n"
    assert seen == [b"old content, longer than the new one\n"]
    assert target.read_bytes() == b"new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


@pytest.mark.parametrize("how", ["path", "binary", "text", "savefig"])
def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path, how: str) -> None:
    target = tmp_path / "out.png"
    target.write_bytes(b"old")

    def fail(*_: object, **__: object) -> None:
        raise Boom

    with pytest.raises(Boom):
        if how == "path":
            atomic_write(target, lambda tmp: (tmp.write_bytes(b"half"), fail()))
        elif how == "binary":
            with atomic_binary(target) as f:
                f.write(b"half")
                fail()
        elif how == "text":
            with atomic_text(target) as t:
                t.write("half")
                fail()
        else:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
            from matplotlib.artist import Artist

            class Failing(Artist):
                def draw(self, renderer: object) -> None:
                    raise Boom

            fig = plt.figure()
            fig.add_artist(Failing())
            try:
                atomic_savefig(fig, target, dpi=10)
            finally:
                plt.close(fig)
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]


def test_a_new_file_appears_only_when_complete(tmp_path: Path) -> None:
    target = tmp_path / "new.bin"
    with atomic_binary(target) as f:
        f.write(b"abc")
        f.flush()
        assert not target.exists()
    assert target.read_bytes() == b"abc"
    with pytest.raises(Boom), atomic_path(tmp_path / "never.bin") as tmp:
        tmp.write_bytes(b"x")
        raise Boom
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.bin"]


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077], ids=["022", "027", "077"])
def test_permissions_follow_the_umask(tmp_path: Path, umask: None, mask: int) -> None:
    """Not mkstemp's private 0600 / mkdtemp's 0700: what a file written in place would get."""
    os.umask(mask)
    written = [
        atomic_write_bytes(tmp_path / "b.bin", b"1"),
        atomic_write_text(tmp_path / "t.txt", "1"),
        atomic_write(tmp_path / "p.bin", lambda tmp: tmp.write_bytes(b"1")),
    ]
    with atomic_folder(tmp_path / "folder") as tmp:
        (tmp / "inside.txt").write_text("1")
    for path in written:
        assert _mode(path) == 0o666 & ~mask, path
    assert _mode(tmp_path / "folder") == 0o777 & ~mask


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names open files through /proc (Linux)")
def test_every_write_reaches_the_disk_before_the_rename(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """fsync of the file (while it has its temporary name), then of the folder after the rename."""
    synced: list[str] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        synced.append("folder" if stat.S_ISDIR(os.fstat(fd).st_mode) else os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    target = tmp_path / "x.txt"
    with atomic_text(target) as f:
        f.write("x")
        assert synced == []
    assert len(synced) == 2 and synced[1] == "folder", synced
    assert Path(synced[0]).parent == tmp_path and Path(synced[0]).name.startswith(".x.txt.")
    assert synced[0].endswith(".tmp")


def test_text_is_utf8_with_newlines_as_given(tmp_path: Path) -> None:
    atomic_write_text(tmp_path / "t.md", "héllo\nwörld\r\n")
    assert (tmp_path / "t.md").read_bytes() == "héllo\nwörld\r\n".encode()


def test_numpy_writes_exactly_the_target(tmp_path: Path) -> None:
    """np.save / np.savez given a name would append .npy / .npz; through the file object they do not."""
    values = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.save(tmp_path / "direct.npy", values)
    with atomic_binary(tmp_path / "via.npy") as f:
        np.save(f, values)
    np.savez(tmp_path / "direct.npz", a=values)
    with atomic_binary(tmp_path / "via.npz") as f:
        np.savez(f, a=values)
    assert (tmp_path / "via.npy").read_bytes() == (tmp_path / "direct.npy").read_bytes()
    with np.load(tmp_path / "via.npz") as data:
        np.testing.assert_array_equal(data["a"], values)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["direct.npy", "direct.npz", "via.npy", "via.npz"]


def test_savefig_writes_what_savefig_would(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [1, 0])
    fig.savefig(tmp_path / "direct.png", dpi=50, bbox_inches="tight")
    atomic_savefig(fig, tmp_path / "via.png", dpi=50, bbox_inches="tight")
    atomic_savefig(fig, tmp_path / "via.svg")
    plt.close(fig)
    assert (tmp_path / "via.png").read_bytes() == (tmp_path / "direct.png").read_bytes()
    assert (tmp_path / "via.svg").read_bytes().lstrip().startswith(b"<?xml")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["direct.png", "via.png", "via.svg"]


def test_a_folder_is_replaced_whole(tmp_path: Path) -> None:
    target = tmp_path / "checkpoint"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(Boom), atomic_folder(target) as tmp:
        (tmp / "new.txt").write_text("half")
        raise Boom
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]
    assert sorted(p.name for p in target.iterdir()) == ["old.txt"]
    previous_folder(target).mkdir()  # left by a writer killed after its rename, before its clean-up
    (previous_folder(target) / "older.txt").write_text("older")
    with atomic_folder(target) as tmp:
        (tmp / "new.txt").write_text("new")
        assert sorted(p.name for p in target.iterdir()) == ["old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]
    assert sorted(p.name for p in target.iterdir()) == ["new.txt"]
    assert (target / "new.txt").read_text() == "new"


def test_remove_temporaries_removes_only_temporaries(tmp_path: Path) -> None:
    (tmp_path / ".a.json.x1y2.tmp").write_text("")
    (tmp_path / ".checkpoint.z3.tmp").mkdir()
    (tmp_path / ".checkpoint.old").mkdir()
    for keep in ("a.json", ".hidden", "notes.tmp", ".config.toml"):
        (tmp_path / keep).write_text("")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".b.tmp").write_text("")  # one folder only, not below
    remove_temporaries(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".config.toml", ".hidden", "a.json", "notes.tmp", "sub"]
    assert (tmp_path / "sub" / ".b.tmp").exists()
