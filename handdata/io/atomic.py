"""Writing a local file so that nothing half-written is ever seen and nothing but the file is changed.

`write_atomic(path, data)` writes into a new temporary file beside `path` (a random name, created with O_EXCL and
O_NOFOLLOW: a planted file or link there makes it fail, never followed), syncs it, and renames it over `path`.
A `path` that exists as anything but a regular file (a symlink, a FIFO, a device, a folder) is refused: the
command never replaces a node it did not make. Every local file handdata writes goes through here.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import stat
from pathlib import Path
from typing import BinaryIO, Callable

from handdata.io.errors import HanddataError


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


def write_atomic(path: str | Path, data: bytes | str | Callable[[BinaryIO], None], mode: int = 0o644) -> Path:
    """Write bytes (or text, or what `data(file)` writes) to `path` atomically; returns `path`."""
    path = Path(path)
    check_target(path)
    if not path.parent.is_dir():
        raise HanddataError(path, None, "its folder does not exist" if not path.parent.exists()
                            else "its folder is not a folder")
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
    except OSError as exc:
        raise HanddataError(path.parent, None, f"cannot create a file here ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def json_bytes(value, indent: int | None = 1) -> bytes:
    """handdata's JSON files: `indent` 1, keys in the order given, no NaN (not JSON), a newline at the end."""
    return (json.dumps(value, indent=indent, allow_nan=False, default=_plain) + "\n").encode()


def write_json_atomic(path: str | Path, value, indent: int | None = 1) -> Path:
    return write_atomic(path, json_bytes(value, indent))


def file_digest(path: str | Path, algorithm: str = "sha256") -> str:
    """The hex digest of a file's bytes (SHA-256: the checksum every manifest records; `algorithm` another
    hashlib name, e.g. a release's md5)."""
    with open(path, "rb") as f:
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
