"""Webdataset tar shards, written with `tarfile`'s headers: deterministic bytes, atomic placement.

A sample is consecutive members sharing a key (`KEY.jpg`, `KEY.data.pyd`): webdataset groups members by the part
of the name before its first dot, so keys hold no dot. Every header has mtime 0, uid/gid 0, no user or group
name and mode 0644 (the same inputs give the same bytes); the archive ends as `tarfile` ends one (two zero blocks,
padded to a 10240-byte record). Members are written straight from the caller's buffers (no copy through a file
object). A shard is written to `.NAME.partial` beside its place and renamed there when closed: a killed run leaves
no shard a reader would take for whole (webdataset reads every `*.tar` a brace pattern names).
"""

from __future__ import annotations

import hashlib
import os
import tarfile
from pathlib import Path

from handdata.io.atomic import check_target
from handdata.io.errors import HanddataError

SHARD_NAME = "{:06d}.tar"  # HaMeR's: dataset_tars/<name>/{000000..000130}.tar


def brace_pattern(folder: str, shards: int) -> str:
    """The brace pattern naming shards 0 .. shards-1 (HaMeR's datasets_tar.yaml URLS; braceexpand expands it)."""
    if shards == 1:
        return f"{folder}/{SHARD_NAME.format(0)}"
    return f"{folder}/{{{0:06d}..{shards - 1:06d}}}.tar"


def _header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = size, 0, 0o644, 0, 0, "", ""
    return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")


class ShardWriter:
    """One tar shard: `add(name, data)` per member, then `close()` (places it) or `discard()`."""

    def __init__(self, path: Path):
        self.path = path
        check_target(path)
        self.partial = path.with_name(f".{path.name}.partial")
        try:
            if self.partial.is_symlink():
                raise HanddataError(self.partial, None, "is a symbolic link: not written through")
            fd = os.open(self.partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            raise HanddataError(self.partial, None, f"cannot be written ({exc.strerror})") from None
        self._file = os.fdopen(fd, "wb")
        self._sha = hashlib.sha256()
        self.bytes = 0
        self.samples = 0

    def _write(self, data) -> None:
        self._file.write(data)
        self._sha.update(data)
        self.bytes += len(data)

    def add(self, name: str, data) -> None:
        """One member: its header, its bytes (any buffer), zero padding to the next 512-byte block."""
        size = len(data) if not isinstance(data, memoryview) else data.nbytes
        self._write(_header(name, size))
        self._write(data)
        if size % tarfile.BLOCKSIZE:
            self._write(bytes(tarfile.BLOCKSIZE - size % tarfile.BLOCKSIZE))

    def close(self) -> tuple[int, str]:
        """End the archive and rename it into place; (bytes, sha256)."""
        self._write(bytes(2 * tarfile.BLOCKSIZE))
        if self.bytes % tarfile.RECORDSIZE:
            self._write(bytes(tarfile.RECORDSIZE - self.bytes % tarfile.RECORDSIZE))
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        check_target(self.path)
        os.replace(self.partial, self.path)
        return self.bytes, self._sha.hexdigest()

    def discard(self) -> None:
        self._file.close()
        try:
            os.unlink(self.partial)
        except OSError:
            pass
