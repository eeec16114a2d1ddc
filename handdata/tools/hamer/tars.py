"""Webdataset tar shards, written with `tarfile`'s headers: deterministic bytes, atomic placement.

A sample is consecutive members sharing a key (`KEY.jpg`, `KEY.data.pyd`): webdataset groups members by the part
of the name before its first dot, so keys hold no dot. Every header has mtime 0, uid/gid 0, no user or group
name and mode 0644 (the same inputs give the same bytes); the archive ends as `tarfile` ends one (two zero blocks,
padded to a 10240-byte record). Members are gathered from the caller's buffers (an image's bytes as a slice of
the Parquet shard's bytes) and written with one os.writev per megabyte or so, never through a file object. A shard
is written to `.NAME.partial` beside its place and renamed there when closed: a killed run leaves no shard a
reader would take for whole (webdataset reads every `*.tar` a brace pattern names). No fsync and no checksum
(handdata's Parquet shards' rule: the rename is what protects a killed run; hashing the bytes as they pass halved
the export's rate).
"""

from __future__ import annotations

import os
import tarfile
from pathlib import Path

from handdata.io.atomic import check_target
from handdata.io.errors import EnvironmentFailure, HanddataError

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


_GATHER_BYTES = 1 << 20  # written once this much is gathered
_GATHER_BUFFERS = 512  # or this many buffers (IOV_MAX is 1024 on Linux)
_ZEROS = bytes(tarfile.BLOCKSIZE)


class ShardWriter:
    """One tar shard: `add(name, data)` per member, then `close()` (places it) or `discard()`. A buffer given to
    add() is written later (gathered): the caller leaves it unchanged until close()."""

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
        self._gathered: list[memoryview] = []
        self._gathered_bytes = 0

    def _write(self, *buffers) -> None:
        for data in buffers:
            view = memoryview(data).cast("B")
            self.bytes += len(view)
            self._gathered.append(view)
            self._gathered_bytes += len(view)
        if self._gathered_bytes >= _GATHER_BYTES or len(self._gathered) >= _GATHER_BUFFERS:
            self._flush()

    def _flush(self) -> None:
        buffers, self._gathered, self._gathered_bytes = self._gathered, [], 0
        while buffers:
            try:
                written = os.writev(self._fd, buffers)
            except OSError as exc:  # a full disk, a quota: exit 2, the .partial removed by discard()
                raise EnvironmentFailure.from_os_error(exc, self.path) from None
            done = 0
            while done < len(buffers) and written >= len(buffers[done]):  # a short write: the rest again
                written -= len(buffers[done])
                done += 1
            buffers = buffers[done:]
            if written:
                buffers[0] = buffers[0][written:]

    def add(self, name: str, data) -> None:
        """One member: its header, its bytes (any buffer), zero padding to the next 512-byte block."""
        size = memoryview(data).nbytes
        pad = _ZEROS[size % tarfile.BLOCKSIZE:] if size % tarfile.BLOCKSIZE else b""
        if size < 1 << 12:  # a small member (data.pyd) copied into one buffer with its header and padding
            self._write(b"".join((_header(name, size), data, pad)))
        else:
            self._write(_header(name, size), data, pad)

    def close(self) -> int:
        """End the archive and rename it into place; its size in bytes."""
        self._write(bytes(2 * tarfile.BLOCKSIZE))
        if self.bytes % tarfile.RECORDSIZE:
            self._write(bytes(tarfile.RECORDSIZE - self.bytes % tarfile.RECORDSIZE))
        self._flush()
        os.close(self._fd)
        self._fd = -1
        check_target(self.path)
        os.replace(self.partial, self.path)
        return self.bytes

    def discard(self) -> None:
        self._gathered = []
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        try:
            os.unlink(self.partial)
        except OSError:
            pass
