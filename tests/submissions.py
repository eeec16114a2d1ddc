"""Prediction files the submission tests feed to `handdata submit`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import handdata

SIDES = ("right", "left")


def arctic_predictions(dataset: Path, path: Path, ids=None) -> dict:
    """Random MANO and object parameters for each given frame (all of the dataset's by default), written to `path`
    as Parquet; returns the columns."""
    ids = ids if ids is not None else handdata.open(dataset).to_table(columns=["sample_id"]).column("sample_id").to_pylist()
    rng = np.random.default_rng(0)
    n = len(ids)
    columns = {"sample_id": ids}
    for side in SIDES:
        columns[f"{side}_mano_pose"] = rng.normal(0, 0.3, (n, 48)).tolist()
        columns[f"{side}_mano_shape"] = rng.normal(0, 1, (n, 10)).tolist()
        columns[f"{side}_cam_t"] = rng.normal(0, 0.1, (n, 3)).tolist()
    columns.update(object_rot=rng.normal(0, 1, (n, 3)).tolist(), object_cam_t=rng.normal(0, 1, (n, 3)).tolist(),
                   object_radian=rng.normal(0, 1, (n, 1)).tolist())
    pq.write_table(pa.table(columns), path)
    return columns
