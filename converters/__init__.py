"""The converter registry: source name -> converter module (see handdata/core/converter.py for the protocol)."""

from __future__ import annotations

from types import ModuleType

from handdata.converters import arctic, assemblyhands, ego4d, egoexo4d, epichands, h2o, hint, hot3d, visor
from handdata.converters import dexycb, ho3d
from handdata.io.errors import HanddataError

CONVERTERS: dict[str, ModuleType] = {
    arctic.DATASET: arctic,
    assemblyhands.DATASET: assemblyhands,
    visor.DATASET: visor,
    ego4d.DATASET: ego4d,
    epichands.DATASET: epichands,
    h2o.DATASET: h2o,
    egoexo4d.DATASET: egoexo4d,
    hint.DATASET: hint,
    hot3d.DATASET: hot3d,
    dexycb.DATASET: dexycb,
    ho3d.DATASET: ho3d,
}


def get(name: str) -> ModuleType:
    """The converter for `name`; a miss lists the known names."""
    try:
        return CONVERTERS[name]
    except KeyError:
        raise HanddataError(None, None, f"unknown source {name!r}; known sources: {', '.join(CONVERTERS)}") from None


def convert(source: str, root, out, options=None, run=None, **run_options):
    """Convert the `source` dataset at `root` into a handdata dataset at `out`: the runner
    (handdata.execution.convert.convert) with the converter of that name; its arguments and result."""
    from handdata.execution.convert import convert as run_converter

    return run_converter(get(source), root, out, options, run, **run_options)
