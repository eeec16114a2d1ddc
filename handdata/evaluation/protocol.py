"""What a protocol is, and the scorer that runs them: per-row values batch by batch, then each protocol's reduction.

A protocol is a declarative `Protocol` record (what it computes, every choice that changes the number, the
official source, the official bugs it reproduces and where it departs from the official code, the batch fields it
reads) plus two functions: `rows(batch) -> {name: (n, ...) array}` (per-row values, computed one batch of the
dataset at a time) and `reduce(values, mask) -> {"metrics", "counts"}` (the protocol's own averaging over the rows
in `mask`). `score` runs any number of protocols in one pass over the dataset: in this process, or for a large
dataset folder in worker processes of the job runner, one range of row groups each, whose per-row values are put
in place as they come back (the reduction sees the same arrays either way).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import pyarrow as pa

from handdata.core.options import Executor, RunOptions
from handdata.core.schema import SIDES
from handdata.evaluation.inputs import GROUPS, Batch, UnitsCheck, batches
from handdata.evaluation.predictions import PredictionPart, Predictions, PredictionSource, align
from handdata.io.errors import HanddataError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Protocol:
    name: str
    title: str
    source: str  # repository@commit file:line of the official code it follows
    choices: dict[str, str]  # every choice that changes the number: root, alignment, joints, averaging, ...
    headline: tuple[tuple[str, tuple[str, ...]], ...]  # (label, path into the metrics) shown in one-line tables
    kinds: frozenset[str]  # the prediction kinds it needs: any of "3d", "2d"
    reads: frozenset[str]  # the batch fields its rows() reads (inputs.FIELD_COLUMNS): only their columns are read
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


REFUSED = "__refused"  # per-row values' key: {protocol: (first row, HanddataError)} of protocols that refused the rows
JOB_ROWS = 1 << 16  # dataset rows per scoring job, at least (whole row groups): small jobs end the run evenly
PARALLEL_MIN_ROWS = 1 << 18  # smaller datasets are scored in this process (a pool costs more than it saves)


def score(dataset, predictions: Predictions, protocols: list[Protocol], by: str | None = None,
          exclude_flags=(), run: RunOptions | None = None) -> dict[str, dict]:
    """{protocol name: {"metrics", "counts"[, "by"]}} over the whole dataset, in one pass over its rows: in
    worker processes (`run`, default all cores), a range of rows each, for a dataset folder of over
    PARALLEL_MIN_ROWS rows; else in this process. The numbers do not depend on how the rows were split."""
    if by is not None and by not in GROUPS:
        raise HanddataError(None, None, f"--by {by!r}: expected one of {', '.join(GROUPS)}")
    task = _RowValues(list(protocols), by, tuple(exclude_flags))
    found = _in_workers(dataset, predictions, task, run) if uses_workers(dataset, run) else \
        task.of(dataset, predictions)
    refused = found.pop(REFUSED, {})
    out = {}
    for protocol in protocols:
        if protocol.name in refused:
            out[protocol.name] = {"refused": refused[protocol.name][1]}
            continue
        values = {k.split(":", 1)[1]: v for k, v in found.items() if k.startswith(f"{protocol.name}:")}
        n = len(next(iter(values.values()))) if values else 0
        result = protocol.reduce(values, np.ones(n, bool))
        if by is not None:
            group = found.get("__by", np.zeros(0, object))
            result["by"] = {str(k): protocol.reduce(values, group == k) for k in sorted(set(group.tolist()))}
        out[protocol.name] = result
    return out


class _Store:
    """The per-row values of `n` rows, filled a range at a time: each array made at the first range given (its
    dtype and trailing shape from it), so that no list of parts is concatenated (memory: the values once)."""

    def __init__(self, n: int):
        self.n, self.arrays = n, {}

    def put(self, start: int, values: dict[str, np.ndarray]) -> None:
        for key, value in values.items():
            if key not in self.arrays:
                self.arrays[key] = np.empty((self.n, *value.shape[1:]), value.dtype)
            self.arrays[key][start : start + len(value)] = value


class _RowValues:
    """Every protocol's per-row values over a dataset (or a range of its rows) and its predictions; as a task of
    the job runner, a job is (dataset folder, its layers, rows a..b, the predictions' part for them)."""

    def __init__(self, protocols: list[Protocol], by: str | None, exclude_flags: tuple[str, ...]):
        self.protocols, self.by, self.exclude_flags = protocols, by, exclude_flags

    def of(self, dataset, predictions) -> dict:
        """{"protocol:key": (rows,) or (rows, ...) array, "__by": the --by key of each row, REFUSED: {protocol:
        (row, HanddataError)} of the protocols whose rules refuse these predictions (they stop there)}."""
        part = predictions if isinstance(predictions, PredictionPart) else predictions.part()
        store = _Store(part.b - part.a)
        fields = set().union(*(protocol.reads for protocol in self.protocols))
        if self.by not in (None, "dataset"):
            fields.add("groups")
        units = UnitsCheck(part.source)
        refused: dict[str, tuple[int, HanddataError]] = {}
        for batch in batches(dataset, part, exclude_flags=self.exclude_flags, fields=fields | {"joints_valid"}):
            units.add(batch)
            for protocol in self.protocols:
                name = protocol.name
                if name in refused:
                    continue
                try:
                    values = protocol.rows(batch)
                except HanddataError as exc:  # this protocol's rule (egoexo4d: every GT hand predicted)
                    refused[name] = (batch.start, HanddataError(exc.path or part.source, exc.item, exc.reason))
                    continue
                store.put(batch.start - part.a, {f"{name}:{k}": v for k, v in values.items()})
            if self.by is not None:
                store.put(batch.start - part.a, {"__by": batch.groups[self.by]})
        units.check()
        return {**store.arrays, REFUSED: refused}

    def __call__(self, job, folder) -> tuple[dict, list]:
        from handdata.dataset.open import Dataset

        path, layers, a, b, part = job
        return self.of(Dataset(path, layers=layers, decode=False).slice(a, b), part), []

    @staticmethod
    def failure(job, message: str):
        raise HanddataError(job[0], f"rows {job[2]}..{job[3]}", f"scoring them, {message}")


def open_inputs(dataset, predictions, audit: bool = False, run: RunOptions | None = None) -> tuple[Any, Predictions]:
    """(the dataset, its aligned predictions): a folder or an open Dataset; a Parquet path or an Arrow table.
    `audit`: with the audit label layer (its flags). `run`: how scoring will run (its workers start now)."""
    from handdata.dataset.open import Dataset
    from handdata.execution.jobs import start_workers

    data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
    if audit and "audit" not in data.manifest.layer_names:
        raise HanddataError(data.path, None, "has no audit layer: run handdata audit on it before --exclude-flags")
    if audit:
        data = data.with_layers(["audit"])
    if run is not None and uses_workers(data, run):
        start_workers()  # the fork server imports handdata while the ids are read
    source = PredictionSource.of(predictions)
    with ThreadPoolExecutor(1) as pool:  # the predictions' ids are read while the dataset's are (pyarrow frees the GIL)
        theirs = pool.submit(source.column, "sample_id") if "sample_id" in source.column_names else None
        ids = data.to_table(columns=["sample_id"]).column("sample_id").combine_chunks()
        pred = align(source, ids, ids_read=theirs.result() if theirs is not None else None)
    _every_hand_has_a_row(data, pred, ids)
    return data, pred


def _every_hand_has_a_row(data, pred: Predictions, ids: pa.Array) -> None:
    """A dataset row with a GT hand that the predictions do not list is refused: the predictions are of another
    set (a part, or another dataset's); "no prediction" is said with a row of NaN (write_predictions' None)."""
    if len(pred.rows) == len(ids):  # ids are known and given once (align): every row is there
        return
    listed = np.zeros(len(ids), bool)
    listed[pred.rows] = True
    table = data.to_table(columns=[f"{side}_valid" for side in SIDES])
    with_hand = np.zeros(len(ids), bool)
    for side in SIDES:
        with_hand |= table.column(f"{side}_valid").fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
    absent = with_hand & ~listed
    if absent.any():
        raise HanddataError(pred.source, f"sample_id {ids[int(np.argmax(absent))].as_py()}", f"not listed: the "
                            f"predictions have rows for {int(listed.sum())} of the dataset's {len(ids)} samples and "
                            f"leave out {int(absent.sum())} with a GT hand (a hand without a prediction is a row of "
                            "NaN, write_predictions' None; to score part of a dataset, eval a view of it: "
                            "handdata.open(...).slice/filter)")


def uses_workers(dataset, run: RunOptions | None) -> bool:
    """A whole dataset folder (not a view) of PARALLEL_MIN_ROWS rows or more, and more than one local worker (the
    workers read the predictions' files, and their spilled buckets, from this machine's disk)."""
    from handdata.dataset.open import Dataset

    run = run or RunOptions()
    return (isinstance(dataset, Dataset) and len(dataset) >= PARALLEL_MIN_ROWS and run.executor is Executor.local
            and dataset.whole and run.worker_count() > 1)


def _in_workers(dataset, predictions: Predictions, task: _RowValues, run: RunOptions) -> dict[str, np.ndarray]:
    """The rows in ranges of at least JOB_ROWS, cut where row groups start, each scored by a worker that reads
    its rows of the dataset and of the predictions; their values put in place as the jobs finish."""
    from handdata.execution.jobs import run_jobs

    cuts = [0]
    for start in dataset.row_group_starts().tolist():
        if start - cuts[-1] >= JOB_ROWS:
            cuts.append(start)
    cuts.append(len(dataset))
    jobs = [(str(dataset.path), tuple(dataset.layers), a, b, predictions.part(a, b))
            for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
    store = _Store(len(dataset))
    refused: dict[str, tuple[int, HanddataError]] = {}
    for job, values in run_jobs(task, jobs, run or RunOptions(), name=lambda j: f"rows {j[2]}..{j[3]}"):
        for name, (row, error) in values.pop(REFUSED).items():
            if name not in refused or row < refused[name][0]:  # the first refused row, as one process finds it
                refused[name] = (row, error)
        store.put(job[2], values)
    return {**store.arrays, REFUSED: refused}
