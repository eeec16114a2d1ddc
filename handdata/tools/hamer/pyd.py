"""`data.pyd`: the pickled list of per-hand dicts HaMeR's webdataset reader decodes (webdataset's `pyd` handler is
`pickle.loads`).

Arrays are pickled as `numpy.ndarray` plus its `__setstate__` tuple (version 1, shape, dtype, Fortran flag, raw
bytes), the form numpy's own `__reduce__` takes, but naming only `numpy.ndarray` and `numpy.dtype`, the two globals
numpy 1.x and 2.x both have at the top level: numpy 2's own reduce names `numpy._core.multiarray._reconstruct`,
which numpy 1.x (where most HaMeR environments are) cannot import, so a file written under numpy 2 would not load
there. Protocol 4 (Python 3.4 and later). Nothing else but builtins (dict, list, str, float) is pickled, so
`handdata.io.safepickle` reads the file back too.
"""

from __future__ import annotations

import copyreg
import io
import pickle

import numpy as np

PROTOCOL = 4


def _reduce_array(array: np.ndarray):
    if not array.flags.c_contiguous:
        array = array.copy(order="C")  # (np.ascontiguousarray would make a 0-d array 1-d)
    return np.ndarray, ((0,), "u1"), (1, array.shape, array.dtype, False, array.tobytes())


class _Pickler(pickle.Pickler):
    dispatch_table = copyreg.dispatch_table.copy()
    dispatch_table[np.ndarray] = _reduce_array


def dumps(hands: list[dict]) -> bytes:
    """The bytes of a `data.pyd` member holding `hands` (dicts of numpy arrays, str, float and nested dicts)."""
    buffer = io.BytesIO()
    _Pickler(buffer, protocol=PROTOCOL).dump(hands)
    return buffer.getvalue()
