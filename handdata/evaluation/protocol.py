"""What a protocol is, and the loop that scores one: per-row values batch by batch, then the protocol's reduction.

A protocol is a declarative `Protocol` record (what it computes, every choice that changes the number, the
official source, the official bugs it reproduces and where it departs from the official code) plus two
functions: `rows(batch) -> {name: (n, ...) array}` (per-row values, computed one batch of the dataset at a time)
and `reduce(values, mask) -> {"metrics", "counts"}` (the protocol's own averaging over the rows in `mask`).
`score` runs any number of protocols in one pass over the dataset.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from handdata.io.errors import HanddataError
from handdata.evaluation.inputs import GROUPS, Batch, Predictions, batches

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Protocol:
    name: str
    title: str
    source: str  # repository@commit file:line of the official code it follows
    choices: dict[str, str]  # every choice that changes the number: root, alignment, joints, averaging, ...
    headline: tuple[tuple[str, tuple[str, ...]], ...]  # (label, path into the metrics) shown in one-line tables
    kinds: frozenset[str]  # the prediction kinds it needs: any of "3d", "2d"
    rows: Callable[[Batch], dict[str, np.ndarray]]
    reduce: Callable[[dict[str, np.ndarray], np.ndarray], dict[str, Any]]
    reproduces: tuple[str, ...] = ()  # known bugs of the official code, reproduced on purpose
    departs: tuple[str, ...] = ()  # where it differs from the official code, and why
    quoted_by: str = ""  # who reports this number
    datasets: tuple[str, ...] | None = None  # the datasets it is defined on (None: any)
    notes: dict[str, str] = field(default_factory=dict)

    def record(self) -> dict:
        """The JSON that travels with every number it gives."""
        return {"name": self.name, "title": self.title, "source": self.source, "choices": dict(self.choices),
                "reproduces": list(self.reproduces), "departs": list(self.departs), "quoted_by": self.quoted_by}

    def applies(self, kinds: set[str], datasets: set[str]) -> str | None:
        """Why this protocol cannot score these predictions on this dataset, or None when it can."""
        if not self.kinds & kinds:
            return f"needs {' or '.join(sorted(self.kinds))} predictions"
        if self.datasets is not None and not datasets & set(self.datasets):
            return f"defined on {', '.join(self.datasets)}, not {', '.join(sorted(datasets))}"
        return None


def score(dataset, predictions: Predictions, protocols: list[Protocol], by: str | None = None,
          exclude_flags=()) -> dict[str, dict]:
    """{protocol name: {"metrics", "counts"[, "by"]}} over the whole dataset, in one pass over its rows."""
    if by is not None and by not in GROUPS:
        raise HanddataError(None, None, f"--by {by!r}: expected one of {', '.join(GROUPS)}")
    parts: dict[str, list[dict]] = {p.name: [] for p in protocols}
    keys: list[np.ndarray] = []
    for batch in batches(dataset, predictions, exclude_flags=exclude_flags):
        for protocol in protocols:
            parts[protocol.name].append(protocol.rows(batch))
        if by is not None:
            keys.append(batch.groups[by])
    out = {}
    for protocol in protocols:
        values = {k: np.concatenate([p[k] for p in parts[protocol.name]]) for k in parts[protocol.name][0]} \
            if parts[protocol.name] else {}
        n = len(next(iter(values.values()))) if values else 0
        result = protocol.reduce(values, np.ones(n, bool))
        if by is not None:
            group = np.concatenate(keys) if keys else np.zeros(0, object)
            result["by"] = {str(k): protocol.reduce(values, group == k) for k in sorted(set(group.tolist()))}
        out[protocol.name] = result
    return out
