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

import csv
import errno
import io
import os
import stat
from contextlib import contextmanager
from pathlib import Path, PureWindowsPath
from typing import BinaryIO, Iterator

from handdata.io.errors import HanddataError

class _Root:
    """A root folder, and the real places of the folders under it that files were looked up in (a conversion reads
    thousands of files from a few folders: each file then costs one system call, not one per path component)."""

    FOLDERS = 4096  # folders remembered

    def __init__(self, root: str | Path):
        self.shown, self.absolute, self.real = root, os.path.abspath(root), os.path.realpath(root)
        self.prefixes = tuple(p.rstrip(os.sep) + os.sep for p in (self.absolute, self.real))
        self.folders: dict[str, str] = {}

    def holds(self, written: str) -> bool:
        """Whether a path (absolute, as written: before `..` is resolved) names a place under this root."""
        if written.startswith(self.prefixes) or written in (self.absolute, self.real):
            return True
        return ".." in written and os.path.normpath(written).startswith(self.prefixes)

    def resolve(self, written: str, path: str | Path, item: object, last: bool = True) -> str:
        """The real path of `written`, refused (HanddataError naming `path`) when it leaves the root. `last` False:
        its last component is left as it is (the caller opens it without following a link, and resolves it with
        `inside` only if it is one)."""
        folder, name = os.path.split(written)
        if ".." in written.split(os.sep) or not name:
            return self.inside(os.path.realpath(written), path, item)
        real_folder = self.folders.get(folder)
        if real_folder is None:
            real_folder = os.path.realpath(folder)
            if len(self.folders) < self.FOLDERS:
                self.folders[folder] = real_folder
        real = self.inside(os.path.join(real_folder, name), path, item)
        return self.inside(os.path.realpath(real), path, item) if last and os.path.islink(real) else real

    def inside(self, real: str, path: str | Path, item: object) -> str:
        if not _under(real, self.real):
            raise HanddataError(path, item, f"resolves to {real}, outside the folder {self.shown} (a symbolic link?): "
                                "not read")
        return real


_confined: _Root | None = None  # the ROOT of the conversion running in this process


@contextmanager
def confined(root: str | Path | None) -> Iterator[None]:
    """Inside the block, every file a reader of handdata.io opens under `root` must resolve inside it (one
    conversion's discovery or unit runs at a time per process, as provenance.recording)."""
    global _confined
    previous = _confined
    _confined = None if root is None else _Root(root)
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
    posix = rel.replace("\\", "/")
    # by string (a conversion checks thousands): absolute, '..' as a component, a NUL, or a drive (only with ':')
    if posix.startswith("/") or ".." in posix.split("/") or "\x00" in rel or (":" in rel and PureWindowsPath(rel).drive):
        raise HanddataError(named_in, item, f"path {rel!r} leaves the dataset root (absolute, or with '..')")
    return Path(root) / posix


def _under(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def real_path(path: str | Path, root: str | Path | None = None, item: object = None) -> Path:
    """Where `path` really is. A path under `root` (by default the ROOT `confined` set, for the paths under it)
    must resolve inside it: a symbolic link out of it, at the file or at a folder on the way, is a HanddataError
    naming the path. Other paths (files the user named elsewhere) are returned as they are."""
    return Path(_resolve(path, root, item)[0])


def _bounds(path: str | Path, root: str | Path | None) -> tuple[str, _Root | None]:
    """(the path made absolute as written, the root it must stay in or None)."""
    written = os.fspath(path)
    written = written if os.path.isabs(written) else os.path.join(os.getcwd(), written)
    bounds = _Root(root) if root is not None else _confined
    return written, bounds if bounds is not None and (root is not None or bounds.holds(written)) else None


def _resolve(path: str | Path, root: str | Path | None, item: object) -> tuple[str, bool]:
    """(real_path, whether it was resolved inside a root)."""
    written, bounds = _bounds(path, root)
    return (written, False) if bounds is None else (bounds.resolve(written, path, item), True)


def _refuse(path: str | Path, mode: int, item: object) -> None:
    if stat.S_ISDIR(mode):
        raise HanddataError(path, item, "is a folder, expected a file")
    if not stat.S_ISREG(mode):
        raise HanddataError(path, item, "is not a regular file (a FIFO, a socket or a device): not read")


def _open_fd(path: str | Path, root: str | Path | None, item: object) -> tuple[int, str]:
    written, bounds = _bounds(path, root)
    flags = os.O_RDONLY | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)
    if bounds is None:
        real = written
        fd = os.open(real, flags)
    else:  # the folders resolved inside the root, the file opened without following a link (one system call)
        real = bounds.resolve(written, path, item, last=False)
        try:
            fd = os.open(real, flags | getattr(os, "O_NOFOLLOW", 0))
        except OSError as exc:
            if exc.errno != errno.ELOOP:
                raise
            real = bounds.inside(os.path.realpath(real), path, item)  # a link at the file: where it leads
            fd = os.open(real, flags | getattr(os, "O_NOFOLLOW", 0))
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
    return Path(real)


def stat_regular(path: str | Path, root: str | Path | None = None, item: object = None) -> os.stat_result:
    """The stat of `path` checked as `open_regular` checks it, without opening it (OSError when it is missing)."""
    written, bounds = _bounds(path, root)
    if bounds is None:
        st = os.stat(written)
    else:
        real = bounds.resolve(written, path, item, last=False)
        st = os.lstat(real)
        if stat.S_ISLNK(st.st_mode):  # a link at the file: where it leads, inside the root
            st = os.stat(bounds.inside(os.path.realpath(real), path, item))
    _refuse(path, st.st_mode, item)
    return st


def open_text(path: str | Path, root: str | Path | None = None, item: object = None) -> io.TextIOWrapper:
    """A regular file (`open_regular`) as UTF-8 text, newlines left as they are (for the csv module)."""
    return io.TextIOWrapper(open_regular(path, root, item), encoding="utf-8", newline="")


@contextmanager
def open_csv(path: str | Path, what: str) -> Iterator[io.TextIOWrapper]:
    """`open_text(path)` for the csv module; what opening or reading it raises inside the block (missing, not
    UTF-8, unreadable, csv.Error) becomes one HanddataError naming the file; `what` names it in the missing case
    (e.g. "file (--frames)")."""
    try:
        with open_text(path) as f:
            yield f
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    except UnicodeDecodeError as exc:
        raise HanddataError(path, None, f"not UTF-8 text (byte {exc.start})") from None
    except (OSError, csv.Error) as exc:
        raise HanddataError(path, None, f"unreadable CSV ({exc})") from None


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
