"""`data.pyd`: the pickled list of per-hand dicts HaMeR's webdataset reader decodes (webdataset's `pyd` handler is
`pickle.loads`).

Arrays are pickled as `numpy.ndarray` plus its `__setstate__` tuple (version 1, shape, dtype, Fortran flag, raw
bytes), the form numpy's own `__reduce__` takes, but naming only `numpy.ndarray` and `numpy.dtype`, the two globals
numpy 1.x and 2.x both have at the top level: numpy 2's own reduce names `numpy._core.multiarray._reconstruct`,
which numpy 1.x (where most HaMeR environments are) cannot import, so a file written under numpy 2 would not load
there. Protocol 3 (Python 3.0 and later; no framing). Nothing else but builtins (dict, list, str, int) is pickled,
so `handdata.io.safepickle` reads the file back too.

Every sample's list has one of a few shapes (one or two hands; their keys, arrays' shapes and dtypes, string
values): `dumps` pickles the first list of each shape once, with marker values, and then writes every list of that
shape by putting its arrays' bytes and its strings into that template's holes. The result loads to the same
values as `pickle_hands` gives (the tests compare them); it is five times faster.
"""

from __future__ import annotations

import copyreg
import io
import pickle
import struct

import numpy as np

PROTOCOL = 3
_LENGTH = struct.Struct("<I")


def _reduce_array(array: np.ndarray):
    if not array.flags.c_contiguous:
        array = array.copy(order="C")  # (np.ascontiguousarray would make a 0-d array 1-d)
    return np.ndarray, ((0,), "u1"), (1, array.shape, array.dtype, False, array.tobytes())


class _Pickler(pickle.Pickler):
    dispatch_table = copyreg.dispatch_table.copy()
    dispatch_table[np.ndarray] = _reduce_array


def pickle_hands(hands: list[dict]) -> bytes:
    """The plain way: `data.pyd` bytes of `hands` (dicts of numpy arrays, str, int and nested dicts)."""
    buffer = io.BytesIO()
    _Pickler(buffer, protocol=PROTOCOL).dump(hands)
    return buffer.getvalue()


def _leaves(value, path=()):
    """(path, value) of every array and string in a hand dict, in a fixed order."""
    if isinstance(value, dict):
        for key in value:
            yield from _leaves(value[key], path + (key,))
    elif isinstance(value, (np.ndarray, str)):
        yield path, value


def _shape(hands: list[dict]) -> tuple:
    """What a template is made for: per hand its keys, its extra_info's keys and numbers (the arrays' shapes and
    dtypes are checked as they are filled in)."""
    return tuple((tuple(hand), tuple((k, v) if not isinstance(v, (str, np.ndarray)) else k
                                     for k, v in hand.get("extra_info", {}).items())) for hand in hands)


class _Template:
    """A pickle of one list shape, as (segments between holes, the holes: hand index, leaf index, kind)."""

    def __init__(self, hands: list[dict]):
        markers, rng = [], np.random.default_rng(12345)
        probe = []
        for h, hand in enumerate(hands):
            copy = _rebuild(hand, lambda path, v: None)
            for k, (path, value) in enumerate(_leaves(hand)):
                if isinstance(value, np.ndarray):
                    raw = rng.integers(1, 255, value.nbytes, dtype=np.uint8).tobytes()  # distinct from everything
                    marker = np.frombuffer(raw, value.dtype).reshape(value.shape).copy() if value.nbytes else value
                else:
                    marker = f"\x01hole {h} {k}\x01"
                    raw = marker.encode()
                _set(copy, path, marker)
                markers.append((h, k, isinstance(value, np.ndarray), raw))
            probe.append(copy)
        data = pickle_hands(probe)
        holes = []
        for h, k, is_array, raw in markers:
            if not raw:
                continue
            at = data.find(raw)
            if at < 0 or data.find(raw, at + 1) >= 0:
                raise ValueError("a template marker is not unique")  # not expected: random bytes, a few hundred
            if is_array:
                holes.append((at, at + len(raw), h, k, "array"))
            else:  # BINUNICODE: 'X', a 4-byte length, the UTF-8 bytes (the 'X' left in the segment before)
                holes.append((at - 4, at + len(raw), h, k, "str"))
        holes.sort()
        paths = [[path for path, _ in _leaves(hand)] for hand in hands]
        kinds = [[(v.shape, v.dtype) if isinstance(v, np.ndarray) else None for _, v in _leaves(hand)]
                 for hand in hands]
        self.segments, self.holes, start = [], [], 0
        for begin, end, h, k, kind in holes:
            self.segments.append(data[start:begin])
            path = paths[h][k]
            self.holes.append((h, path[0], path[1:], *(kinds[h][k] or (None, None))))
            start = end
        self.segments.append(data[start:])

    def fill(self, hands: list[dict]) -> bytes:
        parts = [self.segments[0]]
        append = parts.append
        for (h, key, deeper, shape, dtype), segment in zip(self.holes, self.segments[1:]):
            value = hands[h][key]
            for inner in deeper:
                value = value[inner]
            if shape is not None:
                if value.shape != shape or value.dtype != dtype:
                    raise ValueError(f"{key}: {value.shape} {value.dtype}, the template's {shape} {dtype}")
                append(value.tobytes())
            else:
                encoded = value.encode("utf-8", "surrogatepass")
                append(_LENGTH.pack(len(encoded)))
                append(encoded)
            append(segment)
        return b"".join(parts)


def _rebuild(hand: dict, leaf) -> dict:
    return {k: _rebuild(v, leaf) if isinstance(v, dict) else v for k, v in hand.items()}


def _set(hand: dict, path: tuple, value) -> None:
    for key in path[:-1]:
        hand = hand[key]
    hand[path[-1]] = value


_TEMPLATES: dict[tuple, _Template | None] = {}


def dumps(hands: list[dict]) -> bytes:
    """The bytes of a `data.pyd` member holding `hands` (see the module)."""
    shape = _shape(hands)
    if shape not in _TEMPLATES:
        if len(_TEMPLATES) > 64:
            _TEMPLATES.clear()
        try:
            _TEMPLATES[shape] = _Template(hands)
        except ValueError:  # a marker found twice: this shape is pickled the plain way
            _TEMPLATES[shape] = None
    template = _TEMPLATES[shape]
    if template is not None:
        try:
            return template.fill(hands)
        except (ValueError, KeyError, AttributeError, TypeError):  # not the template's shapes: the plain way
            pass
    return pickle_hands(hands)
