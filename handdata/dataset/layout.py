"""Where things are in a dataset folder (DESIGN.md §4): the names of its files and folders, the one rule by
which a path that a manifest lists becomes a file inside OUT (never outside it), and how a dataset argument names
its place (a local path, or a pyarrow.fs URI kept as a string).

    OUT/manifest.json  OUT/README.md (the card)  OUT/shards/  OUT/labels/<layer>/  OUT/_work/ (a run's, until done)
"""

from __future__ import annotations

from pathlib import Path

from handdata.io.errors import HanddataError

MANIFEST = "manifest.json"
CARD = "README.md"
SHARDS_DIR = "shards"
LABELS_DIR = "labels"
WORK_DIR = "_work"


def is_uri(location: str | Path) -> bool:
    return isinstance(location, str) and "://" in location


def location(value: str | Path) -> str | Path:
    """A dataset argument as given: a URI stays a string (a Path would fold its `//`), anything else is a Path."""
    return value if is_uri(value) else Path(value)


def listed_path(rel, named_in: str | Path | None) -> str:
    """A path a manifest lists (a shard, a layer file), relative to OUT and inside it (HanddataError otherwise)."""
    from handdata.io.paths import inside

    return inside(Path("/"), rel, named_in).relative_to("/").as_posix()


def dataset_file(folder: str | Path, rel, where: str | Path | None = None) -> Path:
    """The local file a manifest path names in dataset `folder`: inside it as written and once resolved (a
    symbolic link out of the folder is refused), and a regular file where it exists (handdata.io.paths);
    HanddataError otherwise. A missing file is left to the caller to name."""
    from handdata.io.paths import stat_regular

    folder = Path(folder)
    path = folder / listed_path(rel, where or folder / MANIFEST)
    try:
        stat_regular(path, folder)
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise HanddataError(path, None, f"cannot be read ({exc.strerror})") from None
    return path
