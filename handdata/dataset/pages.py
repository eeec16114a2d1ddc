"""Where each image's bytes sit inside a shard file, read from the Parquet page headers (for random access).

handdata writes image bytes PLAIN, uncompressed, without dictionary, in data pages of format 1.0
(`shards.writer_options`), so every JPEG lies verbatim in the file, preceded by its 4-byte length. This module
walks the data pages of one row group's `image.bytes` column chunk (page headers are Thrift compact structs,
parquet.thrift `PageHeader`) and returns each row's (offset, length) in the file, so that `Dataset[i]` slices
one image out of a memory-mapped file instead of decoding the whole column chunk. Anything it does not expect
(compression, a dictionary page, nulls, page format 2, a value running past its page) gives None, and the
reader falls back to reading the column. Nothing here trusts the file: every length is bounds-checked.
"""

from __future__ import annotations

import struct

import numpy as np
import pyarrow.parquet as pq

_DATA_PAGE, _DICTIONARY_PAGE = 0, 2
_STRUCT, _STOP = 12, 0


class _Thrift:
    """The subset of the Thrift compact protocol a PageHeader needs: structs of ints, bools, binaries, lists."""

    def __init__(self, buf: memoryview, pos: int, end: int):
        self.buf, self.pos, self.end = buf, pos, end

    def byte(self) -> int:
        if self.pos >= self.end:
            raise ValueError("page header runs past its column chunk")
        value = self.buf[self.pos]
        self.pos += 1
        return value

    def varint(self) -> int:
        shift = result = 0
        while True:
            b = self.byte()
            result |= (b & 0x7F) << shift
            if not b & 0x80:
                return result
            shift += 7
            if shift > 63:
                raise ValueError("varint too long")

    def zigzag(self) -> int:
        n = self.varint()
        return (n >> 1) ^ -(n & 1)

    def value(self, kind: int):
        if kind in (1, 2):  # boolean true / false, carried in the type
            return kind == 1
        if kind == 3:
            return self.byte()
        if kind in (4, 5, 6):  # i16, i32, i64
            return self.zigzag()
        if kind == 7:
            self.pos += 8
            return None
        if kind == 8:  # binary
            n = self.varint()
            self.pos += n
            return None
        if kind in (9, 10):  # list, set
            header = self.byte()
            size, element = header >> 4, header & 0x0F
            if size == 15:
                size = self.varint()
            return [self.value(element) for _ in range(size)]
        if kind == 11:  # map
            size = self.varint()
            if size:
                types = self.byte()
                for _ in range(size):
                    self.value(types >> 4)
                    self.value(types & 0x0F)
            return None
        if kind == _STRUCT:
            return self.struct()
        raise ValueError(f"unknown thrift type {kind}")

    def struct(self) -> dict[int, object]:
        fields, last = {}, 0
        while True:
            header = self.byte()
            if header == _STOP:
                return fields
            delta, kind = header >> 4, header & 0x0F
            field_id = last + delta if delta else self.zigzag()
            fields[field_id] = self.value(kind)
            last = field_id


def image_column_index(metadata: pq.FileMetaData, column: str = "image.bytes") -> int | None:
    """The leaf index of `column`, when its pages have the layout read here (optional, not repeated)."""
    schema = metadata.schema
    for i in range(len(schema)):
        leaf = schema.column(i)
        if leaf.path == column:
            return i if leaf.max_repetition_level == 0 and leaf.max_definition_level > 0 else None
    return None


def image_offsets(buf: memoryview, row_group: pq.RowGroupMetaData, column: int) -> np.ndarray | None:
    """(rows, 2) int64 file offset and length of each row's image in this row group, or None (see above)."""
    chunk = row_group.column(column)
    if chunk.compression != "UNCOMPRESSED" or chunk.has_dictionary_page:
        return None
    start = chunk.data_page_offset
    end = start + chunk.total_compressed_size
    if start < 0 or end > len(buf):
        return None
    out = np.empty((row_group.num_rows, 2), dtype=np.int64)
    row, pos = 0, start
    try:
        while pos < end and row < row_group.num_rows:
            reader = _Thrift(buf, pos, end)
            header = reader.struct()
            body, size = reader.pos, header.get(3)
            if header.get(1) != _DATA_PAGE or not isinstance(size, int) or body + size > end:
                return None
            num_values = header[5][1]
            # a v1 data page: [definition levels: 4-byte length + RLE] then PLAIN values (4-byte length + bytes)
            (levels,) = struct.unpack_from("<I", buf, body)
            value, page_end, found = body + 4 + levels, body + size, 0
            while value < page_end:
                (length,) = struct.unpack_from("<I", buf, value)
                if value + 4 + length > page_end or row >= row_group.num_rows:
                    return None
                out[row] = (value + 4, length)
                row, found, value = row + 1, found + 1, value + 4 + length
            if found != num_values:  # nulls (no value for some rows): not this module's case
                return None
            pos = page_end
    except (ValueError, KeyError, TypeError, IndexError, struct.error):
        return None
    return out if row == row_group.num_rows else None
