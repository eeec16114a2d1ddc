"""The output folder of a run: what it holds, the lock, resume records, and what may be deleted.

A folder is one of: new (absent or empty); a finished handdata dataset (a readable manifest.json); an
unfinished run (OUT/_work/run.json written by handdata). Anything else is not ours and is refused before
anything in it changes: nothing is created (not even the lock), nothing deleted. `--overwrite` deletes only
what handdata wrote there: the files the old manifest lists (shards, label layers, the card), or, for an
unfinished run, its shard files and scratch space; a file handdata did not write is never touched.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from handdata.errors import HanddataError
from handdata.paths import inside
from handdata.shards import LABELS_DIR, MANIFEST, SHARDS_DIR, WORK_DIR, read_manifest, write_json_atomic

RUN_FILE = "run.json"
RUN_FORMAT = "handdata-run"
CARD = "README.md"
WORK_ENTRIES = {"lock", RUN_FILE, f".{RUN_FILE}.tmp", "scratch", "tmp", "units"}


@dataclass
class OutState:
    kind: str  # "new", "dataset" or "unfinished"
    manifest: dict | None = None
    run: dict | None = None


def inspect_out(out: Path) -> OutState:
    """What OUT holds, read without changing anything; HanddataError when it is not ours."""
    if out.exists() and not out.is_dir():
        raise HanddataError(out, None, "is a file, not a folder: give a folder for the dataset")
    if not out.exists():
        return OutState("new")
    try:
        children = {p.name for p in out.iterdir()}
    except PermissionError:
        raise HanddataError(out, None, "cannot list the folder (permission denied)") from None
    if not children:
        return OutState("new")
    if MANIFEST in children:
        manifest = read_manifest(out)
        stray = _stray_shards(out, manifest)
        if stray:
            raise HanddataError(out / SHARDS_DIR, None, f"holds files the manifest does not list ({', '.join(stray[:3])}"
                                f"{' ...' if len(stray) > 3 else ''}); remove them (readers of shards/*.parquet "
                                "would take them for rows)")
        return OutState("dataset", manifest=manifest)
    run_path = out / WORK_DIR / RUN_FILE
    if run_path.is_file():
        try:
            run = json.loads(run_path.read_text())
        except (ValueError, OSError, UnicodeDecodeError):
            run = None
        if isinstance(run, dict) and run.get("format") == RUN_FORMAT and isinstance(run.get("source"), dict):
            return OutState("unfinished", run=run)
    if children == {WORK_DIR} and set(os.listdir(out / WORK_DIR)) <= WORK_ENTRIES:
        return OutState("new")  # a run whose discovery failed: only its own scratch space is there
    shown = ", ".join(sorted(children)[:3]) + (" ..." if len(children) > 3 else "")
    raise HanddataError(out, None, f"not empty and not a handdata dataset (holds {shown}); use an empty or new "
                        "folder (nothing here was changed)")


def _stray_shards(out: Path, manifest: dict) -> list[str]:
    folder = out / SHARDS_DIR
    if not folder.is_dir():
        return []
    listed = {Path(s.get("path", "")).name for s in manifest.get("shards", []) if isinstance(s, dict)}
    return sorted(p.name for p in folder.iterdir() if p.name not in listed)


class OutputLock:
    """Exclusive lock on a dataset folder (flock on OUT/_work/lock, released by the kernel if the process dies);
    a second writer is refused with a clear message."""

    def __init__(self, out: Path):
        self.path = out / WORK_DIR / "lock"
        self._fd: int | None = None

    def __enter__(self) -> "OutputLock":
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise HanddataError(self.path.parent.parent, None, f"cannot write here ({exc.strerror})") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            holder = self.path.read_text().strip() or "another process"
            raise HanddataError(self.path.parent.parent, None,
                                f"another handdata run ({holder}) is writing here; wait for it or use another OUT") from None
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"pid {os.getpid()}".encode())
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)


def clear(out: Path, state: OutState) -> None:
    """--overwrite: delete what handdata wrote in OUT (under the lock), leaving OUT as a new folder would be."""
    if state.kind == "dataset":
        manifest_path = out / MANIFEST
        for shard in state.manifest.get("shards", []):
            path = inside(out, shard.get("path"), manifest_path)
            if path.parent == out / SHARDS_DIR:
                path.unlink(missing_ok=True)
        for name, layer in (state.manifest.get("layers") or {}).items():
            for shard in layer.get("shards", []):
                path = inside(out, shard.get("path"), manifest_path)
                if path.parent == out / LABELS_DIR / name:
                    path.unlink(missing_ok=True)
            _remove_empty(out / LABELS_DIR / name)
        if state.manifest.get("card"):
            (out / CARD).unlink(missing_ok=True)
        manifest_path.unlink()
    elif state.kind == "unfinished":  # the run file proves these are ours
        for path in (out / SHARDS_DIR).glob("*.parquet"):
            path.unlink()
        (out / CARD).unlink(missing_ok=True)
    for name in (SHARDS_DIR, LABELS_DIR):
        _remove_empty(out / name)
    clear_work(out)


def _remove_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:  # absent, or holds what is not ours
        pass


def clear_work(out: Path) -> None:
    """Empty OUT/_work but for the lock (scratch space, unit records, the run file)."""
    work = out / WORK_DIR
    if not work.is_dir():
        return
    for child in work.iterdir():
        if child.name != "lock":
            shutil.rmtree(child) if child.is_dir() else child.unlink()


def write_run_file(out: Path, source: dict) -> None:
    write_json_atomic(out / WORK_DIR / RUN_FILE, {"format": RUN_FORMAT, "source": source})


def unit_records(out: Path, state: OutState) -> dict[str, dict]:
    """Finished units of earlier runs (the manifest's and OUT/_work/units/), each kept only while every shard it
    names is there with its size."""
    records: dict[str, dict] = {}
    if state.manifest is not None:
        records.update({u["id"]: u for u in state.manifest.get("units", []) if isinstance(u, dict) and "id" in u})
    for path in sorted((out / WORK_DIR / "units").glob("*.json")):
        try:
            record = json.loads(path.read_text())
            records[record["id"]] = record
        except (ValueError, KeyError, TypeError, OSError):
            continue  # a torn or foreign record: that unit is converted again
    return {uid: r for uid, r in records.items() if _shards_present(out, r)}


def _shards_present(out: Path, record: dict) -> bool:
    try:
        paths = [(inside(out, s["path"], None), s["bytes"]) for s in record["shards"]]
        return all(path.is_file() and path.stat().st_size == size for path, size in paths)
    except (HanddataError, KeyError, TypeError, OSError):
        return False


def discard_unfinished(out: Path, created: bool) -> None:
    """After a failed run in a folder that was new: when no unit finished (nothing to resume), remove the scratch
    space, and OUT itself when this run created it and it is empty again. Finished units stay for a resume."""
    work = out / WORK_DIR
    if any((work / "units").glob("*.json")) or any((out / SHARDS_DIR).glob("*")):
        return
    shutil.rmtree(work, ignore_errors=True)
    _remove_empty(out / SHARDS_DIR)
    if created:
        _remove_empty(out)
