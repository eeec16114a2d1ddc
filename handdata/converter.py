"""What a converter is: the Unit of work and the module protocol that `run.py` drives.

A converter is a module in `converters/` with:
- `DATASET`: its name in the registry and in the `dataset` column;
- `Options`: a dataclass of its source options (every field with a default);
- `units(root, options, ctx) -> list[Unit]`: discovery, sorted, each unit with a stable id. It may read one
  monolithic annotation file once and leave per-unit extracts in `ctx.scratch`, so that no worker loads it;
- `convert(unit, options, ctx) -> Iterator[pyarrow.RecordBatch]`: reads only that unit's files and yields
  batches in the frame schema. No writing, no printing, no global state; bad items go to `ctx.error`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol

import pyarrow as pa

from handdata.errors import Context

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(frozen=True)
class Unit:
    """An independent piece of work: `id` names its shard files; `source` is what convert() needs (paths and
    small values, picklable); `frames` is the expected row count, for progress only (0 when unknown)."""

    id: str
    source: dict[str, Any] = field(default_factory=dict, compare=False)
    frames: int = 0


def unit_id(*parts: object) -> str:
    """A file-name-safe unit id from its parts: ('s01', 'box_grab_01', 0) -> 's01_box_grab_01_0'."""
    return "_".join(_SAFE.sub("-", str(p)) for p in parts)


class Converter(Protocol):
    DATASET: str
    Options: type

    def units(self, root, options, ctx: Context) -> list[Unit]: ...

    def convert(self, unit: Unit, options, ctx: Context) -> Iterator[pa.RecordBatch]: ...
