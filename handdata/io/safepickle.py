"""Pickles are code: every pickle handdata reads goes through an unpickler that resolves only data globals.

Allowed: what numpy arrays and plain containers need (numpy's array reconstruction, `ndarray`, `dtype`,
scalars, the frombuffer path of protocol 5) and builtin containers. Any other global, such as `os.system` or
`builtins.eval` in a `__reduce__`, is refused before it is called: HanddataError naming the file and the global.
`load_path(path, opaque=True)` reads files that also hold objects of other libraries (MANO's model files: chumpy
arrays, scipy sparse matrices) for their arrays and containers: every other global becomes `Opaque`, an inert
stand-in that takes whatever the pickle hands it and calls nothing, so no code of the file runs either way.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any, BinaryIO

from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.paths import open_regular, read_regular

_NUMPY_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray", "numpy.core.numeric", "numpy._core.numeric",
                  "numpy")
ALLOWED: frozenset[tuple[str, str]] = frozenset(
    {(m, n) for m in _NUMPY_MODULES for n in ("_reconstruct", "scalar", "ndarray", "dtype", "_frombuffer")}
    | {("builtins", n) for n in ("list", "dict", "tuple", "set", "frozenset", "bytearray", "complex", "slice",
                                 "range", "bytes", "str", "int", "float", "bool")}
    | {("collections", "OrderedDict"), ("collections", "defaultdict"), ("_codecs", "encode")}
)


class RefusedGlobal(pickle.UnpicklingError):
    def __init__(self, module: str, name: str):
        self.module, self.name = module, name
        super().__init__(f"{module}.{name}")


def check_global(module: str, name: str) -> None:
    if (module, name) not in ALLOWED and not (module == "numpy" and name.startswith("dtypes")):
        raise RefusedGlobal(module, name)


class SafeUnpickler(pickle.Unpickler):
    """pickle.Unpickler that resolves only the ALLOWED globals."""

    def find_class(self, module: str, name: str):
        check_global(module, name)
        return super().find_class(module, name)


class Opaque:
    """What an opaque load gives for an object of a global it does not resolve (`module`.`name`): constructed,
    filled and appended to as the pickle says, keeping nothing and calling nothing."""

    module, name = "", ""

    def __new__(cls, *args, **kwargs):
        return super().__new__(cls)

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state) -> None:
        pass

    def append(self, item) -> None:
        pass

    def extend(self, items) -> None:
        pass

    def __setitem__(self, key, value) -> None:
        pass

    def __repr__(self) -> str:
        return f"<opaque {self.module}.{self.name}>"


class OpaqueUnpickler(SafeUnpickler):
    """SafeUnpickler whose unknown globals resolve to a subclass of Opaque named after them."""

    def find_class(self, module: str, name: str):
        try:
            return super().find_class(module, name)
        except RefusedGlobal:
            return type("Opaque", (Opaque,), {"module": module, "name": name})


def load(file: BinaryIO, where: str | Path, opaque: bool = False) -> Any:
    """Unpickle from an open file; HanddataError naming `where` for a refused global (unless `opaque`) or a
    damaged pickle."""
    try:
        return (OpaqueUnpickler if opaque else SafeUnpickler)(file, encoding="latin1").load()
    except RefusedGlobal as exc:
        raise HanddataError(where, None, f"refused to unpickle {exc.module}.{exc.name}: a data file may hold only "
                            "arrays and containers (it could run code)") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError, IndexError,
            KeyError, MemoryError, RecursionError, UnicodeDecodeError, OverflowError) as exc:
        raise HanddataError(where, None, f"not a readable pickle ({type(exc).__name__}: {exc})") from None


def load_path(path: str | Path, opaque: bool = False) -> Any:
    """A whole pickle file (WildHands' .pkl) read with the restricted unpickler (`opaque`: see the module)."""
    try:
        data = read_regular(path)
    except FileNotFoundError:
        raise HanddataError(path, None, "missing file") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
    provenance.note(path, data)
    return load(io.BytesIO(data), path, opaque=opaque)


class SafeNpz:
    """An .npz read member by member, on demand: numeric members with allow_pickle=False, object members (WildHands
    saves dicts of arrays) through the restricted unpickler. Member sizes are checked before reading."""

    MAX_MEMBER = 1 << 31

    def __init__(self, path: str | Path):
        import zipfile

        self.path = Path(path)
        try:
            self._file = open_regular(self.path)
        except FileNotFoundError:
            raise HanddataError(path, None, "missing file") from None
        except OSError as exc:
            raise HanddataError(path, None, f"not a readable .npz ({exc})") from None
        try:
            self._zip = zipfile.ZipFile(self._file)
        except (zipfile.BadZipFile, OSError, ValueError) as exc:
            self._file.close()
            raise HanddataError(path, None, f"not a readable .npz ({exc})") from None
        self._members = {n[: -len(".npy")] if n.endswith(".npy") else n: n for n in self._zip.namelist()}

    def keys(self) -> list[str]:
        return sorted(self._members)

    def __contains__(self, key: str) -> bool:
        return key in self._members

    def __getitem__(self, key: str):
        import tokenize
        import zipfile
        import zlib

        import numpy as np

        member = self._members[key]
        info = self._zip.getinfo(member)
        if info.file_size > self.MAX_MEMBER:
            raise HanddataError(self.path, key, f"member declares {info.file_size} bytes")
        try:
            with self._zip.open(info) as f:
                version = np.lib.format.read_magic(f)
                header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, fortran, dtype = header(f)
                if dtype.hasobject:
                    value = load(f, f"{self.path}: {key}")
                    if isinstance(value, np.ndarray) and value.dtype == object and value.shape == ():
                        value = value.item()  # np.savez of a dict: a 0-d object array holding it
                    elif isinstance(value, np.ndarray):
                        value = value.reshape(shape, order="F" if fortran else "C")
                    return value
                count = int(np.prod(shape, dtype=np.int64))
                raw = f.read(count * dtype.itemsize + 1)
                if len(raw) != count * dtype.itemsize:
                    raise ValueError(f"{len(raw)} bytes for shape {shape} of {dtype}")
                return np.frombuffer(raw, dtype=dtype).reshape(shape, order="F" if fortran else "C")
        except HanddataError:
            raise
        except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error, TypeError, SyntaxError,
                tokenize.TokenError, MemoryError, OverflowError) as exc:  # a header numpy cannot parse included
            raise HanddataError(self.path, key, f"damaged member ({type(exc).__name__}: {str(exc)[:120]})") from None

    def close(self) -> None:
        self._zip.close()
        self._file.close()
