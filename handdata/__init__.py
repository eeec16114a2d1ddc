"""handdata: egocentric 3D hand-pose datasets as one kind of Parquet shard."""

__version__ = "0.1.0"

from handdata.errors import HanddataError  # noqa: E402

__all__ = ["HanddataError", "__version__"]
