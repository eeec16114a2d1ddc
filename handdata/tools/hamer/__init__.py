"""HaMeR's (and WiLoR's) webdataset tar shards from handdata datasets: `export_hamer` (`handdata export hamer`)."""

from handdata.tools.hamer.export import DatasetExport, HamerExport, export_hamer

__all__ = ["DatasetExport", "HamerExport", "export_hamer"]
