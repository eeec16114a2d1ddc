"""Values read from source files, checked at the boundary against one declarative description per source.

A converter declares what its files hold next to the code that reads them, e.g.

    IMAGE = Record(id=Int(), file_name=Str(), frame_idx=Int(0, MAX_FRAME), width=Optional(Int(1, 100_000)))

and `check(IMAGE, value, where=path, item="image 7")` returns the value converted (numbers as Python numbers,
arrays as numpy arrays of the declared shape) or raises one HanddataError naming the file, the item and the
field: "annotations.json: image 7: frame_idx: expected a whole number in [0, 4294967295], got 'abc'". Nothing a
file holds (a string for a number, null, NaN in geometry, 1e300, a 20-joint array) gets further than this.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from numbers import Real
from pathlib import Path
from typing import Any

import numpy as np

from handdata.io.errors import HanddataError

MAX_FRAME = 1 << 32  # frame numbers: far beyond any video, far below int64


class Invalid(ValueError):
    def __init__(self, path: str, reason: str):
        self.path, self.reason = path, reason
        super().__init__(f"{path}: {reason}" if path else reason)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _finite(value: Real) -> bool:
    """A finite number (a Python int of any size is one; math.isfinite would overflow on it)."""
    return isinstance(value, int) or math.isfinite(value)


class Spec:
    def __call__(self, value: Any, path: str = "") -> Any:
        raise NotImplementedError


@dataclass(frozen=True)
class Int(Spec):
    """A whole number (an integral float such as 6667.0 is accepted; bool is not)."""

    min: int | None = None
    max: int | None = None

    def __call__(self, value, path=""):
        if isinstance(value, bool) or not isinstance(value, Real) or not _finite(value) or value != int(value):
            raise Invalid(path, f"expected a whole number{self._range()}, got {_show(value)}")
        number = int(value)
        if (self.min is not None and number < self.min) or (self.max is not None and number > self.max):
            raise Invalid(path, f"expected a whole number{self._range()}, got {_show(value)}")
        return number

    def _range(self) -> str:
        if self.min is None and self.max is None:
            return ""
        return f" in [{'-inf' if self.min is None else self.min}, {'inf' if self.max is None else self.max}]"


@dataclass(frozen=True)
class Num(Spec):
    """A finite number, optionally bounded (`above`: strictly greater)."""

    min: float | None = None
    max: float | None = None
    above: float | None = None

    def __call__(self, value, path=""):
        if isinstance(value, bool) or not isinstance(value, Real) or not _finite(value) or isinstance(value, int) \
                and abs(value) > 1e300:
            raise Invalid(path, f"expected a finite number, got {_show(value)}")
        if ((self.min is not None and value < self.min) or (self.max is not None and value > self.max)
                or (self.above is not None and value <= self.above)):
            bounds = [f"> {self.above}" if self.above is not None else None,
                      f">= {self.min}" if self.min is not None else None, f"<= {self.max}" if self.max is not None else None]
            raise Invalid(path, f"expected a number {' and '.join(b for b in bounds if b)}, got {_show(value)}")
        return float(value)


@dataclass(frozen=True)
class Str(Spec):
    pattern: str | None = None  # a full match
    max_len: int = 4096

    def __call__(self, value, path=""):
        if not isinstance(value, str) or len(value) > self.max_len or "\x00" in value:
            raise Invalid(path, f"expected a string, got {_show(value)}")
        if self.pattern is not None and not re.fullmatch(self.pattern, value):
            raise Invalid(path, f"{_show(value)} does not match {self.pattern}")
        return value


@dataclass(frozen=True)
class Choice(Spec):
    values: tuple

    def __call__(self, value, path=""):
        if value not in self.values:
            raise Invalid(path, f"expected one of {', '.join(map(repr, self.values))}, got {_show(value)}")
        return value


@dataclass(frozen=True)
class Bool(Spec):
    def __call__(self, value, path=""):
        if not isinstance(value, bool):
            raise Invalid(path, f"expected true or false, got {_show(value)}")
        return value


@dataclass(frozen=True)
class Optional(Spec):
    """`spec`, or None (JSON null)."""

    spec: Spec

    def __call__(self, value, path=""):
        return None if value is None else self.spec(value, path)


@dataclass(frozen=True)
class AnyOf(Spec):
    """The first of `specs` that accepts the value; `expected` says in words what that is, for the error."""

    specs: tuple[Spec, ...]
    expected: str | None = None

    def __call__(self, value, path=""):
        reasons = []
        for spec in self.specs:
            try:
                return spec(value, path)
            except Invalid as exc:
                reasons.append(exc.reason)
        if self.expected:
            raise Invalid(path, f"expected {self.expected}, got {_show(value)}")
        raise Invalid(path, " or ".join(dict.fromkeys(reasons)))


@dataclass(frozen=True)
class Array(Spec):
    """Numbers of one of the `shapes` (a None axis takes any length) -> float64 (or int64) numpy array."""

    shapes: tuple[tuple[int | None, ...], ...]
    finite: bool = True
    integer: bool = False
    min: float | None = None
    max: float | None = None
    nulls: bool = False  # a null (or NaN) number is a value the source left out: NaN; infinities are refused
    norm: tuple[float, float] | None = None  # the Euclidean norm (of a vector) within [lo, hi]: a unit quaternion

    def __call__(self, value, path=""):
        if self.nulls:
            value = _null_as_nan(value)
        try:
            array = np.asarray(value)
        except (ValueError, TypeError, OverflowError, RecursionError):
            array = None
        if array is None or array.dtype.kind not in "biuf" or array.dtype == bool and not self.integer:
            raise Invalid(path, f"expected an array of numbers of shape {self._shapes()}, got {_show(value)}")
        if not any(len(s) == array.ndim and all(a is None or a == b for a, b in zip(s, array.shape))
                   for s in self.shapes):
            raise Invalid(path, f"expected shape {self._shapes()}, got {array.shape}")
        array = array.astype(np.float64)
        if self.finite and not (np.isfinite(array) | (self.nulls & np.isnan(array))).all():
            raise Invalid(path, "holds NaN or infinite values")
        if self.integer and not (array[np.isfinite(array)] == np.round(array[np.isfinite(array)])).all():
            raise Invalid(path, "expected whole numbers")
        finite = array[np.isfinite(array)]
        if (self.min is not None and (finite < self.min).any()) or (self.max is not None and (finite > self.max).any()):
            raise Invalid(path, f"values outside [{self.min}, {self.max}]")
        if self.norm is not None and not self.norm[0] <= float(np.sqrt((array * array).sum())) <= self.norm[1]:
            raise Invalid(path, f"norm {float(np.sqrt((array * array).sum())):.4g}, expected {self.norm[0]} to "
                          f"{self.norm[1]} (a unit quaternion)")
        return array.astype(np.int64) if self.integer else array

    def _shapes(self) -> str:
        return " or ".join(str(tuple("N" if a is None else a for a in s)).replace("'", "") for s in self.shapes)


def _null_as_nan(value: Any, depth: int = 0) -> Any:
    """Nested lists with None -> the same with NaN (tuples and arrays pass through; 6 levels at most)."""
    if value is None:
        return math.nan
    if isinstance(value, list) and depth < 6:
        return [_null_as_nan(v, depth + 1) for v in value]
    return value


@dataclass(frozen=True)
class ListOf(Spec):
    item: Spec
    max_len: int | None = None

    def __call__(self, value, path=""):
        if not isinstance(value, (list, tuple)):
            raise Invalid(path, f"expected a list, got {_show(value)}")
        if self.max_len is not None and len(value) > self.max_len:
            raise Invalid(path, f"expected at most {self.max_len} items, got {len(value)}")
        return [self.item(v, f"{path}[{i}]") for i, v in enumerate(value)]


@dataclass(frozen=True)
class MapOf(Spec):
    """An object whose keys are all `key` and values all `value`."""

    key: Spec
    value: Spec

    def __call__(self, value, path=""):
        if not isinstance(value, dict):
            raise Invalid(path, f"expected an object, got {_show(value)}")
        return {self.key(k, path): self.value(v, f"{path}.{k}" if path else str(k)) for k, v in value.items()}


class Record(Spec):
    """An object with named fields (others are ignored). A field given as `Optional(...)` may be missing or null;
    `defaults` gives the value of a missing optional field (None otherwise)."""

    def __init__(self, defaults: dict | None = None, **fields: Spec):
        self.fields, self.defaults = fields, defaults or {}

    def __call__(self, value, path=""):
        if not isinstance(value, dict):
            raise Invalid(path, f"expected an object, got {_show(value)}")
        out = {}
        for name, spec in self.fields.items():
            where = f"{path}.{name}" if path else name
            if name not in value:
                if isinstance(spec, Optional):
                    out[name] = self.defaults.get(name)
                    continue
                raise Invalid(where, "missing")
            out[name] = spec(value[name], where)
        return out


def check(spec: Spec, value: Any, where: str | Path | None, item: object = None) -> Any:
    """`spec(value)`, or HanddataError(where, item, "<field>: <what was wrong>")."""
    try:
        return spec(value)
    except Invalid as exc:
        raise HanddataError(where, item, str(exc)) from None
    except RecursionError:
        raise HanddataError(where, item, "nested too deeply") from None
