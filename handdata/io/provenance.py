"""Provenance: every source file a conversion reads, with its size, mtime and a content hash computed while it is
read (not in a second pass), recorded per unit in the manifest; `changes` says which units' inputs changed since.

The readers of handdata.io note what they read while a `recording()` is open (one per unit in a worker, one for
discovery): whole-file reads (JSON, pickles, text) hash the bytes they hold; streamed JSON hashes as it streams;
files read in part (memory-mapped arrays, zip and tar archives whose members are read, videos) record size and
mtime only (`sha256` null), so a change there is judged by those two. Paths are recorded as the readers saw them
(absolute); the runner stores them relative to ROOT where they are under it.

Images are many, so a unit's are summarised: a digest of their (path, size, mtime) and their content. An image
embedded in the rows (--images embed) is its own record of content: the bytes in the unit's shards are the bytes
read, and the shard's sha256 in the manifest covers them, so it is noted `embedded` with its stat and not hashed
a second time; a unit whose images are all embedded records `"content": "embedded"`, one whose images had only
their headers read (--images reference) `"content": "headers"` (judged by size and mtime), and any other a
`content_digest` over each image's sha256. `validate --source` compares an embedded image whose stat moved with
the bytes in the shards (`image_changes`).
"""

from __future__ import annotations

import hashlib
import os
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Callable, Iterable, Iterator

from handdata.io.atomic import file_digest

EMBEDDED = "embedded"  # a unit's images record `content`: their bytes are the rows' own (image.bytes)
HEADERS = "headers"  # or: only their headers were read (--images reference), so size and mtime are what is known
_current: dict[str, dict] | None = None  # the open recording of this process (units run one at a time per process)


@contextmanager
def recording() -> Iterator[dict[str, dict]]:
    """Collect what is read inside the block: {path: {"size", "mtime_ns", "sha256" (or None)}}."""
    global _current
    previous, _current = _current, {}
    try:
        yield _current
    finally:
        _current = previous


def _stat(path: Path) -> dict | None:
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


def note(path: str | Path, data: bytes | memoryview | None = None, sha256: str | None = None,
         kind: str = "file", stat: os.stat_result | None = None, embedded: bool = False) -> None:
    """`path` was read: whole (`data`, hashed here; or its `sha256`), or in part (neither); `kind` "image" for the
    image files rows store or reference (summarised per unit, they are many); `stat`: the reader's own stat of
    it, when it made one (no second stat); `embedded`: read whole, its bytes stored verbatim in the rows (not
    hashed: the shard's own sha256 covers them)."""
    if _current is None:
        return
    entry = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns} if stat is not None else _stat(Path(path))
    if entry is None:
        return
    digest = sha256 if sha256 is not None else (hashlib.sha256(data).hexdigest() if data is not None else None)
    previous = _current.get(str(path))
    if previous is not None and previous.get("sha256") and digest is None:
        return  # read whole before: keep the hash
    _current[str(path)] = {**entry, "sha256": digest, "kind": kind, **({"embedded": True} if embedded else {})}


class HashingReader:
    """A binary file wrapper that hashes what passes through; `done()` notes the file (whole: it was read to its
    end; otherwise in part)."""

    def __init__(self, f: BinaryIO, path: str | Path):
        self._f, self._path, self._hash, self._read = f, path, hashlib.sha256(), 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self._hash.update(data)
        self._read += len(data)
        return data

    def readinto(self, buffer) -> int:
        n = self._f.readinto(buffer)
        self._hash.update(memoryview(buffer)[:n])
        self._read += n
        return n

    def readable(self) -> bool:
        return True

    def done(self) -> None:
        whole = self._f.read(1) == b""
        note(self._path, sha256=self._hash.hexdigest() if whole else None)


def summarise(inputs: dict[str, dict], root: Path) -> dict:
    """What a unit's manifest entry keeps: {"files": {path: {size, mtime_ns, sha256}}, "images": {count, bytes,
    stat_digest, and content_digest or content}}, paths relative to ROOT where they are under it. Images are
    summarised (a unit has thousands): `stat_digest` over their (path, size, mtime); when all are embedded in the
    rows, `"content": "embedded"` (their bytes are in the unit's shards); when only their headers were read
    (reference mode), `"content": "headers"` (judged by size and mtime); otherwise `content_digest` over (path,
    size, sha256)."""
    keyed = _keys(Path(root))
    files, images = {}, []
    embedded = True
    for path, entry in inputs.items():
        key = keyed(path)
        record = {k: entry[k] for k in ("size", "mtime_ns", "sha256")}
        if entry.get("kind") == "image":
            images.append((key, record))
            embedded = embedded and entry.get("embedded", False)
        else:
            files[key] = record
    images.sort()
    out: dict = {"files": dict(sorted(files.items()))}
    if images:
        out["images"] = {"count": len(images), "bytes": sum(r["size"] for _, r in images),
                         "stat_digest": _digest(f"{k}:{r['size']}:{r['mtime_ns']}" for k, r in images)}
        if embedded:
            out["images"]["content"] = EMBEDDED
        elif all(r["sha256"] is None for _, r in images):
            out["images"]["content"] = HEADERS
        else:  # an embedded image among others has no sha256 here (null, as a reference-mode image's)
            out["images"]["content_digest"] = _digest(f"{k}:{r['size']}:{r['sha256']}" for k, r in images)
    return out


def _keys(root: Path):
    """path -> its manifest key: relative to ROOT (POSIX) where it lies under it, else its real path. ROOT is
    resolved once; a path under ROOT as written (readers join ROOT and a relative path checked by io.paths.inside,
    and open it only where it resolves inside ROOT) is cut by prefix, without a system call: the key is the path
    the rows and validate --source name it by. Only the others are resolved (one walk each)."""
    real = root.resolve()
    prefixes = tuple(dict.fromkeys(p.rstrip(os.sep) + os.sep for p in (os.path.abspath(root), str(real))))

    def key(path: str) -> str:
        written = os.fspath(path)
        if ".." not in written.split(os.sep):  # a '..' after a link is not folded by name: resolved below
            written = os.path.abspath(written)
            for prefix in prefixes:
                if written.startswith(prefix):
                    return written[len(prefix):].replace(os.sep, "/")
        resolved = Path(path).resolve()
        return resolved.relative_to(real).as_posix() if resolved.is_relative_to(real) else str(resolved)

    return key


def _digest(lines) -> str:
    h = hashlib.sha256()
    for line in lines:
        h.update(line.encode() + b"\n")
    return h.hexdigest()


def _now(root: Path, rel: str) -> dict | str:
    """Size and mtime of the file `rel` names under ROOT as a conversion would read it (inside ROOT once resolved,
    a regular file: handdata.io.paths), or what keeps it from being read."""
    from handdata.io.errors import HanddataError
    from handdata.io.paths import inside, stat_regular

    try:
        st = stat_regular(inside(Path(root), rel, "manifest.json"), root)
    except HanddataError as exc:
        return exc.reason
    except OSError:
        return "missing"
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def image_changes(summary: dict, images: list[str], root: Path,
                  embedded: Callable[[], Iterable[tuple[str, bytes]]] | None = None) -> str | None:
    """What changed in a unit's images (their paths under ROOT, from its rows), or None. Where their stats moved,
    their content is compared: with the `content_digest` recorded, or, for images embedded in the rows
    (`"content": "embedded"`), with the bytes `embedded()` gives (path, bytes: the unit's rows, a row group at a
    time; the caller reads the shards)."""
    stats = []
    for rel in sorted(images):
        now = _now(root, rel)
        if isinstance(now, str):
            return f"image {rel}: {now}"
        stats.append((rel, now))
    if len(stats) != summary["count"]:
        return f"{len(stats)} images where {summary['count']} were read"
    if _digest(f"{k}:{s['size']}:{s['mtime_ns']}" for k, s in stats) == summary["stat_digest"]:
        return None
    if summary.get("content") == EMBEDDED:
        if embedded is None:
            raise ValueError("images embedded in the rows: their bytes are needed to compare")
        for rel, data in embedded():
            now = _read(root, rel)
            if isinstance(now, str):
                return f"image {rel}: {now}"
            if now != data:
                return f"image {rel}: content changed (not the bytes embedded in the rows)"
        return None
    if summary.get("content") == HEADERS:
        return "images modified (only their headers were read: judged by size and mtime)"
    content = _digest(f"{k}:{s['size']}:{file_digest(Path(root) / k)}" for k, s in stats)
    return None if content == summary["content_digest"] else "image content changed (sha256)"


def _read(root: Path, rel: str) -> bytes | str:
    """The bytes of the file `rel` names under ROOT, checked as `_now` checks it, or what keeps it from being read."""
    from handdata.io.errors import HanddataError
    from handdata.io.paths import inside, read_regular

    try:
        return read_regular(inside(Path(root), rel, "manifest.json"), root)
    except HanddataError as exc:
        return exc.reason
    except OSError:
        return "missing"


def changes(inputs: dict[str, dict], root: Path) -> list[tuple[str, str]]:
    """(path, what changed) for each recorded input that is not as it was: missing, another size, or another
    content (hashed again only where size or mtime moved; a file read in part is judged by size and mtime)."""
    from handdata.io.errors import HanddataError
    from handdata.io.paths import inside

    out = []
    for rel, entry in inputs.items():
        try:  # only what lies under ROOT is looked at: a manifest may not name files elsewhere to be read
            path = inside(Path(root), rel, "manifest.json", "provenance")
        except HanddataError:
            continue  # an input outside ROOT (e.g. --keypoints elsewhere): recorded, not checked here
        now = _now(root, rel)  # a link out of ROOT on the way, a FIFO, a device: named, never read
        if isinstance(now, str):
            out.append((rel, now))
            continue
        if now["size"] != entry.get("size"):
            out.append((rel, f"size {entry.get('size')} -> {now['size']} bytes"))
            continue
        if now["mtime_ns"] == entry.get("mtime_ns"):
            continue
        if entry.get("sha256"):
            if file_digest(path) != entry["sha256"]:
                out.append((rel, "content changed (sha256)"))
        else:
            out.append((rel, "modified (read in part: judged by its mtime)"))
    return out
