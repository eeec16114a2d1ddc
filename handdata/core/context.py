"""The run context a converter and a label stage work in: the error policy applied item by item (--on-error),
the image mode, scratch space, what is counted (skipped, observed) and which units this run converts."""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

from handdata.io.errors import HanddataError
from handdata.core.options import ImageMode, OnError


@dataclass
class Context:
    """What a converter needs from the runner besides its options: the error policy, the image mode, a
    scratch folder where discovery may leave per-unit extracts of monolithic source files, and `wanted`, which
    of the discovered unit ids this run converts (a resume and --limit leave the others alone)."""

    on_error: OnError = OnError.fail
    images: ImageMode = ImageMode.embed
    scratch: Path | None = None
    unit: str | None = None
    errors: list[dict] = field(default_factory=list)
    skipped: Counter = field(default_factory=Counter)
    observed: Counter = field(default_factory=Counter)
    select: Callable[[list[str]], set[str]] | None = None

    def wanted(self, unit_ids: Iterable[str]) -> set[str]:
        """The ids, among all the discovered `unit_ids`, that this run will convert."""
        ids = sorted(unit_ids)
        return set(ids) if self.select is None else self.select(ids)

    def error(self, exc: HanddataError, unit: str | None = None) -> None:
        """Raise under `fail`; record and return under `skip` (the caller then drops the item or unit)."""
        if self.on_error is OnError.fail:
            raise exc
        self.errors.append(exc.record(unit or self.unit))
        self.skipped["error"] += 1

    def observe(self, what: str, n: int = 1) -> None:
        """Count something noticed in the source that changed no row (e.g. two validity flags that disagree)."""
        if n:
            self.observed[what] += n

    def skip(self, reason: str, n: int = 1) -> None:
        """Count `n` items left out for an expected reason (not an error)."""
        if n:
            self.skipped[reason] += n


def listed_lines(lines: Iterable[str], pattern: re.Pattern, listing: Path, shape: str,
                 ctx: Context) -> Iterator[tuple[int, re.Match]]:
    """(line number from 1, match) for each non-blank line of a list file, stripped, that `pattern` matches; any
    other line is an item error under ctx's policy: `line N: not SHAPE: 'the line'`."""
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        match = pattern.match(line)
        if not match:
            ctx.error(HanddataError(listing, f"line {number}", f"not {shape}: {line[:80]!r}"))
            continue
        yield number, match
