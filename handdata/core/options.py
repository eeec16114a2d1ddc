"""Options: typed, self-validating dataclasses from which the CLI and the API are made.

`SourceOptions`: a converter's own options. `RunOptions`: how any stage runs (workers, executor, Ray address,
error policy) and what a conversion writes (image mode, overwrite, limit), the same for every source and carried
in one piece from the CLI or `handdata.convert` to the runner. A converter declares `Options` as a frozen dataclass deriving from `SourceOptions`, each field made with
`option(default, help, ...)`. Values are coerced and checked when the object is built, whatever builds it (the
CLI, `handdata.convert(**options)`, a test): an Enum field takes its value or its name, a Path field a string,
a tuple field a list or one string, numbers their bounds. A bad value is one HanddataError line naming the
option (as `--flag`) and what it accepts; `from_kwargs` lists the known options for an unknown keyword.
The CLI command of each source is generated from these fields (cli/app.py), so a new source adds no CLI code,
and the run flags are generated from RunOptions' fields, so each reaches the runner by construction.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any

from handdata.io.errors import HanddataError



class OnError(str, Enum):
    """--on-error: what bad input in one item does (handdata.io.errors: the contract; core.context applies it)."""

    fail = "fail"
    skip = "skip"


class ImageMode(str, Enum):
    """--images: a conversion stores each image's bytes in the shards (embed) or only its path under ROOT."""

    embed = "embed"
    reference = "reference"

def option(default: Any, help: str, *, min: float | None = None, flag: str | None = None, cli: bool = True) -> Any:
    """A dataclass field with its CLI help; `min` bounds numbers; `flag` overrides `--field-name`; cli=False keeps
    it out of the command line (the CLI sets it itself)."""
    return dataclasses.field(default=default, metadata={"help": help, "min": min, "flag": flag, "cli": cli})


def flag_name(field: dataclasses.Field) -> str:
    return field.metadata.get("flag") or "--" + field.name.replace("_", "-")


def field_type(cls: type, field: dataclasses.Field) -> tuple[Any, bool]:
    """(the field's type without Optional, whether None is allowed)."""
    hint = typing.get_type_hints(cls)[field.name]
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0], True
    return hint, False


@dataclasses.dataclass(frozen=True)
class TypedOptions:
    """Base of SourceOptions and RunOptions: every field coerced and checked when the object is built."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = _coerce(type(self), field, getattr(self, field.name))
            object.__setattr__(self, field.name, value)

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> "SourceOptions":
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(kwargs) - set(known))
        if unknown:
            raise HanddataError(None, None, f"unknown option{'s' * (len(unknown) > 1)} {', '.join(unknown)}; "
                                f"this source takes: {', '.join(known) or 'none'}")
        return cls(**kwargs)

    def record(self) -> dict:
        """Plain JSON values, for the manifest (and the check that a resumed run has the same options)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}


@dataclasses.dataclass(frozen=True)
class SourceOptions(TypedOptions):
    """Base of every converter's options (see the module docstring)."""


class Executor(str, Enum):
    local = "local"  # a process pool on this machine
    ray = "ray"  # Ray tasks on a cluster (handdata.execution.cluster)


RAY_ADDRESS_ENV = "RAY_ADDRESS"  # read as Ray's own tools read it


@dataclasses.dataclass(frozen=True)
class RunOptions(TypedOptions):
    """How a stage runs its jobs (every stage), and what a conversion writes (convert only)."""

    workers: int | None = option(None, "Worker processes (default: all cores).", min=1)
    executor: Executor = option(Executor.local, "local (a process pool) or ray (Ray tasks on a cluster; needs the "
                                                "ray extra).")
    ray_address: str | None = option(None, "The Ray cluster to run on (head:6379, or ray://head:10001), with "
                                           "--executor ray; default $RAY_ADDRESS, else a Ray head started for the run.")
    on_error: OnError = option(OnError.fail, "fail at the first bad item, or skip and record it.")
    images: ImageMode = option(ImageMode.embed, "embed the source bytes, or reference ROOT paths (convert; a "
                                                "reference dataset breaks if ROOT moves: open(..., root=NEW_ROOT)).")
    overwrite: bool = option(False, "Replace a dataset already in OUT (convert).")
    limit: int | None = option(None, "Convert only the first N units (a unit: the source's piece of work, e.g. an "
                                     "ARCTIC sequence and view, a VISOR video, an Ego-Exo4D take), a quick look "
                                     "(convert).", min=1)
    progress: bool = option(False, "Show a progress bar.", cli=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.ray_address is not None and self.executor is not Executor.ray:
            raise HanddataError(None, None, "--ray-address goes with --executor ray")

    @classmethod
    def of(cls, run: "RunOptions | None", fields: dict) -> "RunOptions":
        """`run`, or RunOptions built from its fields given as keywords (an API call's workers=2, ...)."""
        if run is not None and fields:
            raise TypeError("give RunOptions or its fields as keywords, not both")
        return run if run is not None else cls(**fields)

    def worker_count(self, jobs: int | None = None) -> int:
        """The workers to start: as asked, else the machine's cores; never more than the jobs."""
        count = self.workers if self.workers is not None else (os.cpu_count() or 1)
        return max(1, min(count, jobs) if jobs is not None else count)

    def cluster_address(self) -> str | None:
        """Where Ray runs: --ray-address, else $RAY_ADDRESS, else None (a Ray head is started for the run)."""
        return self.ray_address or os.environ.get(RAY_ADDRESS_ENV) or None


def _coerce(cls: type, field: dataclasses.Field, value: Any) -> Any:
    typ, optional = field_type(cls, field)
    name = flag_name(field)
    if value is None:
        if optional:
            return None
        raise HanddataError(None, None, f"{name}: a value is required")
    if isinstance(typ, type) and issubclass(typ, Enum):
        if isinstance(value, typ):
            return value
        for member in typ:
            if value in (member.value, member.name):
                return member
        choices = ", ".join(str(m.value) for m in typ)
        raise HanddataError(None, None, f"{name}: {value!r} is not one of {choices}")
    if typ is Path:
        if not isinstance(value, (str, Path)):
            raise HanddataError(None, None, f"{name}: expected a path, got {value!r}")
        return Path(value)
    if typing.get_origin(typ) is tuple:
        items = (value,) if isinstance(value, str) else tuple(value)
        if not all(isinstance(v, str) for v in items):
            raise HanddataError(None, None, f"{name}: expected names, got {value!r}")
        return items
    if typ is bool:
        if not isinstance(value, bool):
            raise HanddataError(None, None, f"{name}: expected true or false, got {value!r}")
        return value
    if typ in (int, float):
        try:
            number = typ(value)
        except (TypeError, ValueError):
            raise HanddataError(None, None, f"{name}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or (typ is int and number != value):
            raise HanddataError(None, None, f"{name}: expected a whole number, got {value!r}")
        bound = field.metadata.get("min")
        if bound is not None and number < bound:
            raise HanddataError(None, None, f"{name}: must be at least {bound}, got {value!r}")
        return number
    return value


def _plain(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value
