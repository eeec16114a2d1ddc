"""The column contract: reads schemas/*.json into pyarrow schemas, builds and checks record batches.

The JSON files are the language-neutral source of truth. Types there are a small grammar: a primitive name
("string", "int64", "int32", "int8", "bool", "float32", "binary"), a named type from "types" ("image", "rle"),
`{"list": T}` (variable length), `{"list": T, "size": N}` (fixed size) or `{"struct": [{"name", "type"}, ...]}`.
Every Arrow field is nullable (Hugging Face only keeps its features for nullable fields); "required" columns
are checked to hold no nulls before anything is written.

A fixed-size list column never holds a null: where a row has no value it holds NO_VALUE of its leaf type (NaN
floats, False bools, -1 integers; DESIGN §5). pyarrow up to 25 (the newest for Python 3.10) cannot read back a
null entry of a fixed_size_list column, nor a null struct holding one ("Expected all lists to be of size=N but
index i had size=0"), and 15-24 cannot write one; NaN rows also decode faster. `given(column)` says which rows
of an optional fixed-size column hold a value (not null, not all NO_VALUE), in files of any writer.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, Mapping

import numpy as np
import pyarrow as pa

from handdata.io.errors import HanddataError

_NUMPY_DTYPES = {pa.float32(): np.float32, pa.int32(): np.int32, pa.int64(): np.int64, pa.int8(): np.int8,
                 pa.bool_(): np.bool_}

NO_VALUE = {"f": float("nan"), "b": False, "i": -1, "u": 0}  # by numpy dtype kind: "this row has no value"

_PRIMITIVES = {
    "string": pa.string(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "int8": pa.int8(),
    "bool": pa.bool_(),
    "float32": pa.float32(),
    "binary": pa.binary(),
}


@dataclass(frozen=True)
class TableSchema:
    """One declared table: its Arrow schema (with Hugging Face metadata), its required columns and version."""

    name: str
    version: int
    arrow: pa.Schema
    required: frozenset[str]
    docs: Mapping[str, str]
    columns: Mapping[str, Mapping[str, Any]] = ()  # each column's declaration as written (type, unit, frame, ...)

    @property
    def names(self) -> list[str]:
        return self.arrow.names

    def check(self, batch: pa.RecordBatch, where: str) -> None:
        """Raise HanddataError naming the first column that differs from the contract or holds a forbidden null."""
        if batch.schema.names != self.names:
            missing = [n for n in self.names if n not in batch.schema.names]
            extra = [n for n in batch.schema.names if n not in self.names]
            raise HanddataError(where, None, f"columns differ from {self.name} v{self.version}: "
                                f"missing {missing}, unexpected {extra}, or out of order")
        for field, column in zip(self.arrow, batch.columns):
            if column.type != field.type:
                raise HanddataError(where, field.name, f"type {column.type} is not the contract's {field.type}")
            if field.name in self.required and column.null_count:
                raise HanddataError(where, field.name, f"{column.null_count} null value(s) in a required column")
            if column.null_count and pa.types.is_fixed_size_list(field.type):
                raise HanddataError(where, field.name, f"{column.null_count} null value(s) in a fixed-size list "
                                    "column (pyarrow <= 25 cannot read them back): write NO_VALUE (NaN) instead")

    def batch(self, columns: Mapping[str, Any], num_rows: int) -> pa.RecordBatch:
        """Build a record batch from per-column values; a nullable column left out is all null (all NO_VALUE
        for a fixed-size list).

        A value is a numpy array (fixed-size lists as arrays of shape (N, *sizes)), a list whose None entries
        are nulls (NO_VALUE in a fixed-size list; its other entries numpy arrays or Python values), or a pyarrow
        array.
        """
        unknown = set(columns) - set(self.names)
        if unknown:
            raise ValueError(f"not columns of {self.name}: {sorted(unknown)}")
        arrays = []
        for field in self.arrow:
            if field.name in columns:
                arrays.append(to_arrow(columns[field.name], field.type, num_rows, field.name))
            elif field.name in self.required:
                raise ValueError(f"required column {field.name} not given")
            elif pa.types.is_fixed_size_list(field.type):
                arrays.append(_fixed_list_array([None] * num_rows, field.type, num_rows, field.name))
            else:
                arrays.append(pa.nulls(num_rows, field.type))
        return pa.RecordBatch.from_arrays(arrays, schema=self.arrow)


def to_arrow(value: Any, typ: pa.DataType, num_rows: int, name: str = "") -> pa.Array:
    """Convert one column's values to an Arrow array of exactly `typ` and `num_rows` rows."""
    if isinstance(value, (pa.Array, pa.ChunkedArray)):
        array = value.combine_chunks() if isinstance(value, pa.ChunkedArray) else value
        if array.type != typ:
            array = array.cast(typ)
        if array.null_count and pa.types.is_fixed_size_list(typ):  # as NO_VALUE rows (module docstring)
            values = fixed_list_to_numpy(array)
            values[~array.is_valid().to_numpy(zero_copy_only=False)] = NO_VALUE[values.dtype.kind]
            array = _fixed_list_array(values, typ, len(array), name)
    elif pa.types.is_fixed_size_list(typ) and isinstance(value, (np.ndarray, list)):
        array = _fixed_list_array(value, typ, num_rows, name)
    elif pa.types.is_struct(typ) and isinstance(value, list):
        array = _struct_array(value, typ, num_rows, name)
    else:
        array = pa.array(value, type=typ)
    if len(array) != num_rows:
        raise ValueError(f"column {name}: {len(array)} values for {num_rows} rows")
    return array


def _struct_array(values: list, typ: pa.StructType, num_rows: int, name: str) -> pa.Array:
    """A struct column from a list of dicts (None = null row), built field by field: several times faster than
    pa.array on the dicts for large binary fields (image bytes)."""
    nulls = [v is None for v in values]
    children = [to_arrow([None if v is None else v[f.name] for v in values], f.type, num_rows, f"{name}.{f.name}")
                for f in typ]
    mask = pa.array(nulls, pa.bool_()) if any(nulls) else None
    return pa.StructArray.from_arrays(children, fields=list(typ), mask=mask)


def _fixed_list_array(value: np.ndarray | list, typ: pa.DataType, num_rows: int, name: str) -> pa.Array:
    """Zero-copy from a contiguous (N, *sizes) array; a list may hold None for rows without a value (NO_VALUE)."""
    shape = fixed_list_shape(typ)
    dtype = _NUMPY_DTYPES[_leaf_type(typ)]
    if isinstance(value, list):
        filler = np.full(shape, NO_VALUE[np.dtype(dtype).kind], dtype=dtype)
        value = np.stack([filler if v is None else np.asarray(v) for v in value]) if value else filler[None][:0]
    values = np.ascontiguousarray(value, dtype=dtype)
    if values.shape != (num_rows, *shape):
        raise ValueError(f"column {name}: expected shape {(num_rows, *shape)}, got {values.shape}")
    levels = [typ]
    while pa.types.is_fixed_size_list(levels[-1].value_type):
        levels.append(levels[-1].value_type)
    array: pa.Array = pa.array(values.reshape(-1), type=_leaf_type(typ))
    for level in reversed(levels):
        array = pa.FixedSizeListArray.from_arrays(array, type=level)
    return array


def fixed_list_shape(typ: pa.DataType) -> tuple[int, ...]:
    """(21, 3) for fixed_size_list<fixed_size_list<float32>[3]>[21]."""
    shape = []
    while pa.types.is_fixed_size_list(typ):
        shape.append(typ.list_size)
        typ = typ.value_type
    return tuple(shape)


def _leaf_type(typ: pa.DataType) -> pa.DataType:
    while pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ):
        typ = typ.value_type
    return typ


def fixed_list_to_numpy(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """The values of a fixed-size list column as an (N, *sizes) array; null rows come out as NaN or zeros."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    shape = fixed_list_shape(column.type)
    flat: pa.Array = column
    for size in shape:  # .values keeps the slots of null rows (flatten() would drop them)
        flat = flat.values.slice(flat.offset * size, len(flat) * size)
    values = (_bools(flat) if pa.types.is_boolean(flat.type) and not flat.null_count else
              flat.to_numpy(zero_copy_only=False)).reshape((len(column), *shape))
    if column.null_count and np.issubdtype(values.dtype, np.floating):
        values = values.copy()
        values[~column.is_valid().to_numpy(zero_copy_only=False)] = np.nan
    return values


def given(column: pa.Array | pa.ChunkedArray, values: np.ndarray | None = None) -> np.ndarray:
    """Per row, whether an optional fixed-size list column holds a value: not null (another writer's "none") and
    not NO_VALUE throughout (handdata's: NaN floats, -1 integers; a bool column's False is a value). `values`:
    fixed_list_to_numpy(column), when the caller has it."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    valid = column.is_valid().to_numpy(zero_copy_only=False)
    values = (fixed_list_to_numpy(column) if values is None else values).reshape(len(column), -1)
    if values.dtype.kind == "f":
        valid &= ~np.isnan(values).all(1)
    elif values.dtype.kind == "i":
        valid &= ~(values == NO_VALUE["i"]).all(1)
    return valid


def _bools(flat: pa.BooleanArray) -> np.ndarray:
    """A boolean array without nulls as numpy bools, unpacked from its bitmap (Arrow's own conversion goes value
    by value, ~20x slower)."""
    bits = np.frombuffer(flat.buffers()[1], np.uint8)
    return np.unpackbits(bits, bitorder="little", count=flat.offset + len(flat))[flat.offset:].view(bool)  # 0/1


# ---------------------------------------------------------------------------------------------- JSON -> Arrow


def _arrow_type(spec: Any, named: Mapping[str, Any]) -> pa.DataType:
    if isinstance(spec, str):
        if spec in _PRIMITIVES:
            return _PRIMITIVES[spec]
        if spec in named:
            return _arrow_type({k: v for k, v in named[spec].items() if k != "hf"}, named)
        raise ValueError(f"unknown type {spec!r}")
    if "list" in spec:
        item = _arrow_type(spec["list"], named)
        return pa.list_(item, spec["size"]) if "size" in spec else pa.list_(item)
    if "struct" in spec:
        return pa.struct([pa.field(f["name"], _arrow_type(f["type"], named)) for f in spec["struct"]])
    raise ValueError(f"unknown type {spec!r}")


def _hf_feature(spec: Any, named: Mapping[str, Any]) -> Any:
    """Hugging Face `datasets` features for a type. Sequence (not List) loads on datasets 3.x and 4+."""
    if isinstance(spec, str):
        if spec in named:
            hint = named[spec].get("hf")
            return {"_type": hint} if hint else _hf_feature(named[spec], named)
        return {"dtype": spec, "_type": "Value"}
    if "list" in spec:
        feature = {"feature": _hf_feature(spec["list"], named), "_type": "Sequence"}
        if "size" in spec:
            feature["length"] = spec["size"]
        return feature
    return {f["name"]: _hf_feature(f["type"], named) for f in spec["struct"]}


@cache
def load(name: str) -> TableSchema:
    """The declared schema `schemas/{name}.json` ("frame" or "labels")."""
    try:
        text = resources.files("handdata.schemas").joinpath(f"{name}.json").read_text()
    except (FileNotFoundError, IsADirectoryError):
        raise HanddataError(None, None, f"no table schema {name!r} (this handdata knows frame and labels)") from None
    spec = json.loads(text)
    named = spec.get("types", {})
    fields, features, docs = [], {}, {}
    for column in spec["columns"]:
        fields.append(pa.field(column["name"], _arrow_type(column["type"], named)))
        features[column["name"]] = _hf_feature(column["type"], named)
        docs[column["name"]] = column.get("doc", "")
    metadata = {
        b"huggingface": json.dumps({"info": {"features": features}}).encode(),
        b"handdata": json.dumps({"table": spec["name"], "schema_version": spec["version"]}).encode(),
    }
    required = frozenset(c["name"] for c in spec["columns"] if c.get("required"))
    return TableSchema(spec["name"], spec["version"], pa.schema(fields, metadata=metadata), required, docs,
                       {c["name"]: c for c in spec["columns"]})


def frame_schema() -> TableSchema:
    return load("frame")


SIDES = ("right", "left")


ROW_FORM_SIZES = {"distortion": 14, "camera_params": 16}
"""The length of a variable list in the numpy and torch row forms (frame.json "missing"): OpenCV's full
distortion vector, and the 16-value fisheye624 form."""
JOINT_AXIS_COLUMNS = frozenset(f"{s}_{c}" for s in SIDES for c in ("joints_2d", "joints_3d", "joints_valid",
                                                                   "joints_2d_valid", "joints_occluded"))
"""The columns whose first axis is the hand's 21 joints (in mano21 order on disk; `joint_order=` reorders them)."""


@dataclass(frozen=True)
class Feature:
    """A column as the numpy row form gives it, in the manner of LeRobot's `features` (dtype, shape, names) with
    the unit and frame its schema declares. `dtype`: the values' numpy dtype ("float32", "bool", "int64", ...),
    or "string", "image" (RGB uint8, shape (None, None, 3): each image's own size), "rle" (a COCO RLE dict).
    `shape`: one value's (() for a scalar). `names`: the joint names along the first axis of joint columns."""

    dtype: str
    shape: tuple
    unit: str | None
    frame: str | None
    names: tuple[str, ...] | None
    nullable: bool
    doc: str


def feature(name: str, joint_names: tuple[str, ...] | None = None) -> Feature:
    """The Feature of a frame or labels column; `joint_names`: the order its joint axis is given in (default
    mano21's)."""
    for schema in (frame_schema(), load("labels")):
        if name not in schema.names:
            continue
        declared = schema.columns[name]
        typ = schema.arrow.field(name).type
        shape: tuple = fixed_list_shape(typ) if pa.types.is_fixed_size_list(typ) else ()
        if name in ROW_FORM_SIZES:
            shape = (ROW_FORM_SIZES[name],)
        leaf = _leaf_type(typ)
        spec = declared["type"]
        if spec == "image":
            dtype, shape = "image", (None, None, 3)
        elif spec == "rle":
            dtype = "rle"
        elif pa.types.is_string(leaf):
            dtype = "string"  # a string, or a list of strings given as its JSON text
        else:
            dtype = np.dtype(_NUMPY_DTYPES[leaf]).name
        names = None
        if name in JOINT_AXIS_COLUMNS:
            from handdata.core.joints import MANO21_NAMES

            names = tuple(joint_names or MANO21_NAMES)
            shape = (len(names),) + shape[1:]
        return Feature(dtype, shape, declared.get("unit"), declared.get("frame"), names,
                       name not in schema.required, declared.get("doc", ""))
    raise KeyError(name)
