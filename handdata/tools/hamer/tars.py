"""Webdataset tar shards, written with `tarfile`'s headers: deterministic bytes, atomic placement.

A sample is consecutive members sharing a key (`KEY.jpg`, `KEY.data.pyd`): webdataset groups members by the part
of the name before its first dot, so keys hold no dot. Every header has mtime 0, uid/gid 0, no user or group
name and mode 0644 (the same inputs give the same bytes); the archive ends as `tarfile` ends one (two zero blocks,
padded to a 10240-byte record). Members are written straight from the caller's buffers, or copied by the kernel
from where they lie in another file (a Parquet shard's image bytes: `add_range`), never through a file object. A shard is written to `.NAME.partial` beside its place and renamed there when closed: a killed run leaves
no shard a reader would take for whole (webdataset reads every `*.tar` a brace pattern names). No fsync and no
checksum (handdata's Parquet shards' rule: the rename is what protects a killed run; hashing the bytes as they
pass halved the export's rate).
"""

from __future__ import annotations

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


def tarfile_header(name: str, size: int) -> bytes:
    """The header `tarfile` writes for a regular file `name` of `size` bytes, mtime 0, uid/gid 0, mode 0644."""
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = size, 0, 0o644, 0, 0, "", ""
    return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")


_TEMPLATE = bytearray(tarfile_header("x", 0))
_TEMPLATE[0:100] = bytes(100)
_TEMPLATE[124:136] = bytes(12)
_TEMPLATE[148:156] = b" " * 8  # the checksum is taken with its own field as spaces
_TEMPLATE_SUM = sum(_TEMPLATE)


def _header(name: str, size: int) -> bytes:
    """tarfile_header(name, size), built from a template when the name is short ASCII and the size fits the ustar
    field (what tarfile itself then writes, byte for byte: no pax record), else by tarfile."""
    encoded = name.encode("ascii", "replace")
    if len(encoded) >= 100 or not name.isascii() or size >= 0o77777777777:
        return tarfile_header(name, size)
    header = bytearray(_TEMPLATE)
    header[0:len(encoded)] = encoded
    size_field = b"%011o\0" % size
    header[124:136] = size_field
    header[148:156] = b"%06o\0 " % (_TEMPLATE_SUM + sum(encoded) + sum(size_field) - 0)
    return bytes(header)


class ShardWriter:
    """One tar shard: `add(name, data)` or `add_range(name, fd, offset, length)` per member, then `close()` (places
    it) or `discard()`."""

    def __init__(self, path: Path):
        self.path = path
        check_target(path)
        self.partial = path.with_name(f".{path.name}.partial")
        try:
            if self.partial.is_symlink():
                raise HanddataError(self.partial, None, "is a symbolic link: not written through")
            self._fd = os.open(self.partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            raise HanddataError(self.partial, None, f"cannot be written ({exc.strerror})") from None
        self.bytes = 0
        self.samples = 0

    def _write(self, data) -> None:
        view = memoryview(data).cast("B")
        self.bytes += len(view)
        while view:
            view = view[os.write(self._fd, view):]

    def _pad(self, size: int) -> None:
        if size % tarfile.BLOCKSIZE:
            self._write(bytes(tarfile.BLOCKSIZE - size % tarfile.BLOCKSIZE))

    def add(self, name: str, data) -> None:
        """One member: its header, its bytes (any buffer), zero padding to the next 512-byte block."""
        size = memoryview(data).nbytes
        if size < 1 << 16:  # a small member (data.pyd) in one write
            self._write(_header(name, size) + bytes(data))
        else:
            self._write(_header(name, size))
            self._write(data)
        self._pad(size)

    def add_range(self, name: str, fd: int, offset: int, length: int) -> None:
        """A member whose bytes lie at offset .. offset + length of the open file `fd`: copied file to file by the
        kernel (os.copy_file_range; read and written where that is not supported), never through Python."""
        self._write(_header(name, length))
        done = 0
        try:
            while done < length:
                copied = os.copy_file_range(fd, self._fd, length - done, offset + done)
                if copied == 0:
                    raise HanddataError(self.path, name, "its source file ended before the image did")
                done += copied
        except (AttributeError, OSError):  # no copy_file_range here (another OS, a file system without it)
            self.bytes += done
            while done < length:
                chunk = os.pread(fd, min(length - done, 1 << 22), offset + done)
                if not chunk:
                    raise HanddataError(self.path, name, "its source file ended before the image did") from None
                self._write(chunk)
                done += len(chunk)
            self._pad(length)
            return
        self.bytes += length
        self._pad(length)

    def close(self) -> int:
        """End the archive and rename it into place; its size in bytes."""
        self._write(bytes(2 * tarfile.BLOCKSIZE))
        if self.bytes % tarfile.RECORDSIZE:
            self._write(bytes(tarfile.RECORDSIZE - self.bytes % tarfile.RECORDSIZE))
        os.close(self._fd)
        self._fd = -1
        check_target(self.path)
        os.replace(self.partial, self.path)
        return self.bytes

    def discard(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        try:
            os.unlink(self.partial)
        except OSError:
            pass
