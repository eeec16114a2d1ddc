"""Bad input and the error policy: HanddataError, EnvironmentFailure (the policy, --on-error, is
handdata.core.options.OnError; the run context that applies it item by item is handdata.core.context.Context).

The contract, once for every stage (as webdataset's handlers): code that meets bad input in one item (a frame,
an image) builds a HanddataError naming the file, the item and what was expected, and hands it to
`Context.error`. Under `fail` that raises; under `skip` it is recorded and the caller drops that item and goes
on. An error raised directly (not through the context) is fatal for the unit, or for the run when it comes
from discovery. Expected gaps that are not errors (an ARCTIC image with no GT row) are counted with
`Context.skip`, so that nothing is dropped without a number in the manifest.
"""

from __future__ import annotations

from pathlib import Path


class HanddataError(Exception):
    """Bad input: which file, which item in it (may be None), and what was wrong."""

    def __init__(self, path: str | Path | None, item: object, reason: str):
        self.path = str(path) if path is not None else None
        self.item = None if item is None else str(item)
        self.reason = reason
        super().__init__(str(self))

    def __str__(self) -> str:
        parts = [p for p in (self.path, self.item) if p]
        return ": ".join(parts + [self.reason])

    def __reduce__(self):  # keep the class and its three fields across process boundaries
        return (type(self), (self.path, self.item, self.reason))

    def record(self, unit: str | None) -> dict:
        """The manifest's `errors` entry."""
        return {"unit": unit, "file": self.path, "item": self.item, "reason": self.reason}


def first_line(exc: BaseException, limit: int = 160) -> str:
    """What a library's exception says, for a one-line error: its first line, at most `limit` characters (and what
    it means, where a library's words do not say it)."""
    line = str(exc).splitlines()[0][:limit] if str(exc) else type(exc).__name__
    if "Expected all lists to be of size=" in line:  # pyarrow <= 25 reading a null in a fixed-size list
        line += ("; a null in a fixed-size list, which this pyarrow cannot read back: write NaN for 'no value' "
                 "(handdata.write_predictions does), or read it with pyarrow >= 26")
    return line


class EnvironmentFailure(HanddataError):
    """The machine, not the input: OUT cannot be written (disk full, read-only, permission). It stops a run under
    any --on-error (every later unit would fail the same way); a rerun after fixing it resumes."""

    @classmethod
    def from_os_error(cls, exc: OSError, fallback: str | Path) -> "EnvironmentFailure":
        return cls(exc.filename or fallback, None, f"cannot write ({exc.strerror or exc}); fix it and run the same "
                   "command again to resume")


class ColumnNotFound(HanddataError, KeyError):
    """A column a dataset does not have: a HanddataError (one line naming the dataset) that `except KeyError`
    also catches, as a missing key of a `datasets.Dataset` or a dict is."""

    __str__ = HanddataError.__str__
