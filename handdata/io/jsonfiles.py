"""Source JSON files, read whole or streamed (ijson), with errors that name the file and what was wrong.

Every JSON text handdata reads (files whole or streamed, manifests, tar members, shard `meta` values) passes
`Bounds` first: nesting deeper than MAX_DEPTH and runs of more than MAX_DIGITS digits outside strings are
refused before a parser sees them. Python's json recurses once per level and refuses integers of more than
4,300 digits with a ValueError; ijson keeps a prefix string per level (memory quadratic in depth: 20,000 levels
in 40 KB take 1.1 GB) and its C backend crashes on a 4,301-digit integer unless it parses numbers itself.
"""

from __future__ import annotations

import decimal
import io
import json
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import ijson
import numpy as np

from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.paths import open_regular


def _yajl_reason(exc: Exception) -> str:
    """One line from a yajl error (bytes, several lines, with a caret drawing)."""
    detail = exc.args[0] if exc.args else ""
    if isinstance(detail, bytes):
        detail = detail.decode("utf-8", "replace")
    first = str(detail).strip().splitlines()[0].strip() if str(detail).strip() else type(exc).__name__
    if "invalid bytes in UTF8" in first:
        return "not UTF-8 text"
    return f"malformed JSON ({first})"


MAX_DEPTH = 256  # levels of nesting (the releases' files nest fewer than 10)
MAX_DIGITS = 4300  # digits in one number (Python's own bound for int(str), sys.int_info.default_max_str_digits)
_STRUCTURE = bytes(c for c in range(256) if c not in b'"[]{}')  # deleted: what is left is structure and quotes
_DIGITS_AS_ZERO = bytes.maketrans(b"123456789", b"000000000")
_LONG_NUMBER = b"0" * (MAX_DIGITS + 1)
_ESCAPE = re.compile(rb"\\.", re.S)
_DIGIT_RUN = re.compile(rb"[0-9]*")
_LEVEL = np.zeros(256, np.int32)
_LEVEL[[ord("["), ord("{")]], _LEVEL[[ord("]"), ord("}")]] = 1, -1
_PIECE = 1 << 20  # bytes scanned at a time


class Bounds:
    """Refuses a JSON text that nests deeper than MAX_DEPTH or holds a number of more than MAX_DIGITS digits, fed
    piece by piece (a stream's chunks, or a whole text): `feed(data)` raises HanddataError naming `where`. Strings
    are told apart exactly (escapes dropped first, then quotes pair up), and each piece costs a few C passes
    (bytes.translate and find) plus numpy over its brackets and quotes only."""

    def __init__(self, where: str | Path | None, item: object = None):
        self.where, self.item = where, item
        self.depth = 0  # levels open before this piece
        self.in_string = False
        self.escaped = False  # the previous piece ended with a backslash: this piece's first byte is escaped
        self.digits = 0  # length of the digit run (outside strings) the previous piece ended with

    def feed(self, data: bytes) -> None:
        for start in range(0, len(data), _PIECE):
            self._piece(bytes(data[start : start + _PIECE]))

    def _piece(self, piece: bytes) -> None:
        if self.escaped and piece:
            piece, self.escaped = piece[1:], False
        if b"\\" in piece:
            piece = _ESCAPE.sub(b"", piece)
            if piece.endswith(b"\\"):  # its character is in the next piece
                piece, self.escaped = piece[:-1], True
        started_in_string = self.in_string
        self._structure(piece.translate(None, _STRUCTURE))
        lead = _DIGIT_RUN.match(piece).end()
        if lead == len(piece):  # all digits: the run goes on
            self.digits = self.digits + lead if not started_in_string else 0
            self._check_digits(self.digits)
            return
        if not started_in_string:
            self._check_digits(self.digits + lead)
        digits = piece.translate(_DIGITS_AS_ZERO)
        if digits.find(_LONG_NUMBER) >= 0:
            self._long_runs(piece, started_in_string)
        tail = digits[-MAX_DIGITS - 1 :]  # a longer run was refused above
        self.digits = len(tail) - len(tail.rstrip(b"0")) if not self.in_string else 0

    def _structure(self, marks: bytes) -> None:
        if not marks:
            return
        codes = np.frombuffer(marks, np.uint8)
        inside = (np.cumsum(codes == ord('"'), dtype=np.int64) + self.in_string) % 2 == 1  # after each mark
        depths = self.depth + np.cumsum(np.where(inside, 0, _LEVEL[codes]), dtype=np.int64)  # a quote is level 0
        if int(depths.max()) > MAX_DEPTH:
            raise HanddataError(self.where, self.item, f"JSON nested more than {MAX_DEPTH} levels deep: refused")
        self.depth, self.in_string = int(depths[-1]), bool(inside[-1])

    def _long_runs(self, piece: bytes, started_in_string: bool) -> None:
        """A run of MAX_DIGITS digits somewhere in the piece: refused unless every such run is inside a string."""
        codes = np.frombuffer(piece, np.uint8)
        quote = codes == ord('"')
        outside = (np.cumsum(quote, dtype=np.int64) + started_in_string) % 2 == 0
        digit = (codes >= ord("0")) & (codes <= ord("9")) & outside
        at = np.arange(len(codes))
        run = at - np.maximum.accumulate(np.where(digit, -1, at))
        self._check_digits(int(run.max()))

    def _check_digits(self, run: int) -> None:
        if run > MAX_DIGITS:
            raise HanddataError(self.where, self.item, f"JSON number of more than {MAX_DIGITS} digits: refused")


def parse(data: bytes | str, where: str | Path | None, item: object = None) -> Any:
    """A JSON text in memory (a file's bytes, a tar member, a shard's `meta`): within Bounds, then json.loads;
    HanddataError naming `where` (and `item`) for malformed JSON or text that is not UTF-8."""
    raw = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else bytes(data)
    Bounds(where, item).feed(raw)
    try:
        return json.loads(raw.decode("utf-8") if not isinstance(data, str) else data)
    except UnicodeDecodeError as exc:
        raise HanddataError(where, item, f"not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise HanddataError(where, item, f"malformed JSON ({exc.msg}, line {exc.lineno})") from None
    except (RecursionError, ValueError) as exc:  # deeper than the stack, an integer past Python's bound
        raise HanddataError(where, item, f"malformed JSON ({type(exc).__name__}: {str(exc)[:80]})") from None


def read_json(path: str | Path, what: str = "file", root: str | Path | None = None) -> Any:
    """The parsed file; HanddataError('missing <what>' / 'malformed JSON (...)' / 'not UTF-8') naming it. `root`:
    the folder it must stay inside once resolved (handdata.io.paths.open_regular)."""
    try:
        with open_regular(path, root) as f:
            data = f.read()
        provenance.note(path, data)
        return parse(data, path)
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    except IsADirectoryError:
        raise HanddataError(path, None, f"is a folder, expected a JSON {what}") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None


_TOKENS = re.compile(rb'-?Infinity|NaN')
# Outside strings JSON has no N or I but in NaN and Infinity: the regex engine skips everything else, whole
# strings included, and Python sees only those tokens (or the opening quote of a string this chunk cuts).
# Unrolled loops (normal* (special normal*)*): one way to match each byte, so a string the chunk cuts fails in
# linear time without 3.11's possessive quantifiers (same matches; measured ~5% slower on number-heavy files,
# 2x on string-heavy ones).
_SKIP = re.compile(rb'[^"NI]*(?:"[^"\\]*(?:\\.[^"\\]*)*"[^"NI]*)*')
_NONFINITE_AT = re.compile(rb'NaN|Infinity')
_STRING_REST = re.compile(rb'[^"\\]*(?:\\.[^"\\]*)*"')
_TRAILING_BACKSLASHES = re.compile(rb'\\+$')
_PREFIXES = {word[:k] for word in (b"-Infinity", b"Infinity", b"NaN") for k in range(1, len(word))}


class BoundedReader:
    """A binary stream whose bytes pass `Bounds` as they are read (for ijson)."""

    def __init__(self, raw: BinaryIO, where: str | Path):
        self.raw, self.bounds = raw, Bounds(where)

    def read(self, n: int = -1) -> bytes:
        data = self.raw.read(n)
        self.bounds.feed(data)
        return data


class NonFiniteAsNull(io.RawIOBase):
    """A JSON byte stream with the bare NaN, Infinity and -Infinity tokens that Python's json writes (and ijson
    rejects) read as null; strings are left alone. Python's json.load reads those tokens as floats; either way
    the field checks (handdata.io.fields) refuse a non-finite value where a number must be finite."""

    def __init__(self, raw: BinaryIO, chunk: int = 1 << 20):
        self.raw, self.chunk = raw, chunk
        self.pending = b""  # read, not yet scanned
        self.in_string = self.escaped = False
        self.out = bytearray()

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        while not self.out:
            data = self.raw.read(self.chunk)
            text, self.pending = self.pending + data, b""
            if not text:
                return 0
            if data:  # not at the end: keep back the start of a token the chunk may have cut (after the last whole one)
                tail = text[-9:]
                last = max((m.end() for m in _TOKENS.finditer(tail)), default=0)
                keep = max((k for k in range(1, len(tail) - last + 1) if tail[-k:] in _PREFIXES), default=0)
                text, self.pending = text[: len(text) - keep], text[len(text) - keep :]
            self.out += self._scan(text)
        n = min(len(buffer), len(self.out))
        buffer[:n] = self.out[:n]
        del self.out[:n]
        return n

    def _scan(self, text: bytes) -> bytes:
        """Replace the non-finite tokens outside strings; `in_string` and `escaped` carry over between chunks."""
        parts, emit_from, pos = [], 0, 0
        if self.escaped and text:  # the character after a backslash that ended the previous chunk
            pos, self.escaped = 1, False
        if self.in_string:
            rest = _STRING_REST.match(text, pos)
            if rest is None:  # the string goes on past this chunk too
                self.escaped = _odd_backslashes_at_end(text, pos)
                return text
            pos, self.in_string = rest.end(), False
        while True:
            pos = _SKIP.match(text, pos).end()
            if pos >= len(text):
                break
            if text[pos] == 0x22:  # an opening quote whose string this chunk cuts
                self.in_string = True
                self.escaped = _odd_backslashes_at_end(text, pos + 1)
                break
            match = _NONFINITE_AT.match(text, pos)
            if match is None:  # a stray N or I: left for the parser to report
                pos += 1
                continue
            start = pos - 1 if match.group() == b"Infinity" and pos > 0 and text[pos - 1] == 0x2D else pos
            parts.append(text[emit_from:start] + b"null")
            emit_from = pos = match.end()
        parts.append(text[emit_from:])
        return b"".join(parts)


def _odd_backslashes_at_end(text: bytes, start: int) -> bool:
    """Whether text[start:] (inside a string) ends with an escape whose character is in the next chunk."""
    match = _TRAILING_BACKSLASHES.search(text, start)
    return match is not None and len(match.group()) % 2 == 1


@contextmanager
def streaming(path: str | Path, what: str = "file") -> Iterator[BinaryIO]:
    """Open a large JSON file for ijson (non-finite tokens read as null); a missing file, a parse error or bytes
    that are not UTF-8 become one clear line naming the file."""
    try:
        f = open_regular(path)
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
    try:
        with f:
            hashing = provenance.HashingReader(f, path)  # hashed as it streams (noted whole if read to its end)
            yield io.BufferedReader(NonFiniteAsNull(BoundedReader(hashing, path)))
            hashing.done()
    except ijson.JSONError as exc:
        raise HanddataError(path, None, _yajl_reason(exc)) from None
    except UnicodeDecodeError as exc:
        raise HanddataError(path, None, f"not UTF-8 text (byte {exc.start})") from None
    except decimal.InvalidOperation:  # an exponent past Decimal's range, where ijson makes Decimals
        raise HanddataError(path, None, "malformed JSON (a number out of range)") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
