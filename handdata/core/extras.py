"""The optional dependencies (pyproject's extras), imported where they are used, with one message when absent."""

from __future__ import annotations

import importlib
from types import ModuleType

from handdata.io.errors import HanddataError

EXTRAS = {"torch": "torch", "ray": "ray", "datasets": "hf", "projectaria_tools": "aria", "av": "dev"}


def require(module: str, needed_for: str) -> ModuleType:
    """`module` imported, or a HanddataError: "<needed_for> needs <module>: pip install 'handdata[<extra>]'"."""
    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        raise HanddataError(None, None, f"{needed_for} needs {top}: pip install 'handdata[{EXTRAS.get(top, top)}]'") \
            from None
