"""Paths read from source files and the files they name: inside a root, and only regular files (untrusted input).

Two rules, written here once for every reader (JSON, pickles, arrays, images, zips, tars, videos, shards and
manifests):
- a file under a root (the conversion's ROOT, a dataset folder) is opened only where it really is inside that root:
  a symbolic link out of it, at the file or at any folder on the way, is refused (`confined` sets the ROOT of the
  conversion running in this process; readers may also name their root);
- only a regular file is opened: a FIFO, a socket, a device or a folder is refused before any byte is read, and
  opened with O_NONBLOCK so that looking at a FIFO cannot hang.
"""

from __future__ import annotations

import io
import os
import stat
from contextlib import contextmanager
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import BinaryIO, Iterator

from handdata.io.errors import HanddataError

_confined: tuple[str, str] | None = None  # (absolute, real) ROOT of the conversion running in this process


@contextmanager
def confined(root: str | Path | None) -> Iterator[None]:
    """Inside the block, every file a reader of handdata.io opens under `root` must resolve inside it (one
    conversion's discovery or unit runs at a time per process, as provenance.recording)."""
    global _confined
    previous = _confined
    _confined = None if root is None else (os.path.abspath(root), os.path.realpath(root))
    try:
        yield
    finally:
        _confined = previous


def inside(root: Path, rel: str, named_in: str | Path | None, item: object = None) -> Path:
    """`root / rel` for a relative path that stays inside `root` (no `..`, not absolute, no drive); otherwise a
    HanddataError naming the file the path was read from (`named_in`)."""
    if not isinstance(rel, str) or not rel:
        raise HanddataError(named_in, item, f"expected a relative file path, got {rel!r}")
    rel = str(rel)  # a numpy string prints as np.str_(...)
    posix = PurePosixPath(rel.replace("\\", "/"))
    if posix.is_absolute() or PureWindowsPath(rel).drive or ".." in posix.parts or "\x00" in rel:
        raise HanddataError(named_in, item, f"path {rel!r} leaves the dataset root (absolute, or with '..')")
    return Path(root) / posix


def _under(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def real_path(path: str | Path, root: str | Path | None = None, item: object = None) -> Path:
    """Where `path` really is. A path under `root` (by default the ROOT `confined` set, for the paths under it)
    must resolve inside it: a symbolic link out of it, at the file or at a folder on the way, is a HanddataError
    naming the path. Other paths (files the user named elsewhere) are returned as they are."""
    return _resolve(path, root, item)[0]


def _resolve(path: str | Path, root: str | Path | None, item: object) -> tuple[Path, bool]:
    """(real_path, whether it was resolved inside a root)."""
    absolute = os.path.abspath(path)
    if root is not None:
        bounds = (os.path.abspath(root), os.path.realpath(root))
    elif _confined is not None and (_under(absolute, _confined[0]) or _under(absolute, _confined[1])):
        bounds = _confined
    else:
        return Path(path), False
    real = os.path.realpath(absolute)
    if not _under(real, bounds[1]):
        raise HanddataError(path, item, f"resolves to {real}, outside the folder {root if root is not None else bounds[0]} "
                            "(a symbolic link?): not read")
    return Path(real), True


def _refuse(path: str | Path, mode: int, item: object) -> None:
    if stat.S_ISDIR(mode):
        raise HanddataError(path, item, "is a folder, expected a file")
    if not stat.S_ISREG(mode):
        raise HanddataError(path, item, "is not a regular file (a FIFO, a socket or a device): not read")


def _open_fd(path: str | Path, root: str | Path | None, item: object) -> tuple[int, Path]:
    real, resolved = _resolve(path, root, item)
    flags = os.O_RDONLY | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)
    if resolved:  # no link is left on the way: one appearing now is not followed
        flags |= getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(real, flags)
    try:
        _refuse(path, os.fstat(fd).st_mode, item)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd, real


def open_regular(path: str | Path, root: str | Path | None = None, item: object = None) -> BinaryIO:
    """`path` opened for reading (buffered, binary) when it is a regular file inside its root (`real_path`);
    a FIFO, a device or a folder is a HanddataError, never read (opened without blocking, checked on the open
    descriptor). A missing or unreadable file raises OSError, for the caller to name what it expected."""
    return os.fdopen(_open_fd(path, root, item)[0], "rb")


def regular_file(path: str | Path, root: str | Path | None = None, item: object = None) -> Path:
    """The real path of `path` checked as `open_regular` checks it, for a library that opens files by name
    (pyarrow, OpenCV): a FIFO, a device, a folder or a link out of its root is a HanddataError; a missing file
    raises FileNotFoundError."""
    fd, real = _open_fd(path, root, item)
    os.close(fd)
    return real


def stat_regular(path: str | Path, root: str | Path | None = None, item: object = None) -> os.stat_result:
    """The stat of `path` checked as `open_regular` checks it, without opening it (OSError when it is missing)."""
    st = os.stat(real_path(path, root, item))
    _refuse(path, st.st_mode, item)
    return st


def open_text(path: str | Path, root: str | Path | None = None, item: object = None) -> io.TextIOWrapper:
    """A regular file (`open_regular`) as UTF-8 text, newlines left as they are (for the csv module)."""
    return io.TextIOWrapper(open_regular(path, root, item), encoding="utf-8", newline="")


def read_regular(path: str | Path, root: str | Path | None = None, item: object = None) -> bytes:
    """The bytes of a regular file (`open_regular`)."""
    with open_regular(path, root, item) as f:
        return f.read()


def read_under(root: Path, rel: str, named_in: str | Path | None, item: object = None) -> bytes:
    """The bytes of the file `rel` names under `root` (a reference-mode image): the path must stay inside `root`
    as written (`inside`) and once resolved (`open_regular`); an unreadable file is a HanddataError naming it."""
    path = inside(root, rel, named_in, item)
    try:
        return read_regular(path, root, item)
    except OSError as exc:
        raise HanddataError(path, item, f"referenced file is not readable ({exc.strerror or exc})") from None


def locate(root: Path, marker: str, down: int = 3, up: int = 2, budget: int = 5000) -> Path | None:
    """A folder near `root` that holds `marker` (a relative path): root's parents up to `up` levels, then its
    subfolders breadth first up to `down` levels (at most `budget` folders looked at); None when there is none.
    For the error that says where ROOT should have pointed."""
    root = Path(root)
    for parent in list(root.parents)[:up]:
        if (parent / marker).exists():
            return parent
    frontier, seen = [root], 0
    for _ in range(down):
        nxt = []
        for folder in frontier:
            try:
                children = sorted(p for p in folder.iterdir() if p.is_dir() and not p.is_symlink())
            except OSError:
                continue
            for child in children:
                seen += 1
                if (child / marker).exists():
                    return child
                if seen >= budget:
                    return None
                nxt.append(child)
        frontier = nxt
    return None
