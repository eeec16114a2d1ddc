"""A handdata dataset folder: its manifest, shard files, store (local or pyarrow.fs), output-folder state, card,
and the `Dataset` API that reads it (`handdata.open`).

`Dataset` is imported when first asked for (`handdata.dataset.Dataset`): importing one module of this package
(the store, the layout) does not load the reader's pyarrow.compute, pyarrow.parquet and OpenCV."""

from __future__ import annotations

__all__ = ["Dataset"]


def __getattr__(name: str):
    if name == "Dataset":
        from handdata.dataset.open import Dataset

        return Dataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
