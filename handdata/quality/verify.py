"""`handdata verify SOURCE DOWNLOADS [--checksums FILE]`: is a download whole and unchanged?

With the release's own integrity list (formats/evaluation.md §8), every listed file is checked, each one
named when it is missing, truncated (shorter than its listed size, where the list gives sizes), different
(another hash, or another size) or unreadable, and files under DOWNLOADS that the list does not name are extra:
- ARCTIC `bash/assets/checksum.json` and OakInk `docs/checksum.json`: {"<path>": sha256 hex}, paths relative to the
  download folder (ARCTIC's with a leading "/": `/data/cropped_images_zips/s01/box_grab_01.zip`);
- HOT3D's CDN file (`Hot3DAria_download_urls.json`): {"sequences": {seq: {type: {"filename", "sha1sum"}}}}, the
  archives as downloaded, `<seq>/<filename>` (its downloader checks SHA-1, then extracts and deletes them);
- Ego-Exo4D's `manifest.json`: [{"uid", "paths": [{"relative_path", "size"}]}]: sizes only, as its downloader.
Without a list the release publishes none (H2O, AssemblyHands, EpicHands, HInt): the converter's own discovery
is run over DOWNLOADS for each split, and what it finds missing or unreadable is reported (a weaker check: image
bytes are read at conversion).
Hashes are computed in parallel over files (threads: hashlib releases the GIL), with a progress bar; a cache keyed by
(path, size, mtime) in ~/.cache/handdata/verify/ makes a second run cost a stat per file.
"""

from __future__ import annotations

import hashlib
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from handdata.io.atomic import file_digest, write_json_atomic
from handdata.io.errors import HanddataError
from handdata.io.fields import Int, Optional, Record, Str, check
from handdata.io.jsonfiles import parse, read_json
from handdata.io.paths import confined, inside, stat_regular

log = logging.getLogger(__name__)
HEX = {"sha256": 64, "sha1": 40}


@dataclass(frozen=True)
class Expected:
    rel: str  # path under DOWNLOADS
    algorithm: str | None  # sha256 | sha1 | None (size only)
    digest: str | None
    size: int | None


@dataclass
class VerifyReport:
    source: str
    root: Path
    kind: str  # which list was used, or "discovery"
    listed: int
    problems: list[dict] = field(default_factory=list)  # {"path", "status", "detail"}
    purposes: dict[str, int] = field(default_factory=dict)  # what the listed files are for (ARCTIC)
    cached: int = 0
    hashed_bytes: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


MAX_SIZE = 1 << 50  # bytes: no file of a download is a petabyte
HOT3D_ENTRY = Record(filename=Str(), sha1sum=Str())
EGOEXO_PATH = Record(relative_path=Str(), size=Optional(Int(0, MAX_SIZE)))


def read_checksums(path: Path) -> tuple[str, list[Expected]]:
    """(kind, expected files) of a release's integrity list; an unknown shape, or an entry of the known shape that
    holds something else (a size that is not a whole number of bytes, a sequence that is not an object), is an
    error naming the file and the entry."""
    value = read_json(path, "checksum list")
    if isinstance(value, dict) and isinstance(value.get("sequences"), dict):
        out = []
        for seq, types in value["sequences"].items():
            if not isinstance(types, dict):
                raise HanddataError(path, f"sequences.{seq}", "expected {type: {filename, sha1sum}}")
            for kind, entry in types.items():
                entry = check(HOT3D_ENTRY, entry, path, f"sequences.{seq}.{kind}")
                out.append(Expected(f"{seq}/{entry['filename']}", "sha1", _hex(entry["sha1sum"], "sha1", path, seq),
                                    None))
        return "hot3d", out
    if isinstance(value, dict) and value and all(isinstance(v, str) for v in value.values()):
        return ("arctic" if all(k.startswith("/") for k in value) else "oakink"), [
            Expected(k.lstrip("/"), "sha256", _hex(v, "sha256", path, k), None) for k, v in value.items()]
    if isinstance(value, list) and all(isinstance(t, dict) and isinstance(t.get("paths"), list) for t in value):
        out = []
        for k, take in enumerate(value):
            for j, item in enumerate(take["paths"]):
                item = check(EGOEXO_PATH, item, path, f"[{k}] (uid {take.get('uid')}) paths[{j}]")
                out.append(Expected(item["relative_path"], None, None, item["size"]))
        return "egoexo4d", out
    raise HanddataError(path, None, "not a checksum list handdata knows (ARCTIC/OakInk {path: sha256}, HOT3D's "
                        "download-URL JSON, Ego-Exo4D's manifest.json)")


def _hex(value, algorithm: str, path: Path, item: str) -> str:
    if not (isinstance(value, str) and len(value) == HEX[algorithm] and all(c in "0123456789abcdefABCDEF" for c in value)):
        raise HanddataError(path, item, f"not a {algorithm} hex digest: {str(value)[:80]!r}")
    return value.lower()


def arctic_purpose(rel: str) -> str:
    """What ARCTIC's converter does with a file of its checksum list (arctic@49f3eb4 scripts_data/unzip_download.py)."""
    parts = rel.split("/")
    if len(parts) == 4 and parts[1] == "cropped_images_zips":
        return "images, --image-set cropped (read as zips or extracted)"
    if len(parts) == 4 and parts[1] == "images_zips":
        return "images, --image-set full (read as zips or extracted)"
    return {"data/meta.zip": "meta/misc.json: cameras and offsets (needed)",
            "data/splits.zip": "splits/{p1,p2}_{train,val}.npy (needed, or --processed)",
            "data/splits_json.zip": "splits_json/ (with --processed)",
            "data/raw_seqs.zip": "raw_seqs/ (ARCTIC's process_seqs.py input; not read)"}.get(rel, "not read by the converter")


class HashCache:
    """sha digests keyed by (absolute path, size, mtime_ns, algorithm), in one JSON file per DOWNLOADS folder."""

    def __init__(self, root: Path):
        base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "handdata" / "verify"
        self.path = base / (hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:16] + ".json")
        try:
            self.entries = parse(self.path.read_bytes(), self.path) if self.path.is_file() else {}
        except (OSError, ValueError, HanddataError) as exc:  # damaged: the cache only saves work, it is rebuilt
            log.warning("the verify cache %s is unreadable (%s): ignored, and rewritten", self.path, exc)
            self.entries = {}
        if not isinstance(self.entries, dict):
            log.warning("the verify cache %s is not an object: ignored, and rewritten", self.path)
            self.entries = {}
        self.changed = False

    @staticmethod
    def key(path: Path, stat: os.stat_result, algorithm: str) -> str:
        return f"{algorithm}:{stat.st_size}:{stat.st_mtime_ns}:{path}"

    def get(self, key: str) -> str | None:
        value = self.entries.get(key)
        return value if isinstance(value, str) else None

    def put(self, key: str, digest: str) -> None:
        self.entries[key] = digest
        self.changed = True

    def save(self) -> None:
        if self.changed:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                write_json_atomic(self.path, self.entries, indent=None)
            except (OSError, HanddataError) as exc:
                log.warning("the verify cache %s could not be written (%s): the next run hashes again", self.path, exc)


def verify(source: str, downloads: str | Path, checksums: str | Path | None = None, workers: int | None = None,
           progress: bool = False) -> VerifyReport:
    root = Path(downloads)
    if not root.is_dir():
        raise HanddataError(root, None, "not a folder")
    if checksums is None:
        return _by_discovery(source, root)
    kind, expected = read_checksums(Path(checksums))
    report = VerifyReport(source, root, kind, len(expected))
    if kind == "arctic":
        for e in expected:
            purpose = arctic_purpose(e.rel)
            report.purposes[purpose] = report.purposes.get(purpose, 0) + 1
    cache = HashCache(root)
    to_hash = []
    for e in expected:
        try:  # a listed path stays inside DOWNLOADS, as written and once resolved, and names a regular file
            path = inside(root, e.rel, checksums, e.rel)
            stat = stat_regular(path, root)
        except HanddataError as exc:
            report.problems.append({"path": e.rel, "status": "refused", "detail": exc.reason})
            continue
        except FileNotFoundError:
            report.problems.append({"path": e.rel, "status": "missing", "detail": "listed, not downloaded"})
            continue
        except OSError as exc:
            report.problems.append({"path": e.rel, "status": "unreadable", "detail": exc.strerror})
            continue
        if e.size is not None and stat.st_size != e.size:
            status = "truncated" if stat.st_size < e.size else "different"
            report.problems.append({"path": e.rel, "status": status, "detail": f"{stat.st_size} bytes, listed {e.size}"})
            continue
        if e.algorithm is None:
            continue
        key = cache.key(path, stat, e.algorithm)
        known = cache.get(key)
        if known is not None:
            report.cached += 1
            if known != e.digest:
                report.problems.append({"path": e.rel, "status": "different", "detail": f"{e.algorithm} {known}, listed {e.digest}"})
            continue
        to_hash.append((e, path, key, stat.st_size))
    total = sum(size for *_, size in to_hash)
    with tqdm(total=total, unit="B", unit_scale=True, desc="verify", disable=None if progress else True) as bar, \
            ThreadPoolExecutor(max_workers=max(1, workers or os.cpu_count() or 1)) as pool:
        futures = [(item, pool.submit(file_digest, item[1], item[0].algorithm)) for item in to_hash]
        for (e, path, key, size), future in futures:
            try:
                digest = future.result()
            except HanddataError as exc:  # replaced by a FIFO or a link since it was looked at
                report.problems.append({"path": e.rel, "status": "refused", "detail": exc.reason})
                continue
            except OSError as exc:
                report.problems.append({"path": e.rel, "status": "unreadable", "detail": exc.strerror or str(exc)})
                continue
            bar.update(size)
            report.hashed_bytes += size
            cache.put(key, digest)
            if digest != e.digest:
                report.problems.append({"path": e.rel, "status": _damage(path),
                                        "detail": f"{e.algorithm} {digest}, listed {e.digest}"})
    cache.save()
    listed = {e.rel for e in expected}
    for path in _files(root):
        rel = path.relative_to(root).as_posix()
        if rel not in listed:
            report.problems.append({"path": rel, "status": "extra", "detail": "not in the list"})
    report.problems.sort(key=lambda p: (p["status"], p["path"]))
    return report


def _damage(path: Path) -> str:
    """A zip whose end (its central directory) is gone was cut short; any other mismatch is a different file."""
    import zipfile

    if path.suffix == ".zip" and not zipfile.is_zipfile(path):
        return "truncated"
    return "different"


def _files(root: Path):
    """Regular files under root, not following links (a link is not part of a download)."""
    for folder, dirs, files in os.walk(root, followlinks=False):
        for name in files:
            path = Path(folder) / name
            if not path.is_symlink() and not name.startswith(".handdata"):
                yield path


def _by_discovery(source: str, root: Path) -> VerifyReport:
    """No published list: run the converter's discovery for each split and report what it finds missing."""
    import tempfile
    from enum import Enum

    from handdata.converters import get
    from handdata.core.context import Context
    from handdata.core.options import OnError

    converter = get(source)
    default = getattr(converter.Options(), "split", None) if _constructs(converter) else None
    splits = [m.value for m in type(default)] if isinstance(default, Enum) else [None]
    report = VerifyReport(source, root, "discovery", 0)
    for split in splits:
        try:
            options = converter.Options(split=split) if split is not None else converter.Options()
        except HanddataError:
            continue  # a split the source refuses (ARCTIC's hidden test)
        with tempfile.TemporaryDirectory(prefix="handdata-verify-") as scratch:
            ctx = Context(on_error=OnError.skip, scratch=Path(scratch), select=lambda ids: set())  # extract nothing
            try:
                with confined(root):  # what discovery reads stays in DOWNLOADS, as in a conversion
                    units = converter.units(root, options, ctx)
            except HanddataError as exc:
                if exc.path is None:  # an option the source needs (EpicHands' --keypoints): not the download's fault
                    raise HanddataError(None, None, f"verify {source} without --checksums runs its discovery, which "
                                        f"needs options: {exc.reason}") from None
                report.problems.append({"path": exc.path, "status": "missing",
                                        "detail": f"split {split}: {exc.reason}"})
                continue
        report.purposes[f"split {split}: units found"] = len(units)
        report.listed += len(units)
        for error in ctx.errors:
            report.problems.append({"path": error.get("file") or str(root), "status": "missing",
                                    "detail": f"split {split}: {error.get('reason')}"})
    if not report.listed and not report.problems:  # nothing of the source here: not a download that holds
        explain = getattr(converter, "explain_empty", None)
        hint = explain(root, converter.Options()) if explain is not None and _constructs(converter) else None
        report.problems.append({"path": str(root), "status": "missing", "detail": "the converter's discovery finds "
                                f"nothing of {source} here, in any split ({converter.ROOT_HELP.rstrip('.')})"
                                + (f"; {hint}" if hint else "")})
    return report


def _constructs(converter) -> bool:
    try:
        converter.Options()
        return True
    except HanddataError:
        return False
