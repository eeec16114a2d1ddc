"""Open an `np.save`d pickled object (a dict of numpy arrays) without loading its arrays.

ARCTIC's split files (`splits/p1_train.npy`, many GB) are one pickled dict; `np.load(...).item()` holds all of
it in memory. Here the pickle is read by a subclass of the pure-Python unpickler that leaves every large byte
string where it is in the file (recording its offset and length), so arrays come back as `LazyArray`s whose
data is read only when `materialize` is called. The structure (dicts, keys, small arrays, `imgnames`) is
loaded as usual, through the same restricted global lookup as every pickle handdata reads (safepickle.py): a
split file whose pickle names any other global (an `os.system` in a `__reduce__`) is refused before it runs.
"""

from __future__ import annotations

import io
import logging
import pickle
from dataclasses import dataclass
from pathlib import Path
from struct import unpack

import numpy as np

from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.paths import open_regular
from handdata.io.safepickle import RefusedGlobal, check_global

log = logging.getLogger(__name__)

LARGE = 1 << 16  # byte strings at least this long stay in the file
_RECONSTRUCT = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct")}


@dataclass(frozen=True)
class _FileBytes:
    offset: int
    length: int


class LazyArray:
    """An ndarray whose state (shape, dtype, order, bytes) was read, but not its data."""

    def __init__(self, *_):
        self.shape: tuple[int, ...] = ()
        self.dtype = np.dtype("u1")
        self.fortran = False
        self.data: bytes | _FileBytes = b""

    def __setstate__(self, state) -> None:
        _, self.shape, self.dtype, self.fortran, self.data = state
        self.shape = tuple(self.shape)


class _LazyUnpickler(pickle._Unpickler):  # the pure-Python unpickler: its opcodes can be overridden
    def __init__(self, file):
        super().__init__(file, encoding="latin1")
        self._file = file

    def find_class(self, module, name):
        if (module, name) in _RECONSTRUCT:
            return LazyArray
        check_global(module, name)
        return super().find_class(module, name)

    def _bytes(self, length: int):
        frame = self._unframer.current_frame
        if length >= LARGE and (frame is None or frame.tell() == len(frame.getbuffer())):
            offset = self._file.tell()  # outside any frame: the bytes are right here in the file
            self._file.seek(length, io.SEEK_CUR)
            return _FileBytes(offset, length)
        return self.read(length)

    def load_binbytes(self):
        (length,) = unpack("<I", self.read(4))
        self.append(self._bytes(length))

    def load_binbytes8(self):
        (length,) = unpack("<Q", self.read(8))
        self.append(self._bytes(length))

    dispatch = dict(pickle._Unpickler.dispatch)
    dispatch[pickle.BINBYTES[0]] = load_binbytes
    dispatch[pickle.BINBYTES8[0]] = load_binbytes8


class LazyNpy:
    """An open lazy .npy: `.value` is the unpickled object with LazyArray leaves; `materialize` reads one."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self._file = open_regular(self.path)
        except OSError as exc:
            raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
        provenance.note(self.path)  # read in part (the arrays a unit needs): size and mtime
        try:
            self.value = self._load()
        except RefusedGlobal as exc:
            self._file.close()
            raise HanddataError(path, None, f"refused to unpickle {exc.module}.{exc.name}: a data file may hold only "
                                "arrays and containers (it could run code)") from None
        except EOFError:
            self._file.close()
            raise HanddataError(path, None, "not a readable .npy file (truncated: the pickle ends early)") from None
        except Exception as exc:  # a damaged file raises pickle, value, type, memory or recursion errors
            self._file.close()
            raise HanddataError(path, None, f"not a readable .npy file ({type(exc).__name__}: {exc})") from None

    def _load(self):
        version = np.lib.format.read_magic(self._file)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        _, _, dtype = read_header(self._file)
        if dtype != np.dtype(object):
            raise ValueError("not a pickled object array")
        value = _LazyUnpickler(self._file).load()  # np.save wrote a 0-d object array holding the object
        if isinstance(value, LazyArray) and value.dtype == object and value.shape == ():
            value = value.data[0]
        return value

    def materialize(self, value):
        """A LazyArray -> np.ndarray (reading its bytes from the file); anything else as it is. An array whose
        recorded shape, dtype and byte count disagree is a HanddataError naming the file."""
        if not isinstance(value, LazyArray):
            return value
        try:
            return self._materialize(value)
        except (ValueError, TypeError, OSError, MemoryError, AttributeError) as exc:
            raise HanddataError(self.path, None, f"damaged array {value.shape} {value.dtype} ({exc})") from None

    def _materialize(self, value: LazyArray) -> np.ndarray:
        if not isinstance(value.dtype, np.dtype):
            raise TypeError(f"dtype is {type(value.dtype).__name__}")
        if value.dtype == object:  # the state holds the objects themselves
            return np.array(value.data, dtype=object).reshape(value.shape)
        if isinstance(value.data, _FileBytes):
            self._file.seek(value.data.offset)
            raw = self._file.read(value.data.length)
        else:
            raw = value.data.encode("latin1") if isinstance(value.data, str) else value.data
        array = np.frombuffer(raw, dtype=value.dtype)
        return array.reshape(value.shape, order="F" if value.fortran else "C")

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "LazyNpy":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
