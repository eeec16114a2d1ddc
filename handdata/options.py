"""Source options: one typed, self-validating dataclass per converter, from which the CLI and the API are made.

A converter declares `Options` as a frozen dataclass deriving from `SourceOptions`, each field made with
`option(default, help, ...)`. Values are coerced and checked when the object is built, whatever builds it (the
CLI, `handdata.convert(**options)`, a test): an Enum field takes its value or its name, a Path field a string,
a tuple field a list or one string, numbers their bounds. A bad value is one HanddataError line naming the
option (as `--flag`) and what it accepts; `from_kwargs` lists the known options for an unknown keyword.
The CLI command of each source is generated from these fields (cli.py), so a new source adds no CLI code.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any

from handdata.errors import HanddataError


def option(default: Any, help: str, *, min: float | None = None, flag: str | None = None) -> Any:
    """A dataclass field with its CLI help; `min` bounds numbers; `flag` overrides `--field-name`."""
    return dataclasses.field(default=default, metadata={"help": help, "min": min, "flag": flag})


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
class SourceOptions:
    """Base of every converter's options (see the module docstring)."""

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
