"""What a converter is: the Unit of work and the module protocol that the conversion run
(handdata.execution.convert) drives.

A converter is a module in `converters/` with:
- `DATASET`: its name in the registry and in the `dataset` column; `ROOT_HELP`: what ROOT is (the CLI's help);
  `LICENSE`: the release's terms, written into the dataset card;
- `Options`: a `handdata.core.options.SourceOptions` dataclass of its source options (every field with a default);
- `units(root, options, ctx) -> list[Unit]`: discovery, sorted, each unit with a stable id and a typed payload
  (the converter's own frozen dataclass: paths and small values). It may read one monolithic annotation file
  once and leave per-unit extracts in `ctx.scratch`, for the units `ctx.wanted(ids)` returns only, so that a
  resume or a `--limit` run extracts no more than it converts;
- `convert(unit, ctx) -> Iterator[handdata.core.frames.Frames]`: reads only that unit's source files and says what
  the dataset knows. No image loading, no columns, no batching (`frames.assemble`), no writing (the run's);
  bad items go to `ctx.error`, expected gaps to `ctx.skip`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Protocol

from handdata.core.context import Context
from handdata.core.frames import Frames
from handdata.core.options import SourceOptions

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(frozen=True)
class Unit:
    """An independent piece of work: `id` names its shard files; `payload` is what convert() needs (the
    converter's own dataclass, picklable); `frames` is the expected row count, for progress only (0: unknown)."""

    id: str
    payload: Any
    frames: int = 0


def unit_id(*parts: object) -> str:
    """A file-name-safe unit id from its parts: ('s01', 'box_grab_01', 0) -> 's01_box_grab_01_0'."""
    return "_".join(_SAFE.sub("-", str(p)) for p in parts)


class Converter(Protocol):
    DATASET: str
    ROOT_HELP: str
    LICENSE: str
    Options: type[SourceOptions]

    def units(self, root: Path, options: SourceOptions, ctx: Context) -> list[Unit]: ...

    def convert(self, unit: Unit, ctx: Context) -> Iterator[Frames]: ...
