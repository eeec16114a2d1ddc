"""Where a run's OUT lives: a local folder, or any pyarrow.fs file system (s3://, gs://, hdfs://, mock://).

A run reads and writes OUT only through a Store, by paths relative to OUT ('manifest.json', 'shards/x.parquet').
Shard files are always written to a local folder first (`tmp_dir`) and `put` into place when finished:
- LocalStore: OUT is a folder here (a path, or a file:// URI). `tmp_dir` is OUT/_work/tmp, on the same file
  system, so `put` is an os.replace (atomic); the lock is flock (released by the kernel when the process dies);
- ArrowStore: OUT is a pyarrow.fs URI. `tmp_dir` is a local temporary folder; `put` uploads to `<rel>.partial` and
  moves it into place (object stores show an object whole or not at all); JSON files likewise. The lock is an
  object `_work/lock` naming host and pid: a lock left by a killed run on this host is taken over, one held from
  another host is refused with how to clear it.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import logging
import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path, PurePosixPath
from typing import Iterator

from handdata.dataset.layout import WORK_DIR, dataset_file, is_uri, location  # noqa: F401 (location: also here)
from handdata.io.atomic import json_bytes, stream_digest, write_atomic
from handdata.io.errors import HanddataError, first_line
from handdata.io.paths import open_regular

log = logging.getLogger(__name__)


def local_root(location: str | Path, what: str = "dataset root") -> Path:
    """ROOT as a local path: a path, or a file:// URI. Converters read ROOT with numpy, zipfile and OpenCV, which
    need files: another URI is refused with what to do instead."""
    if not is_uri(location):
        return Path(location)
    filesystem, path = _resolve(str(location))
    if type(filesystem).__name__ == "LocalFileSystem":
        return Path(path)
    raise HanddataError(location, None, f"the {what} must be a folder every worker can read (a local path, NFS, or "
                                        f"the bucket mounted, e.g. with mountpoint-s3 or gcsfuse); OUT may be a URI")


def _resolve(uri: str):
    """(file system, path) of a URI whose path names one place: a `..`, `.` or empty segment is refused, so that
    `s3://bkt/safe/../victim` never reaches `victim/` (an object store takes the segments literally, or folds them
    where the URI's reader did not look). One trailing `/` is dropped."""
    filesystem, path = _from_uri(uri)
    segments = path.rstrip("/").split("/")
    if path.startswith("/"):
        segments = segments[1:]  # a local absolute path
    if not path.strip("/") or any(s in ("", ".", "..") for s in segments):
        raise HanddataError(uri, None, f"the URI's path {path!r} has an empty, '.' or '..' segment: give the "
                                       "prefix itself (s3://bucket/prefix)")
    return filesystem, path.rstrip("/") if path != "/" else path


def _from_uri(uri: str):
    import pyarrow.fs as pafs

    try:
        return pafs.FileSystem.from_uri(uri)
    except (ValueError, OSError) as exc:  # pyarrow.lib.ArrowInvalid is a ValueError
        raise HanddataError(uri, None, f"not a usable file system URI ({first_line(exc)})") from None


def open_store(location: str | Path) -> "LocalStore | ArrowStore":
    if not is_uri(location):
        return LocalStore(Path(location))
    filesystem, path = _resolve(str(location))
    if type(filesystem).__name__ == "LocalFileSystem":
        return LocalStore(Path(path))
    return ArrowStore(filesystem, path, str(location))


class LocalStore:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.display = self.path
        self.tmp_dir = self.path / WORK_DIR / "tmp"
        self.scratch_dir = self.path / WORK_DIR / "scratch"

    def _p(self, rel: str) -> Path:
        return self.path / rel if rel else self.path

    def kind(self, rel: str = "") -> str:
        """'missing', 'file' or 'dir'."""
        p = self._p(rel)
        return "dir" if p.is_dir() else "file" if p.exists() else "missing"

    def listdir(self, rel: str = "") -> list[str]:
        try:
            return sorted(os.listdir(self._p(rel)))
        except (FileNotFoundError, NotADirectoryError):
            return []
        except PermissionError:
            raise HanddataError(self._p(rel), None, "cannot list the folder (permission denied)") from None

    def is_link(self, rel: str) -> bool:
        return self._p(rel).is_symlink()

    def read_bytes(self, rel: str) -> bytes | None:
        """The file's bytes (a regular file inside OUT: handdata.io.paths), None when it is not there."""
        try:
            with open_regular(self._p(rel), self.path) as f:
                return f.read()
        except (FileNotFoundError, NotADirectoryError):
            return None

    def size(self, rel: str) -> int | None:
        try:
            p = self._p(rel)
            return p.stat().st_size if p.is_file() else None
        except OSError:
            return None

    def makedirs(self, rel: str = "") -> None:
        self._p(rel).mkdir(parents=True, exist_ok=True)

    def write_atomic(self, rel: str, data: bytes) -> None:
        """Written to a temporary file beside it, synced, and renamed into place (handdata.io.atomic)."""
        write_atomic(self._p(rel), data)

    def write_json(self, rel: str, value: dict) -> None:
        self.write_atomic(rel, json_bytes(value))

    def put(self, local: Path, rel: str) -> None:
        os.replace(local, self._p(rel))

    def open_input(self, rel: str):
        """A file of the dataset, for reading: inside OUT as named and once resolved (no link out), and a regular
        file (handdata.io.paths; HanddataError otherwise)."""
        path = dataset_file(self.path, rel)
        try:
            return open_regular(path, self.path)
        except OSError as exc:
            raise HanddataError(path, None, f"cannot be read ({exc.strerror or exc})") from None

    def source(self, rel: str):
        """What pyarrow reads a dataset file from: its local path (memory-mappable), checked as open_input
        (dataset_file: inside OUT once resolved, and a regular file where it exists)."""
        return dataset_file(self.path, rel)

    def sha256(self, rel: str) -> str:
        with self.open_input(rel) as f:
            return stream_digest(f)

    def staging(self, rel: str) -> Path:
        """A new, empty local folder in which to build the folder `rel` (beside it: the same file system)."""
        folder = self._p(rel)
        fresh = folder.with_name(f".{folder.name}.new")
        if fresh.is_symlink():  # a planted link: removed, never followed
            fresh.unlink()
        shutil.rmtree(fresh, ignore_errors=True)
        fresh.mkdir(parents=True)
        return fresh

    def commit_folder(self, staged: Path, rel: str) -> None:
        """`staged` takes the place of folder `rel` in one step where the system allows (renameat2
        RENAME_EXCHANGE on Linux), and the old folder is removed."""
        folder = self._p(rel)
        if not folder.exists():
            os.rename(staged, folder)
            return
        if not _exchange(staged, folder):
            old = folder.with_name(f".{folder.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.rename(folder, old)
            os.rename(staged, folder)
            os.rename(old, staged)
        shutil.rmtree(staged, ignore_errors=True)  # the old folder, after the exchange

    def discard_staging(self, staged: Path) -> None:
        shutil.rmtree(staged, ignore_errors=True)

    def delete(self, rel: str) -> None:
        self._p(rel).unlink(missing_ok=True)

    def remove_tree(self, rel: str) -> None:
        shutil.rmtree(self._p(rel), ignore_errors=True)

    def remove_if_empty(self, rel: str = "") -> None:
        try:
            self._p(rel).rmdir()
        except OSError:  # absent, or holds what is not ours
            pass

    def lock(self):
        return OutputLock(self.path)

    def close(self) -> None:
        pass


class ArrowStore:
    def __init__(self, filesystem, base: str, uri: str):
        self.fs, self.base, self.display = filesystem, base.rstrip("/"), uri.rstrip("/")
        self._tmp: Path | None = None

    @property
    def tmp_dir(self) -> Path:
        if self._tmp is None:
            self._tmp = Path(tempfile.mkdtemp(prefix="handdata-out-"))
        return self._tmp / "tmp"

    @property
    def scratch_dir(self) -> Path:
        return self.tmp_dir.parent / "scratch"

    def _p(self, rel: str) -> str:
        if not rel:
            return self.base
        if any(s in ("", ".", "..") for s in rel.split("/")):  # names the code makes, or a manifest's, checked too
            raise HanddataError(f"{self.display}/{rel}", None, "a path with an empty, '.' or '..' segment: not used")
        return f"{self.base}/{rel}"

    def _info(self, rel: str):
        import pyarrow.fs as pafs

        info = self.fs.get_file_info(self._p(rel))
        return {pafs.FileType.NotFound: "missing", pafs.FileType.Directory: "dir"}.get(info.type, "file"), info

    def kind(self, rel: str = "") -> str:
        return self._info(rel)[0]

    def listdir(self, rel: str = "") -> list[str]:
        import pyarrow.fs as pafs

        if self.kind(rel) != "dir":
            return []
        infos = self.fs.get_file_info(pafs.FileSelector(self._p(rel), recursive=False))
        return sorted(PurePosixPath(i.path).name for i in infos)

    def is_link(self, rel: str) -> bool:
        return False  # object stores have none

    def read_bytes(self, rel: str) -> bytes | None:
        if self.kind(rel) != "file":
            return None
        with self.fs.open_input_stream(self._p(rel)) as f:
            return f.read()

    def size(self, rel: str) -> int | None:
        kind, info = self._info(rel)
        return info.size if kind == "file" else None

    def makedirs(self, rel: str = "") -> None:
        self.fs.create_dir(self._p(rel), recursive=True)

    def write_atomic(self, rel: str, data: bytes) -> None:
        partial = self._p(rel) + ".partial"
        with self.fs.open_output_stream(partial) as f:
            f.write(data)
        self.fs.move(partial, self._p(rel))

    def write_json(self, rel: str, value: dict) -> None:
        self.write_atomic(rel, json_bytes(value))

    def put(self, local: Path, rel: str) -> None:
        """Upload a finished local file into place (a .partial object first, then moved), then delete it here."""
        partial = self._p(rel) + ".partial"
        with open(local, "rb") as src, self.fs.open_output_stream(partial) as dst:
            shutil.copyfileobj(src, dst, 8 << 20)
        self.fs.move(partial, self._p(rel))
        os.unlink(local)

    def open_input(self, rel: str):
        """A random-access file (ranged reads) of the object `rel`."""
        return self.fs.open_input_file(self._p(rel))

    def source(self, rel: str):
        return self.open_input(rel)

    def sha256(self, rel: str) -> str:
        with self.fs.open_input_stream(self._p(rel)) as f:
            return stream_digest(f)

    def staging(self, rel: str) -> Path:
        """A new, empty local folder in which to build the folder `rel` (uploaded by commit_folder)."""
        return Path(tempfile.mkdtemp(prefix="handdata-stage-", dir=self.tmp_dir.parent))

    def commit_folder(self, staged: Path, rel: str) -> None:
        """Every file of `staged` uploaded into folder `rel` (each object whole, `put`), then the objects of `rel`
        it does not hold deleted. Not one step, as no object store renames a folder: the manifest, written
        after, is what names the files a reader takes."""
        names = sorted(p.name for p in staged.iterdir())
        self.makedirs(rel)
        for name in names:
            self.put(staged / name, f"{rel}/{name}")
        for name in self.listdir(rel):
            if name not in names:
                self.delete(f"{rel}/{name}")
        shutil.rmtree(staged, ignore_errors=True)

    def discard_staging(self, staged: Path) -> None:
        shutil.rmtree(staged, ignore_errors=True)

    def delete(self, rel: str) -> None:
        if self.kind(rel) == "file":
            self.fs.delete_file(self._p(rel))

    def remove_tree(self, rel: str) -> None:
        if self.kind(rel) == "dir":
            self.fs.delete_dir(self._p(rel))

    def remove_if_empty(self, rel: str = "") -> None:
        if self.kind(rel) == "dir" and not self.listdir(rel):
            self.fs.delete_dir(self._p(rel))

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        rel = f"{WORK_DIR}/lock"
        me = {"host": socket.gethostname(), "pid": os.getpid()}
        held = self.read_bytes(rel)
        if held is not None:
            try:
                holder = json.loads(held)
            except ValueError:
                holder = {}
            stale = holder.get("host") == me["host"] and not _alive(holder.get("pid"))
            if not stale:
                raise HanddataError(self.display, None, f"another handdata run (host {holder.get('host')}, pid "
                                    f"{holder.get('pid')}) holds it; if none is running, delete {self._p(rel)}")
            log.warning("%s: taking over the lock of a run that ended without releasing it (pid %s)",
                        self.display, holder.get("pid"))
        self.makedirs(WORK_DIR)
        self.write_json(rel, me)
        try:
            yield None
        finally:
            self.delete(rel)

    def close(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


def _alive(pid) -> bool:
    if not isinstance(pid, int):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _exchange(a: Path, b: Path) -> bool:
    """renameat2(RENAME_EXCHANGE): swap two paths atomically (Linux 3.15+, glibc 2.28+); False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


class OutputLock:
    """Exclusive lock on a dataset folder (flock on OUT/_work/lock, released by the kernel if the process dies);
    a second writer is refused with a clear message. The lock file is opened without following a link, and
    removed (with an empty _work/) when the holder is done, so a finished folder holds no lock file."""

    def __init__(self, out: Path):
        self.path = out / WORK_DIR / "lock"
        self._fd: int | None = None

    def __enter__(self) -> "OutputLock":
        for _ in range(3):  # the file a holder removed as we opened it is not the lock: open the new one
            self._fd = self._open()
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(self._fd)
                self._fd = None
                try:
                    holder = self.path.read_text().strip() or "another process"
                except OSError:
                    holder = "another process"
                raise HanddataError(self.path.parent.parent, None, f"another handdata run ({holder}) is writing "
                                    "here; wait for it or use another OUT") from None
            try:
                same = os.fstat(self._fd).st_ino == os.stat(self.path, follow_symlinks=False).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(self._fd, 0)
                os.write(self._fd, f"pid {os.getpid()}".encode())
                return self
            os.close(self._fd)
            self._fd = None
        raise HanddataError(self.path.parent.parent, None, "its lock file keeps changing: another handdata run?")

    def _open(self) -> int:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise HanddataError(self.path, None, "is a symbolic link: not followed") from None
            raise HanddataError(self.path.parent.parent, None, f"cannot write here ({exc.strerror})") from None

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            try:
                os.unlink(self.path)  # still holding it: no one else can have taken it
                self.path.parent.rmdir()  # _work/, when nothing else is left in it
            except OSError:
                pass
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
