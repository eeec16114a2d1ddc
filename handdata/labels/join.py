"""Which frame row an image name from a detector or a released label file refers to.

Names are matched, in this order: as the row's image path relative to ROOT; by base name (also with the
Hands23 dataset's `EK_NNNN_` prefix taken off, which it puts before VISOR frame names); by the file names that
`handdata export-images` writes (the detector's usual input). A name that fits two rows is an error: a label
never lands on a row by chance.
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path, PurePosixPath

from handdata.io.errors import HanddataError
from handdata.core.file_names import export_names
from handdata.dataset.manifest import Manifest

HANDS23_EPIC_PREFIX = re.compile(r"^EK_\d{4}_(?=P\d+_\d+_frame_\d+\.jpg$)")  # formats §2.1: EK_0010_P04_101_frame_...


def base_names(name: str) -> list[str]:
    """The base names a detector's image name may stand for (its own, and without a Hands23 subset prefix)."""
    base = PurePosixPath(name.replace("\\", "/")).name
    stripped = HANDS23_EPIC_PREFIX.sub("", base)
    return [base] if stripped == base else [base, stripped]


class RowIndex:
    """Image names of a dataset's rows (row numbers in dataset order)."""

    def __init__(self, sample_ids: list[str], paths: list[str | None]):
        self.by_path: dict[str, list[int]] = defaultdict(list)
        self.by_base: dict[str, list[int]] = defaultdict(list)
        for row, path in enumerate(paths):
            if path:
                self.by_path[path].append(row)
                self.by_base[PurePosixPath(path).name].append(row)
        self.by_export = {name: row for row, name in enumerate(export_names(sample_ids).values())}
        self.sample_ids = sample_ids
        self.paths = [p for p in paths if p]

    @classmethod
    def of_dataset(cls, dataset, manifest: Manifest) -> "RowIndex":
        """The index of a dataset's rows, from its frame columns (sample ids and image paths only)."""
        from handdata.labels.layer import read_frame_columns

        ids, paths = [], []
        for _, _, table in read_frame_columns(dataset, manifest):
            ids += table.column("sample_id").to_pylist()
            paths += table.column("image_path").to_pylist()
        return cls(ids, paths)

    def nothing_matched(self, source: str | Path, names: list[str], what: str) -> HanddataError:
        """The error for a label file none of whose `names` is a row here: examples of both kinds of name."""
        theirs = ", ".join(repr(n) for n in sorted(names)[:2]) or "none"
        ours = ", ".join(repr(p) for p in self.paths[:2]) or "none"
        return HanddataError(source, None, f"no {what} names a row of this dataset ({len(names)} {what}s, e.g. "
                             f"{theirs}; its images are {ours}): the file of another dataset? (nothing was written)")

    def find(self, name: str, where: str) -> int | None:
        """The row `name` refers to, or None; HanddataError naming `where` when it fits several rows."""
        for rows in (self.by_path.get(name), *(self.by_base.get(b) for b in base_names(name))):
            if rows:
                if len(rows) > 1:
                    shown = ", ".join(self.sample_ids[r] for r in rows[:3])
                    raise HanddataError(where, name, f"fits {len(rows)} rows ({shown}); name the images by path or "
                                        "by the names export-images writes")
                return rows[0]
        stem = PurePosixPath(name).name.split(".")[0]
        return self.by_export.get(stem)
