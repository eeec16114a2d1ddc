"""Paths read from source files: they name files under a root and must stay there (untrusted input)."""

from __future__ import annotations

from pathlib import Path, PurePosixPath, PureWindowsPath

from handdata.io.errors import HanddataError


def inside(root: Path, rel: str, named_in: str | Path | None, item: object = None) -> Path:
    """`root / rel` for a relative path that stays inside `root` (no `..`, not absolute, no drive); otherwise a
    HanddataError naming the file the path was read from (`named_in`)."""
    if not isinstance(rel, str) or not rel:
        raise HanddataError(named_in, item, f"expected a relative file path, got {rel!r}")
    rel = str(rel)  # a numpy string prints as np.str_(...)
    posix = PurePosixPath(rel.replace("\\", "/"))
    if posix.is_absolute() or PureWindowsPath(rel).drive or ".." in posix.parts or "\x00" in rel:
        raise HanddataError(named_in, item, f"path {rel!r} leaves the dataset root (absolute, or with '..')")
    return Path(root) / posix


def read_under(root: Path, rel: str, named_in: str | Path | None, item: object = None) -> bytes:
    """The bytes of the file `rel` names under `root` (a reference-mode image): the path must stay inside `root`
    as written (`inside`) and once resolved (a symbolic link out of it is refused); an unreadable file is a
    HanddataError naming it."""
    path = inside(root, rel, named_in, item)
    try:
        real = path.resolve(strict=True)
        if not real.is_relative_to(Path(root).resolve()):
            raise HanddataError(path, item, f"resolves to {real}, outside {root} (a symbolic link?): not read")
        return real.read_bytes()
    except OSError as exc:
        raise HanddataError(path, item, f"referenced file is not readable ({exc.strerror or exc})") from None


def locate(root: Path, marker: str, down: int = 3, up: int = 2, budget: int = 5000) -> Path | None:
    """A folder near `root` that holds `marker` (a relative path): root's parents up to `up` levels, then its
    subfolders breadth first up to `down` levels (at most `budget` folders looked at); None when there is none.
    For the error that says where ROOT should have pointed."""
    root = Path(root)
    for parent in list(root.parents)[:up]:
        if (parent / marker).exists():
            return parent
    frontier, seen = [root], 0
    for _ in range(down):
        nxt = []
        for folder in frontier:
            try:
                children = sorted(p for p in folder.iterdir() if p.is_dir() and not p.is_symlink())
            except OSError:
                continue
            for child in children:
                seen += 1
                if (child / marker).exists():
                    return child
                if seen >= budget:
                    return None
                nxt.append(child)
        frontier = nxt
    return None
