"""An open shard file for random access: its Parquet reader and its images' bytes, read where the file is.

- A local file (`LocalShard`) is memory-mapped; a row group's image places come from walking the page headers
  of its image column (`pages.image_offsets`), and an image is a slice of the map.
- A file on an object store (`RemoteShard`, a pyarrow.fs file) is read by ranged requests: the footer, a row
  group's label columns (pre-buffered: the column chunks it needs in a few coalesced requests), and an image by
  the one data page that holds it, found through the Parquet offset index (`pages.page_locations`); pages stay in a
  cache bounded in bytes, so rows read in order cost one request per page.
Either says `image_places(k)` is False when the layout is not handdata's (compressed, dictionary, nulls, no
offset index), and the reader then reads the image column with the row group.

`LruCache` is the one cache both use (and the Dataset for its row groups): bounded in bytes and in entries,
safe across threads, each key loaded once while other keys load beside it (a streaming loader's prefetch).
"""

from __future__ import annotations

import logging
import mmap
import threading
from collections import OrderedDict
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.io.paths import open_regular
from handdata.dataset import pages
from handdata.io.errors import HanddataError, first_line

log = logging.getLogger(__name__)
IMAGE_COLUMN = "image.bytes"


class LruCache:
    """Values by key, least recently used evicted past `max_bytes` or `max_items`; `get(key, load)` runs `load()`
    -> (value, nbytes) outside the lock, once per key (a second thread asking for it waits for the first)."""

    def __init__(self, max_bytes: int = 1 << 62, max_items: int = 1 << 62):
        self.max_bytes, self.max_items = max_bytes, max_items
        self._values: OrderedDict = OrderedDict()
        self._loading: dict[Any, Future] = {}
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key, load: Callable[[], tuple[Any, int]]):
        with self._lock:
            if key in self._values:
                self._values.move_to_end(key)
                return self._values[key][0]
            waiting = self._loading.get(key)
            if waiting is None:
                self._loading[key] = mine = Future()
        if waiting is not None:
            return waiting.result()
        try:
            value, nbytes = load()
        except BaseException as exc:
            with self._lock:
                self._loading.pop(key, None)
            mine.set_exception(exc)
            raise
        with self._lock:
            self._loading.pop(key, None)
            self._values[key] = (value, nbytes)
            self._bytes += nbytes
            while len(self._values) > 1 and (self._bytes > self.max_bytes or len(self._values) > self.max_items):
                self._bytes -= self._values.popitem(last=False)[1][1]  # dropped, not closed: a reader may hold it
        mine.set_result(value)
        return value

    def clear(self) -> None:
        with self._lock:
            self._values.clear()
            self._bytes = 0


def _image_column(metadata: pq.FileMetaData) -> int | None:
    return pages.image_column_index(metadata, IMAGE_COLUMN)


class _Shard:
    """What both kinds of shard hold: the Parquet reader, read under one lock, and its image column's index."""

    def __init__(self, parquet: pq.ParquetFile):
        self.parquet = parquet
        self._column = _image_column(parquet.metadata)
        self._lock = threading.Lock()

    def read_row_group(self, k: int, columns: list[str] | None) -> pa.Table:
        with self._lock:
            return self.parquet.read_row_group(k, columns=columns)


class LocalShard(_Shard):
    """A local shard: its Parquet reader, a read-only memory map, and the images' places per row group."""

    def __init__(self, path: Path):
        self.path = path
        try:
            parquet = pq.ParquetFile(path, memory_map=True, pre_buffer=False)
            with open_regular(path) as f:
                self.map = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError, pa.ArrowException) as exc:
            raise HanddataError(path, None, f"unreadable shard ({first_line(exc)})") from None
        super().__init__(parquet)
        self._offsets: dict[int, np.ndarray | None] = {}

    def _places(self, k: int) -> np.ndarray | None:
        if k not in self._offsets:
            found = None
            if self._column is not None:
                found = pages.image_offsets(memoryview(self.map), self.parquet.metadata.row_group(k), self._column)
            if found is None:
                log.debug("%s row group %d: image places unknown, reading the column", self.path, k)
            self._offsets[k] = found
        return self._offsets[k]

    def image_places(self, k: int) -> bool:
        return self._places(k) is not None

    def image(self, k: int, row: int) -> bytes:
        offset, length = self._places(k)[row]
        return bytes(memoryview(self.map)[int(offset) : int(offset) + int(length)])


class RemoteShard(_Shard):
    """A shard on a pyarrow.fs file system, read by ranged requests (module docstring); `pages_cache` holds the
    image pages read (shared by the dataset's files)."""

    def __init__(self, file, where: str, pages_cache: LruCache):
        self.where, self.file, self._pages_cache = where, file, pages_cache
        try:
            parquet = pq.ParquetFile(file, pre_buffer=True)
        except (OSError, ValueError, pa.ArrowException) as exc:
            raise HanddataError(where, None, f"unreadable shard ({first_line(exc)})") from None
        super().__init__(parquet)
        self._footer: dict | None = None
        self._locations: dict[int, np.ndarray | None] = {}

    def _pages(self, k: int) -> np.ndarray | None:
        """(pages, 3) offset, size, first row of the row group's image pages, or None (read the column)."""
        with self._lock:
            if k in self._locations:
                return self._locations[k]
            found = None
            metadata = self.parquet.metadata
            if self._column is not None:
                chunk = metadata.row_group(k).column(self._column)
                if chunk.compression == "UNCOMPRESSED" and not chunk.has_dictionary_page and chunk.has_offset_index:
                    if self._footer is None:
                        self._footer = pages.footer_struct(metadata) or {}
                    place = pages.offset_index_place(self._footer, k, self._column)
                    if place is not None:
                        data = self.file.read_at(place[1], place[0])
                        start = chunk.data_page_offset
                        found = pages.page_locations(data, metadata.row_group(k).num_rows, start,
                                                     start + chunk.total_compressed_size)
            if found is None:
                log.debug("%s row group %d: image pages unknown, reading the column", self.where, k)
            self._locations[k] = found
            return found

    def image_places(self, k: int) -> bool:
        return self._pages(k) is not None

    def image(self, k: int, row: int) -> bytes:
        locations = self._pages(k)
        p = int(np.searchsorted(locations[:, 2], row, side="right")) - 1
        offset, size, first = (int(v) for v in locations[p])
        rows_in_page = (int(locations[p + 1, 2]) if p + 1 < len(locations) else
                        self.parquet.metadata.row_group(k).num_rows) - first

        def load():
            data = self.file.read_at(size, offset)
            if len(data) != size:
                raise HanddataError(self.where, f"row group {k}", f"a page read gave {len(data)} of {size} bytes")
            values = pages.page_values(memoryview(data), 0, size, rows_in_page)
            if values is None or len(values[0]) != rows_in_page:
                raise HanddataError(self.where, f"row group {k}", "an image page is not as its offset index says")
            return (data, values[0]), size

        data, values = self._pages_cache.get((self.where, k, p), load)
        start, length = (int(v) for v in values[row - first])
        return bytes(memoryview(data)[start : start + length])
