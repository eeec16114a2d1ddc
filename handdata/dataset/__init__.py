"""A handdata dataset folder: its manifest, shard files, store (local or pyarrow.fs), output-folder state, card,
and the `Dataset` API that reads it (`handdata.open`)."""

from handdata.dataset.open import Dataset

__all__ = ["Dataset"]
