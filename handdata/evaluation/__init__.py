"""`handdata eval`: predictions scored against a converted dataset, under one of the benchmarks' own protocols.

Protocols (`PROTOCOLS`, one module each): `handdata` (the default: one definition per metric for every dataset),
`wildhands`, `arctic`, `egoexo4d`, `assemblyhands`, `freihand`, `hamer`, `hot3d`, `dexycb`, `ho3d`; each reproduces its official code (its
record names the repository, commit, file and lines, every choice that changes the number, and the official bugs
it reproduces). `evaluate(dataset, predictions, protocol="all")` scores every protocol that applies, in one pass.
Predictions are written with `write_predictions` (the Parquet schema is described there).
"""

from __future__ import annotations

import logging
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
from handdata.evaluation.predictions import PREDICTION_COLUMNS, Predictions, read_predictions  # noqa: F401
from handdata.evaluation.protocol import Protocol, open_inputs, score  # noqa: F401 (open_inputs: public here)
from handdata.core.joints import NUM_JOINTS

log = logging.getLogger(__name__)
PROTOCOLS: dict[str, Protocol] = {m.PROTOCOL.name: m.PROTOCOL for m in (
    handdata_protocol, wildhands, arctic, egoexo4d, assemblyhands, freihand, hamer, hot3d, dexycb, ho3d)}
ROW_GROUP_ROWS = 1 << 16  # a predictions file's row groups: what a worker scoring a range of rows reads around it


def evaluate(dataset, predictions, protocol: str = "handdata", by: str | None = None,
             exclude_flags: Sequence[str] = (), run: RunOptions | None = None) -> dict[str, Any]:
    """The report: {"dataset", "predictions", "protocol", "metrics", "counts"[, "by"]}, or with protocol="all"
    {"dataset", "predictions", "protocols": {name: {...}}, "not_applicable": {name: why}, "not_scored": {name:
    why}} (`not_applicable`: defined on other datasets or prediction kinds; `not_scored`: it applies, but its rules
    refuse these predictions, or no GT hand it scores has one). `exclude_flags`: hands the audit layer (handdata
    audit) flagged for one of these reasons are left out, as if the dataset had none. `run`: the workers that
    score a large dataset folder (RunOptions; default all cores). HanddataError when nothing can be scored: a
    protocol that refuses them, predictions that leave GT hands without a row (a hand without a prediction is
    a row with NaN), none of the GT hands predicted."""
    run = run or RunOptions()
    if exclude_flags:
        from handdata.core.audit_flags import check_reasons

        check_reasons(exclude_flags, "--exclude-flags")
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
    datasets = {data.manifest.source.dataset}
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
    refused = {name: _refusal(result, pred.source) for name, result in scores.items()}
    refused = {name: error for name, error in refused.items() if error is not None}
    head = {"dataset": str(data.path), "predictions": pred.source,
            **({"exclude_flags": sorted(exclude_flags)} if exclude_flags else {})}
    scored = [p for p in chosen if p.name not in refused]
    if not scored:
        raise refused[chosen[0].name]
    if protocol != "all":
        result = {**head, "protocol": chosen[0].record(), **scores[chosen[0].name]}
        _warn_missing(result)
        return result
    return {**head, "protocols": {p.name: {"protocol": p.record(), **scores[p.name]} for p in scored},
            "not_applicable": skipped, "not_scored": {name: error.reason for name, error in refused.items()}}


def _refusal(result: dict, source: str) -> HanddataError | None:
    """Why a protocol gave no number: its rule refused the predictions, or no hand it scores was predicted."""
    if "refused" in result:
        return result["refused"]
    if not _any_number(result["metrics"]):
        counts = ", ".join(f"{k} {v}" for k, v in result["counts"].items())
        return HanddataError(source, None, f"no GT hand this protocol scores has both a prediction and the joints "
                             f"it needs: nothing scored (counts: {counts})")
    return None


def _any_number(value) -> bool:
    if isinstance(value, dict):
        return any(_any_number(v) for v in value.values())
    return isinstance(value, (int, float)) and not isinstance(value, bool) and not np.isnan(value)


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
    from handdata.evaluation.predictions import check_values
    from handdata.io.atomic import write_atomic

    ids = [str(s) for s in sample_ids]
    n = len(ids)
    seen: set[str] = set()
    for sample in ids:
        if sample in seen:
            raise HanddataError(path, f"sample_id {sample}", "given more than once (one row per sample)")
        seen.add(sample)
    columns = {"sample_id": pa.array(ids, pa.string())}
    given = {"right_joints_3d": right_joints_3d, "left_joints_3d": left_joints_3d,
             "right_joints_2d": right_joints_2d, "left_joints_2d": left_joints_2d}
    for name, values in given.items():
        if values is None:
            continue
        dims = 3 if name.endswith("3d") else 2
        if isinstance(values, list):
            values = [np.full((NUM_JOINTS, dims), np.nan) if v is None else v for v in values]
        try:
            array = np.asarray(values, np.float64)
        except (TypeError, ValueError, OverflowError):
            raise HanddataError(path, name, f"expected {n} hands of {NUM_JOINTS} x {dims} numbers (None or NaN for "
                                "no prediction)") from None
        if array.shape != (n, NUM_JOINTS, dims):
            raise HanddataError(path, name, f"expected shape ({n}, {NUM_JOINTS}, {dims}), got {array.shape}")
        check_values(array, str(path), name, lambda k: ids[k])  # the reader's rule: NaN hands, else finite, bounded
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
