"""handdata: egocentric 3D hand-pose datasets as one kind of Parquet shard.

    import handdata
    summary = handdata.convert("arctic", "arctic_data/data", "out/arctic_p2", protocol="p2", workers=8)
    ds = handdata.open("out/arctic_p2")
    ds[0]["right_joints_3d"]        # (21, 3) float32, metres, camera frame, mano21
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

__version__ = "0.1.0"

from handdata.errors import HanddataError  # noqa: E402

__all__ = ["HanddataError", "__version__", "convert", "open"]


def convert(source: str, root: str | Path, out: str | Path, *, workers: int | None = None, executor: str = "local",
            ray_address: str | None = None, images: str = "embed", on_error: str = "fail", overwrite: bool = False,
            limit: int | None = None, progress: bool = False, row_group_bytes: int | None = None,
            file_bytes: int | None = None, **options):
    """Convert the `source` dataset at `root` into a handdata dataset at `out` (the CLI's `handdata convert`).

    `options` are the source's own (e.g. protocol="p1" for ARCTIC), checked against its Options: an unknown
    keyword or a bad value raises HanddataError naming it. Returns a `RunSummary` (`.counts`, `.manifest`,
    `.errors`). The runner's own options are keyword arguments as on the command line.
    """
    from handdata.converters import get
    from handdata.run import convert as run_convert

    from handdata.shards import FILE_BYTES, ROW_GROUP_BYTES

    typed = get(source).Options.from_kwargs(**options)
    return run_convert(source, root, out, typed, workers=workers, executor=executor, ray_address=ray_address,
                       images=images, on_error=on_error, overwrite=overwrite, limit=limit, progress=progress,
                       row_group_bytes=row_group_bytes or ROW_GROUP_BYTES, file_bytes=file_bytes or FILE_BYTES)


def open(dataset: str | Path, layers: Sequence[str] | None = None, decode: bool = True):  # noqa: A001
    """A handdata dataset folder as a map-style dataset (`handdata.dataset.Dataset`)."""
    from handdata.dataset import Dataset

    return Dataset(dataset, layers=layers, decode=decode)
