"""Source YAML files (DexYCB's meta.yml and calibration files), read whole with PyYAML's safe loader.

The safe loader builds only plain values (no Python objects, no code). A file is read only up to MAX_BYTES; an
alias is a reference, not a copy, so a file cannot make the loader allocate more than its size; readers take the
keys they need and check them (handdata.io.fields), they never walk the whole value.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from handdata.io import provenance
from handdata.io.errors import HanddataError, first_line
from handdata.io.paths import open_regular

MAX_BYTES = 4 << 20  # a calibration or meta file is a few hundred bytes
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml's parser where PyYAML was built with it


def read_yaml(path: str | Path, what: str = "file") -> Any:
    """The parsed file; HanddataError('missing <what>' / 'malformed YAML (...)') naming it."""
    path = Path(path)
    try:
        with open_regular(path) as f:  # a regular file, inside ROOT (handdata.io.paths)
            data = f.read(MAX_BYTES + 1)
    except FileNotFoundError:
        raise HanddataError(path, None, f"missing {what}") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
    if len(data) > MAX_BYTES:
        raise HanddataError(path, None, f"over {MAX_BYTES} bytes: not a YAML {what} of this dataset")
    provenance.note(path, data)
    try:
        return yaml.load(data.decode("utf-8"), Loader=_LOADER)
    except UnicodeDecodeError as exc:
        raise HanddataError(path, None, f"not UTF-8 text (byte {exc.start})") from None
    except yaml.YAMLError as exc:
        raise HanddataError(path, None, f"malformed YAML ({first_line(exc)})") from None
    except RecursionError:
        raise HanddataError(path, None, "malformed YAML (nested too deeply)") from None
