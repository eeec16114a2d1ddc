"""A sample_id as a file name: the rule `handdata export-images` names its files by and the label stages match a
detector's image names back to rows by (handdata.labels.join), written once.

Safe on every file system and for Hands23, which cuts a name at its first dot: '/' becomes '__', anything else
outside [A-Za-z0-9_-] '-'; two ids that read the same once made safe get the second a short hash of its id.
"""

from __future__ import annotations

import hashlib
import re
from typing import Iterable

from handdata.io.errors import HanddataError

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


def safe_name(sample_id: str) -> str:
    """'ego4d/0a1b-.../0/120' -> 'ego4d__0a1b-...__0__120': '/' becomes '__', anything else unsafe '-'."""
    return "__".join(_UNSAFE.sub("-", part) for part in sample_id.split("/"))


def export_names(sample_ids: Iterable[str]) -> dict[str, str]:
    """sample_id -> file stem, unique over the dataset (in dataset order, so it is the same on every call)."""
    names: dict[str, str] = {}
    used: set[str] = set()
    for sample_id in sample_ids:
        if not sample_id:
            raise HanddataError(None, None, "an empty sample_id cannot name a file")
        name = safe_name(sample_id)
        if name in used:
            name = f"{name}-{hashlib.sha256(sample_id.encode()).hexdigest()[:10]}"
        used.add(name)
        names[sample_id] = name
    return names
