"""Source JSON files, read whole or streamed (ijson), with errors that name the file and what was wrong."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import ijson

from handdata.errors import HanddataError


def read_json(path: str | Path, what: str = "file") -> Any:
    """The parsed file; HanddataError('missing <what>' / 'malformed JSON (...)') naming it."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    except json.JSONDecodeError as exc:
        raise HanddataError(path, None, f"malformed JSON ({exc.msg}, line {exc.lineno})") from None


@contextmanager
def streaming(path: str | Path, what: str = "file") -> Iterator[BinaryIO]:
    """Open a large JSON file for ijson; a missing file or a parse error becomes one clear line."""
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    try:
        with f:
            yield f
    except ijson.JSONError as exc:
        detail = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__  # yajl: several lines
        raise HanddataError(path, None, f"malformed JSON ({detail})") from None
