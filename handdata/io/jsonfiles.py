"""Source JSON files, read whole or streamed (ijson), with errors that name the file and what was wrong."""

from __future__ import annotations

import io
import json
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import ijson

from handdata.io import provenance
from handdata.io.errors import HanddataError


def _yajl_reason(exc: Exception) -> str:
    """One line from a yajl error (bytes, several lines, with a caret drawing)."""
    detail = exc.args[0] if exc.args else ""
    if isinstance(detail, bytes):
        detail = detail.decode("utf-8", "replace")
    first = str(detail).strip().splitlines()[0].strip() if str(detail).strip() else type(exc).__name__
    if "invalid bytes in UTF8" in first:
        return "not UTF-8 text"
    return f"malformed JSON ({first})"


def read_json(path: str | Path, what: str = "file") -> Any:
    """The parsed file; HanddataError('missing <what>' / 'malformed JSON (...)' / 'not UTF-8') naming it."""
    try:
        data = Path(path).read_bytes()
        provenance.note(path, data)
        text = data.decode("utf-8")
        return json.loads(text)
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    except IsADirectoryError:
        raise HanddataError(path, None, f"is a folder, expected a JSON {what}") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise HanddataError(path, None, f"not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise HanddataError(path, None, f"malformed JSON ({exc.msg}, line {exc.lineno})") from None
    except RecursionError:
        raise HanddataError(path, None, "malformed JSON (nested too deeply)") from None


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
        f = open(path, "rb")
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
    try:
        with f:
            hashing = provenance.HashingReader(f, path)  # hashed as it streams (noted whole if read to its end)
            yield io.BufferedReader(NonFiniteAsNull(hashing))
            hashing.done()
    except ijson.JSONError as exc:
        raise HanddataError(path, None, _yajl_reason(exc)) from None
    except UnicodeDecodeError as exc:
        raise HanddataError(path, None, f"not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
