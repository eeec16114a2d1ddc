"""Zip damage the standard library cannot write: a member marked encrypted (its central directory flag)."""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path


def mark_encrypted(path: Path, member: str) -> None:
    """Set `member`'s "encrypted" flag bit in the zip's central directory (zipfile then asks for a password)."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        index = archive.namelist().index(member)
    end = data.rfind(b"PK\x05\x06")
    offset = struct.unpack("<I", data[end + 16:end + 20])[0]  # the central directory's start
    for _ in range(index):
        name, extra, comment = struct.unpack("<HHH", data[offset + 28:offset + 34])
        offset += 46 + name + extra + comment
    data[offset + 8] |= 0x1
    path.write_bytes(bytes(data))
