"""Writing a local file so that nothing half-written is ever seen and nothing but the file is changed.

`write_atomic(path, data)` writes into a new temporary file beside `path` (a random name, created with O_EXCL and
O_NOFOLLOW: a planted file or link there makes it fail, never followed), syncs it, and renames it over `path`.
A `path` that exists as anything but a regular file (a symlink, a FIFO, a device, a folder) is refused: the
command never replaces a node it did not make. Every local file handdata writes goes through here.

The output rule of every command that writes files it was given (eval --json, submit, overlap --out, preview,
audit --report, export-images), written here once: `check_output` before the work (no link, no node, no file on
the way: exit 2, nothing written), `check_owned` for the files it writes beside it (replaced only when the
command wrote them), `output_folder` for a folder it fills, and `replacing` for the files at the end, all at once:
a full disk is an EnvironmentFailure (exit 2, one line) and leaves no file half-written or replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Callable, Iterator, Mapping, Union

from handdata.io.errors import EnvironmentFailure, HanddataError
from handdata.io.paths import open_regular


_TEMPORARY = re.compile(r"\..+\.[0-9a-f]{12}\.tmp")  # a temporary file of `replacing` (left by a killed run)


def check_target(path: Path) -> None:
    """HanddataError when `path` exists and is not a regular file (it would be replaced or written through)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as exc:
        raise HanddataError(path, None, f"cannot be written ({exc.strerror})") from None
    if stat.S_ISLNK(st.st_mode):
        raise HanddataError(path, None, "is a symbolic link: not written through; give the real path")
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file (a FIFO, a socket or a device)"
        raise HanddataError(path, None, f"is {kind}: not replaced; give a file path")


def check_output(path: str | Path, parents: bool = True) -> Path:
    """An output file a command was given, looked at before the work: not a link or another kind of node
    (check_target) and nothing but folders on the way to it (a regular file there is a HanddataError); without
    `parents` (the command makes no folder), its folder must be there."""
    path = Path(path)
    _check_folders(path.parent)
    check_target(path)
    if not parents and not path.parent.is_dir():
        raise HanddataError(path, None, "its folder does not exist")
    return path


def check_owned(path: str | Path, is_ours: Callable[[Path], bool], what: str) -> Path:
    """A file a command writes beside what it was given (a preview's JSON, a report's files): absent, or one this
    command wrote before (`is_ours(path)`), else a HanddataError: a file the user did not name is never replaced."""
    path = check_output(path)
    if os.path.lexists(path) and not is_ours(path):
        raise HanddataError(path, None, f"exists and is not {what}: not replaced (move it, or give another output)")
    return path


def _check_folders(folder: Path) -> None:
    for place in [folder, *folder.parents]:
        try:
            st = os.stat(place)  # a folder the user names may be a link to one
        except (FileNotFoundError, NotADirectoryError):
            continue  # made when the output is written (or a file further up is named below)
        except OSError as exc:
            raise HanddataError(place, None, f"cannot be looked at ({exc.strerror})") from None
        if not stat.S_ISDIR(st.st_mode):
            raise HanddataError(place, None, "is a file, not a folder: no output can go under it")
        return


def make_folder(folder: str | Path) -> Path:
    """An output folder, made with its parents where missing; a file on the way, or a folder that cannot be made
    (permission, a read-only or full disk), is a HanddataError naming it."""
    _make_folders(Path(folder))
    return Path(folder)


def _make_folders(folder: Path) -> list[Path]:
    """make_folder, returning the folders it made (outermost first)."""
    _check_folders(folder)
    missing = [place for place in [folder, *folder.parents] if not place.exists()][::-1]
    made = []
    try:
        for place in missing:
            place.mkdir(exist_ok=True)
            made.append(place)
    except OSError as exc:
        _remove_empty(made)
        raise EnvironmentFailure(exc.filename or folder, None, f"cannot create the folder ({exc.strerror})") from None
    return made


def _remove_empty(folders: list[Path]) -> None:
    for place in reversed(folders):
        try:
            place.rmdir()
        except OSError:
            pass


Data = Union[bytes, str, Callable[[BinaryIO], None]]  # what a file is written from: bytes, text, or a writer


def output_folder(folder: str | Path, earlier: Callable[[Path], set[str] | None], what: str) -> Path:
    """A folder a command fills, looked at before the work: new or empty, or holding only an earlier output of the
    same command (`earlier(folder)`: the names that output has, or None when the folder holds none); otherwise a
    HanddataError and nothing changed. Old and new outputs are never mixed, and no file of the user's replaced."""
    folder = Path(folder)
    _check_folders(folder)
    if not folder.exists():
        return folder
    present = {p.name for p in folder.iterdir() if not _TEMPORARY.fullmatch(p.name)}
    if not present:
        return folder
    ours = earlier(folder)
    if ours is not None and present <= ours:
        return folder
    shown = ", ".join(sorted(present)[:3]) + (" ..." if len(present) > 3 else "")
    raise HanddataError(folder, None, f"is not empty and not {what} (holds {shown}); give an empty or new folder "
                        "(nothing here was changed)")


@contextmanager
def replacing(files: Mapping[str | Path, Data], mode: int = 0o644, parents: bool = False) -> Iterator[None]:
    """Several files written as one: on entry each is written to a new temporary file beside it and synced; when
    the block ends without an error they are renamed into place, otherwise removed. A write that fails (a full
    disk) or an error in the block leaves every one of them as it was. `parents`: make missing folders."""
    temps: dict[Path, Path] = {}
    made: list[Path] = []  # folders made for the files: removed again if they are not written
    try:
        for path, data in files.items():
            path = Path(path)
            check_target(path)
            if parents:
                made += _make_folders(path.parent)
            elif not path.parent.is_dir():
                raise HanddataError(path, None, "its folder does not exist" if not path.parent.exists()
                                    else "its folder is not a folder")
            temps[path] = _temporary(path, data, mode)
        yield
        for path in list(temps):
            try:
                os.replace(temps[path], path)
            except OSError as exc:
                raise EnvironmentFailure(path, None, f"cannot be replaced ({exc.strerror})") from None
            del temps[path]
        made = []
    finally:
        for tmp in temps.values():
            try:
                os.unlink(tmp)
            except OSError:
                pass
        _remove_empty(made)


def _temporary(path: Path, data: Data, mode: int) -> Path:
    """`data` written and synced into a new file beside `path`; an OSError while writing (a full disk, a quota)
    is an EnvironmentFailure naming `path`, and the temporary file is removed."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")  # _TEMPORARY
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
    except OSError as exc:
        raise EnvironmentFailure(path.parent, None, f"cannot create a file here ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise EnvironmentFailure(path, None, f"cannot write ({exc.strerror or exc}): nothing was replaced; "
                                     "free the space (or fix the folder) and run the command again") from None
        raise
    return tmp


def write_atomic(path: str | Path, data: Data, mode: int = 0o644, parents: bool = False) -> Path:
    """Write bytes (or text, or what `data(file)` writes) to `path` atomically (`replacing`); returns `path`."""
    with replacing({path: data}, mode, parents):
        pass
    return Path(path)


def json_bytes(value, indent: int | None = 1) -> bytes:
    """handdata's JSON files: `indent` 1, keys in the order given, no NaN (not JSON), a newline at the end."""
    return (json.dumps(value, indent=indent, allow_nan=False, default=_plain) + "\n").encode()


def write_json_atomic(path: str | Path, value, indent: int | None = 1) -> Path:
    return write_atomic(path, json_bytes(value, indent))


def file_digest(path: str | Path, algorithm: str = "sha256") -> str:
    """The hex digest of a regular file's bytes (SHA-256: the checksum every manifest records; `algorithm` another
    hashlib name, e.g. a release's md5). A FIFO or a device is a HanddataError, never read (io.paths.open_regular);
    a link out of the ROOT being converted is refused."""
    with open_regular(path) as f:
        return stream_digest(f, algorithm)


def stream_digest(f, algorithm: str = "sha256", chunk: int = 8 << 20) -> str:
    """The hex digest of what a binary file object (a local file, a pyarrow.fs stream) reads to its end, in chunks
    (hashlib.file_digest is Python 3.11+)."""
    digest = hashlib.new(algorithm)
    while True:
        data = f.read(chunk)
        if not data:
            return digest.hexdigest()
        digest.update(data)


def _plain(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value).__name__}")
