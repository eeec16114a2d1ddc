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
    while pos < end and row < row_group.num_rows:
        page = page_values(buf, pos, end, row_group.num_rows - row)
        if page is None:
            return None
        values, pos = page
        out[row : row + len(values)] = values
        row += len(values)
    return out if row == row_group.num_rows else None


def page_values(buf, pos: int, end: int, most: int) -> tuple[np.ndarray, int] | None:
    """The values of the data page whose header starts at `pos` (the page inside buf[pos:end]): ((k, 2) offset in
    buf and length of each, the position after the page), or None when the page is not a v1 page of at most
    `most` PLAIN values without nulls."""
    try:
        reader = _Thrift(buf, pos, end)
        header = reader.struct()
        body, size = reader.pos, header.get(3)
        if header.get(1) != _DATA_PAGE or not isinstance(size, int) or body + size > end:
            return None
        num_values = header[5][1]
        if not isinstance(num_values, int) or not 0 <= num_values <= most:
            return None
        # a v1 data page: [definition levels: 4-byte length + RLE] then PLAIN values (4-byte length + bytes)
        (levels,) = struct.unpack_from("<I", buf, body)
        value, page_end = body + 4 + levels, body + size
        out = np.empty((num_values, 2), dtype=np.int64)
        found = 0
        while value < page_end:
            (length,) = struct.unpack_from("<I", buf, value)
            if value + 4 + length > page_end or found >= num_values:
                return None
            out[found] = (value + 4, length)
            found, value = found + 1, value + 4 + length
        if found != num_values:  # nulls (no value for some rows): not this module's case
            return None
        return out, page_end
    except (ValueError, KeyError, TypeError, IndexError, struct.error):
        return None


def footer_struct(metadata: pq.FileMetaData) -> dict | None:
    """The file's FileMetaData as Thrift fields (parquet.thrift numbering), from pyarrow's own serialisation of
    the footer it read: no read of the file. None when it does not parse."""
    import pyarrow as pa

    sink = pa.BufferOutputStream()
    metadata.write_metadata_file(sink)
    data = memoryview(sink.getvalue().to_pybytes())  # bytes: a Buffer's view may be of signed chars
    try:
        (length,) = struct.unpack_from("<I", data, len(data) - 8)
        if length > len(data) - 8:
            return None
        return _Thrift(data, len(data) - 8 - length, len(data) - 8).struct()
    except (ValueError, KeyError, TypeError, IndexError, struct.error):
        return None


def offset_index_place(footer: dict, row_group: int, column: int) -> tuple[int, int] | None:
    """(offset, length) in the file of the offset index of one column chunk (ColumnChunk fields 4, 5), or None."""
    try:
        chunk = footer[4][row_group][1][column]
        offset, length = chunk.get(4), chunk.get(5)
    except (KeyError, IndexError, TypeError):
        return None
    if not isinstance(offset, int) or not isinstance(length, int) or offset < 0 or not 0 < length <= 1 << 24:
        return None
    return offset, length


def page_locations(data: bytes, num_rows: int, chunk_start: int, chunk_end: int) -> np.ndarray | None:
    """(pages, 3) int64 offset, size (header included) and first row of each data page, from an OffsetIndex
    (parquet.thrift: page_locations = [PageLocation(offset, compressed_page_size, first_row_index)]); None unless
    the pages lie in order inside the column chunk and their first rows rise from 0 below num_rows."""
    try:
        index = _Thrift(memoryview(data), 0, len(data)).struct()
        pages = np.array([(p[1], p[2], p[3]) for p in index[1]], dtype=np.int64)
    except (ValueError, KeyError, TypeError, IndexError, struct.error, OverflowError):
        return None
    if not len(pages) or pages[0, 2] != 0 or (np.diff(pages[:, 2]) <= 0).any() or pages[-1, 2] >= num_rows:
        return None
    if (pages[:, 1] <= 0).any() or pages[0, 0] < chunk_start or (pages[:, 0] + pages[:, 1] > chunk_end).any() \
            or (pages[1:, 0] < pages[:-1, 0] + pages[:-1, 1]).any():
        return None
    return pages
