"""The row forms a Dataset gives (`with_format`): "python", "numpy", "torch", with one rule for missing values.

- python (the default): the Arrow row, with fixed-size lists as numpy arrays of their shape (writable copies) and
  the image decoded to RGB uint8 (H, W, 3); a null is None; `meta` is its JSON text, as stored.
- numpy: never None (schemas/frame.json "missing"): a missing float is NaN, a bool False, an integer -1, a string
  "", a mask the empty RLE {"size": [0, 0], "counts": ""}; a list of strings is its JSON text; `distortion` is
  OpenCV's 14 coefficients (zeros after the source's), `camera_params` the 16-value fisheye624 form. Every array
  has its column's shape in every row, so `torch.utils.data.default_collate` takes the rows.
- torch: the numpy form as tensors (as Hugging Face's torch formatter: integers int64, floats float32), the image
  CHW uint8; strings stay strings, an RLE mask is {"size": int32 tensor, "counts": str}.

`joint_order=` (handdata.core.joints.JOINT_ORDERS) gives the joint columns' first axis in that order (a joint the
order has and mano21 not, umetrack21's palm, is NaN / False).
"""

from __future__ import annotations

import json
from functools import cache
from typing import Any, Mapping

import numpy as np

from handdata.core import joints
from handdata.core.extras import require
from handdata.io.jsonfiles import parse
from handdata.core.schema import JOINT_AXIS_COLUMNS, ROW_FORM_SIZES, feature, frame_schema, load

FORMAT_NAMES = {None: "python", "python": "python", "numpy": "numpy", "np": "numpy", "torch": "torch",
                "pt": "torch", "pytorch": "torch"}
"""`with_format(type)`: the forms, under Hugging Face datasets' names and aliases (None = python objects)."""
EMPTY_MASK_SIZE = (0, 0)
_MISSING = {"f": np.nan, "b": False, "i": -1, "u": 0}


def format_name(type: str | None) -> str:  # noqa: A002 (datasets' name)
    if type not in FORMAT_NAMES:
        raise ValueError(f"format {type!r}: expected one of python, numpy, torch (or None, np, pt)")
    if FORMAT_NAMES[type] == "torch":
        require("torch", 'with_format("torch")')  # named here, once, before any row is read
    return FORMAT_NAMES[type]


def check_joint_order(order: str | None) -> str | None:
    if order is not None and order not in joints.JOINT_ORDERS:
        raise ValueError(f"joint_order {order!r}: expected one of {', '.join(joints.JOINT_ORDERS)}")
    return None if order == "mano21" else order


@cache
def _declared(name: str) -> tuple[str, tuple, Any] | None:
    """(numpy dtype kind or "string" / "strings" / "rle" / "image", one value's shape, numpy dtype) of a column."""
    for schema in (frame_schema(), load("labels")):
        if name in schema.names:
            spec = schema.columns[name]["type"]
            found = feature(name)
            if spec == {"list": "string"}:
                return "strings", (), None
            if found.dtype in ("string", "rle", "image"):
                return found.dtype, found.shape, None
            dtype = np.dtype(found.dtype)
            return dtype.kind, found.shape, dtype
    return None


def missing(name: str):
    """The value a null of column `name` takes in the numpy form (module docstring)."""
    declared = _declared(name)
    if declared is None:
        return None
    kind, shape, dtype = declared
    if kind == "string":
        return ""
    if kind == "strings":
        return "[]"
    if kind == "rle":
        return {"size": np.zeros(2, np.int32), "counts": ""}
    if kind == "image":
        return None
    fill = _MISSING[kind]
    return np.full(shape, fill, dtype=dtype) if shape else dtype.type(fill)


def reorder(name: str, value, order: str | None):
    """A joint column's value (..., 21[, D]) with its joint axis in `order` (None: mano21, as stored)."""
    if order is None or name not in JOINT_AXIS_COLUMNS or value is None:
        return value
    axis = -2 if np.asarray(value).ndim >= 2 and name.endswith(("_2d", "_3d")) else -1
    return joints.reorder(value, "mano21", order, axis=axis)


def numpy_value(name: str, value):
    """One python-form value in the numpy form."""
    if value is None:
        return missing(name)
    if name in ROW_FORM_SIZES:
        return _fixed_length(name, np.asarray(value, np.float32))
    if isinstance(value, dict) and name != "image":  # an RLE mask
        return {"size": np.asarray(value["size"], np.int32), "counts": value["counts"]}
    if isinstance(value, list):  # a list of strings (audit flags)
        return json.dumps(value)
    return value


def _fixed_length(name: str, values: np.ndarray) -> np.ndarray:
    size = ROW_FORM_SIZES[name]
    if name == "camera_params" and len(values) == 15:  # projectaria's 15-value form: one f for fx and fy
        values = np.concatenate([values[:1], values])
    if len(values) > size:
        raise ValueError(f"{name}: {len(values)} values, the numpy form holds {size}")
    out = np.zeros(size, np.float32)
    out[: len(values)] = values
    return out


def torch_value(name: str, value):
    """One python-form value in the torch form."""
    import torch

    value = numpy_value(name, value)
    if name == "image" and isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value.transpose(2, 0, 1)))
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, dict) and name != "image":
        return {"size": torch.from_numpy(value["size"]), "counts": value["counts"]}
    if isinstance(value, (bool, np.bool_)):
        return torch.tensor(bool(value))
    if isinstance(value, (int, np.integer)):
        return torch.tensor(int(value), dtype=torch.int64)
    if isinstance(value, (float, np.floating)):
        return torch.tensor(float(value), dtype=torch.float32)
    return value


def convert(row: dict, form: str, order: str | None = None) -> dict:
    """A python-form row in `form`, its joint columns in `order`."""
    row = {name: reorder(name, value, order) for name, value in row.items()}
    if form == "numpy":
        return {name: numpy_value(name, value) for name, value in row.items()}
    if form == "torch":
        return {name: torch_value(name, value) for name, value in row.items()}
    return row


def stack(values: list, form: str):
    """One column's values over a batch: in the numpy and torch forms arrays of one shape stacked, numbers as one
    array, RLE masks as {"size": stacked, "counts": list}; anything else (and the python form) a list."""
    if form == "python" or not values:
        return values
    first = values[0]
    if form == "torch":
        import torch

        if all(isinstance(v, torch.Tensor) and v.shape == first.shape and v.dtype == first.dtype for v in values):
            return torch.stack(values)
    if all(isinstance(v, np.ndarray) and v.shape == first.shape and v.dtype == first.dtype for v in values):
        return np.stack(values)
    if all(isinstance(v, (bool, int, float, np.number, np.bool_)) for v in values):
        return np.asarray(values)
    if form == "numpy" and all(isinstance(v, str) for v in values):
        return np.asarray(values)  # as datasets' numpy formatter gives a string column
    if all(isinstance(v, dict) and set(v) == {"size", "counts"} for v in values):
        return {"size": stack([v["size"] for v in values], form), "counts": [v["counts"] for v in values]}
    return values


def numpy_column(name: str, values: np.ndarray | list, valid: np.ndarray | None, form: str, order: str | None):
    """A whole column (`ds["name"]`) in `form`: fixed-size lists as one (n, *shape) array (python: NaN where null,
    as stored otherwise), every other column per value; `valid` marks the non-null rows of a fixed-size list."""
    if isinstance(values, np.ndarray):
        values = values.copy()
        if valid is not None and form != "python" and not valid.all():
            values[~valid] = missing(name)
        values = reorder(name, values, order)
        if form == "torch":
            import torch

            return torch.from_numpy(np.ascontiguousarray(values))
        return values
    if form == "python":
        return [reorder(name, v, order) for v in values]
    converted = [convert({name: v}, form, order)[name] for v in values]
    return stack(converted, form)


def meta(row: Mapping) -> dict:
    """A row's `meta` as a dict (it is JSON text in every form; {} when the row has none)."""
    text = row.get("meta")
    return parse(text, "meta", row.get("sample_id")) if text else {}  # bounded (handdata.io.jsonfiles)
