"""`handdata eval`: predictions scored against a converted dataset, under one of the benchmarks' own protocols.

Protocols (`PROTOCOLS`, one module each): `handdata` (the default: one definition per metric for every dataset),
`wildhands`, `arctic`, `egoexo4d`, `assemblyhands`, `freihand`, `hamer`, `hot3d`, `dexycb`, `ho3d`; each reproduces its official code (its
record names the repository, commit, file and lines, every choice that changes the number, and the official bugs
it reproduces). `evaluate(dataset, predictions, protocol="all")` scores every protocol that applies, in one pass.
Predictions are written with `write_predictions` (the Parquet schema is described there).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.io.errors import HanddataError
from handdata.evaluation import (arctic, assemblyhands, egoexo4d, freihand, hamer, handdata_protocol, hot3d,
                                 wildhands)
from handdata.evaluation import dexycb, ho3d
from handdata.core.options import RunOptions
from handdata.evaluation.predictions import PREDICTION_COLUMNS, PredictionSource, Predictions, align, read_predictions
from handdata.evaluation.protocol import Protocol, score
from handdata.core.joints import NUM_JOINTS

log = logging.getLogger(__name__)
PROTOCOLS: dict[str, Protocol] = {m.PROTOCOL.name: m.PROTOCOL for m in (
    handdata_protocol, wildhands, arctic, egoexo4d, assemblyhands, freihand, hamer, hot3d, dexycb, ho3d)}
ROW_GROUP_ROWS = 1 << 16  # a predictions file's row groups: what a worker scoring a range of rows reads around it


def open_inputs(dataset, predictions, audit: bool = False, run: RunOptions | None = None) -> tuple[Any, Predictions]:
    """(the dataset, its aligned predictions): a folder or an open Dataset; a Parquet path or an Arrow table.
    `audit`: with the audit label layer (its flags). `run`: how scoring will run (its workers start now)."""
    from handdata.dataset.open import Dataset
    from handdata.evaluation.protocol import uses_workers
    from handdata.execution.jobs import start_workers

    data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
    if audit and "audit" not in data.manifest.get("layers", {}):
        raise HanddataError(data.path, None, "has no audit layer: run handdata audit on it before --exclude-flags")
    if audit:
        data = data.with_layers(["audit"])
    if run is not None and uses_workers(data, run):
        start_workers()  # the fork server imports handdata while the ids are read
    source = PredictionSource.of(predictions)
    with ThreadPoolExecutor(1) as pool:  # the predictions' ids are read while the dataset's are (pyarrow frees the GIL)
        theirs = pool.submit(source.column, "sample_id") if "sample_id" in source.column_names else None
        ids = data.to_table(columns=["sample_id"]).column("sample_id").combine_chunks()
        return data, align(source, ids, ids_read=theirs.result() if theirs is not None else None)


def evaluate(dataset, predictions, protocol: str = "handdata", by: str | None = None,
             exclude_flags: Sequence[str] = (), run: RunOptions | None = None) -> dict[str, Any]:
    """The report: {"dataset", "predictions", "protocol", "metrics", "counts"[, "by"]}, or with protocol="all"
    {"dataset", "predictions", "protocols": {name: {...}}, "not_applicable": {name: why}}. `exclude_flags`: hands
    the audit layer (handdata audit) flagged for one of these reasons are left out, as if the dataset had none.
    `run`: the workers that score a large dataset folder (RunOptions; default all cores)."""
    run = run or RunOptions()
    data, pred = open_inputs(dataset, predictions, audit=bool(exclude_flags), run=run)
    try:
        return report(data, pred, protocol, by, exclude_flags, run)
    finally:
        pred.close()


def report(data, pred: Predictions, protocol: str = "handdata", by: str | None = None,
           exclude_flags: Sequence[str] = (), run: RunOptions | None = None) -> dict[str, Any]:
    names = list(PROTOCOLS) if protocol == "all" else [protocol]
    unknown = [n for n in names if n not in PROTOCOLS]
    if unknown:
        raise HanddataError(None, None, f"--protocol {unknown[0]!r}: expected one of {', '.join(PROTOCOLS)} or all")
    datasets = {data.manifest["source"]["dataset"]}
    chosen, skipped = [], {}
    for name in names:
        why = PROTOCOLS[name].applies(pred.kinds, datasets)
        if why is None:
            chosen.append(PROTOCOLS[name])
        else:
            skipped[name] = why
    if not chosen:
        raise HanddataError(pred.source, None, f"--protocol {protocol}: {skipped[names[0]]}")
    scores = score(data, pred, chosen, by, exclude_flags, run)
    head = {"dataset": str(data.path), "predictions": pred.source,
            **({"exclude_flags": sorted(exclude_flags)} if exclude_flags else {})}
    if protocol != "all":
        result = {**head, "protocol": chosen[0].record(), **scores[chosen[0].name]}
        _warn_missing(result)
        return result
    return {**head, "protocols": {p.name: {"protocol": p.record(), **scores[p.name]} for p in chosen},
            "not_applicable": skipped}


def _warn_missing(result: dict) -> None:
    missing = sum(v for k, v in result["counts"].items() if k.startswith("hands_missing"))
    if missing:
        log.warning("%d GT hands have no prediction; they are left out of the means (counts: hands_missing)", missing)


def write_predictions(path: str | Path, sample_ids: Sequence[str], right_joints_3d=None, left_joints_3d=None,
                      right_joints_2d=None, left_joints_2d=None) -> Path:
    """Write a predictions file for `handdata eval`: Parquet with `sample_id` (string) and any of
    `{right,left}_joints_3d` (fixed_size_list<fixed_size_list<float32>[3]>[21]: metres, the dataset's camera
    frame, mano21 order) and `{right,left}_joints_2d` (the same with [2]: pixels of the stored image). Each array is
    (n, 21, 3) or (n, 21, 2) in the order of `sample_ids`; a hand of all NaN (or None in a list) is "no
    prediction", written as 21 NaN joints (eval reads a null the same way, but pyarrow decodes fixed-size lists
    with null rows 1.6x slower). Row groups of ROW_GROUP_ROWS, coordinates without a dictionary (they never
    repeat)."""
    from handdata.io.atomic import write_atomic

    n = len(sample_ids)
    columns = {"sample_id": pa.array([str(s) for s in sample_ids], pa.string())}
    given = {"right_joints_3d": right_joints_3d, "left_joints_3d": left_joints_3d,
             "right_joints_2d": right_joints_2d, "left_joints_2d": left_joints_2d}
    for name, values in given.items():
        if values is None:
            continue
        dims = 3 if name.endswith("3d") else 2
        if isinstance(values, list):
            values = [np.full((NUM_JOINTS, dims), np.nan) if v is None else v for v in values]
        array = np.asarray(values, np.float64)
        if array.shape != (n, NUM_JOINTS, dims):
            raise HanddataError(path, name, f"expected shape ({n}, {NUM_JOINTS}, {dims}), got {array.shape}")
        missing = np.isnan(array).all((1, 2))
        if (~np.isfinite(array[~missing])).any():
            first = int(np.flatnonzero(~missing & ~np.isfinite(array).all((1, 2)))[0])
            raise HanddataError(path, f"{name} of {sample_ids[first]}", "not finite (NaN for all 21 joints is 'no "
                                "prediction'; anything else must be a number)")
        flat = pa.array(array.astype(np.float32).reshape(-1))
        inner = pa.FixedSizeListArray.from_arrays(flat, dims)
        columns[name] = pa.FixedSizeListArray.from_arrays(inner, NUM_JOINTS)  # a missing hand: NaN throughout
    if len(columns) == 1:
        raise HanddataError(path, None, f"no predictions given (any of {', '.join(PREDICTION_COLUMNS)})")
    table = pa.table(columns)
    plain = {f"{name}.list.element.list.element": "PLAIN" for name in columns if name != "sample_id"}
    return write_atomic(Path(path), lambda f: pq.write_table(table, f, use_dictionary=["sample_id"],
                                                             row_group_size=ROW_GROUP_ROWS, column_encoding=plain))


__all__ = ["PROTOCOLS", "Protocol", "evaluate", "report", "open_inputs", "write_predictions", "read_predictions"]
