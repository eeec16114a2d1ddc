"""handdata: egocentric 3D hand-pose datasets as one kind of Parquet shard.

    import handdata
    summary = handdata.convert("arctic", "arctic_data/data", "out/arctic_p2", protocol="p2", workers=8)
    ds = handdata.open("out/arctic_p2")
    ds[0]["right_joints_3d"]        # (21, 3) float32, metres, camera frame, mano21
    handdata.write_predictions("pred.parquet", ids, right_joints_3d=joints)  # (n, 21, 3), NaN: no prediction
    report = handdata.evaluate("out/arctic_p2", "pred.parquet", protocol="all", workers=8)

The import is light (numpy, pyarrow and the rest load when a function is first called).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

__version__ = "0.1.0"

from handdata.io.errors import HanddataError  # noqa: E402

__all__ = ["HanddataError", "__version__", "convert", "evaluate", "open", "write_predictions"]


def convert(source: str, root: str | Path, out: str | Path, *, row_group_bytes: int | None = None,
            file_bytes: int | None = None, **options):
    """Convert the `source` dataset at `root` into a handdata dataset at `out` (the CLI's `handdata convert`).

    `options` are the source's own (e.g. protocol="p1" for ARCTIC), checked against its Options, and the run's
    (workers, executor, ray_address, images, on_error, overwrite, limit, progress: RunOptions); an unknown keyword
    or a bad value raises HanddataError naming it. Returns a `RunSummary` (`.counts`, `.manifest`, `.errors`).
    """
    import dataclasses

    from handdata.converters import get
    from handdata.core.options import RunOptions
    from handdata.dataset.shards import FILE_BYTES, ROW_GROUP_BYTES
    from handdata.execution.convert import convert as run_convert

    run_fields = {f.name for f in dataclasses.fields(RunOptions)}
    run = RunOptions(**{k: v for k, v in options.items() if k in run_fields})
    typed = get(source).Options.from_kwargs(**{k: v for k, v in options.items() if k not in run_fields})
    return run_convert(get(source), root, out, typed, run, row_group_bytes=row_group_bytes or ROW_GROUP_BYTES,
                       file_bytes=file_bytes or FILE_BYTES)


def open(dataset: str | Path, layers: Sequence[str] | None = None, decode: bool = True,  # noqa: A001
         root: str | Path | None = None):
    """A handdata dataset folder as a map-style dataset (`handdata.dataset.open.Dataset`); `root`: where the
    source tree of an `--images reference` dataset is now, when it has moved since the conversion."""
    from handdata.dataset.open import Dataset

    return Dataset(dataset, layers=layers, decode=decode, root=root)


def evaluate(dataset: str | Path, predictions, protocol: str = "handdata", by: str | None = None,
             exclude_flags: Sequence[str] = (), **run_options) -> dict:
    """Score `predictions` (a Parquet file or folder written by `write_predictions`, or an Arrow table) on
    `dataset` (the CLI's `handdata eval`): handdata.evaluation.evaluate, with RunOptions fields as keywords
    (workers, executor, ray_address, ...). Returns the report ({"metrics", "counts", ...}; protocol="all":
    {"protocols": {name: ...}, "not_applicable": ...})."""
    import dataclasses

    from handdata.core.options import RunOptions
    from handdata.evaluation import evaluate as run_evaluate

    unknown = sorted(set(run_options) - {f.name for f in dataclasses.fields(RunOptions)})
    if unknown:
        raise HanddataError(None, None, f"evaluate() got an unknown keyword {unknown[0]!r} (the run's options: "
                            f"{', '.join(f.name for f in dataclasses.fields(RunOptions))})")
    return run_evaluate(dataset, predictions, protocol=protocol, by=by, exclude_flags=exclude_flags,
                        run=RunOptions(**run_options))


def __getattr__(name: str):
    if name == "write_predictions":  # handdata.evaluation.write_predictions, imported when first asked for
        from handdata.evaluation import write_predictions

        return write_predictions
    raise AttributeError(f"module 'handdata' has no attribute {name!r}")
