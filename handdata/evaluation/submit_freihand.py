"""FreiHAND's pred.json (its Codalab server's and eval.py's input), written from joint predictions, and its check.

`pred.json` = [xyz_list, verts_list] (lmb-freiburg/freihand@5ea4ab9 pred.py:44-59 `dump`; read by eval.py:186-197,
which asserts as many entries as evaluation_xyz.json has): one entry per evaluation sample in the annotation files'
order (the row's meta `sample`), metres, FreiHAND's camera frame as given (OpenCV axes: the hand in front, z > 0),
the OpenPose order (utils/mano_utils.py:18-23). handdata predictions have no mesh: each verts entry is the 21 joints,
which eval.py takes for a non-MANO point set (shape_is_mano False: mesh scores -1, F-scores over the joints).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handdata.core.joints import MANO21_TO_OPENPOSE21
from handdata.evaluation.inputs import batches
from handdata.evaluation.submit import SubmitSummary, WriteChecked, load_json, ordered_entries, xyz_verts_problems
from handdata.io.atomic import json_bytes
from handdata.io.errors import HanddataError

FREIHAND_DB_SIZE = 3960  # fh_utils.py db_size('evaluation'): eval.py asserts as many entries as evaluation_xyz.json


def write(dataset, predictions, out: Path, write_checked: WriteChecked, offset: bool = False) -> SubmitSummary:
    """One entry per evaluation sample, in the order of evaluation_xyz.json."""
    from handdata.evaluation.submit import open_dataset, open_joints_3d

    data = open_dataset(dataset, "freihand")
    if data.metadata.source.split != "evaluation":
        raise HanddataError(data.path, None, "is not FreiHAND's evaluation set: its pred.json holds the evaluation "
                            "samples (convert with --split evaluation)")
    data, pred = open_joints_3d(data, predictions, "freihand")
    try:
        ordered = _entries(data, pred)
    finally:
        pred.close()
    write_checked(json_bytes([ordered, ordered], indent=None))
    return SubmitSummary("freihand", out, len(ordered), len(ordered), [
        "camera metres, OpenPose order, the evaluation samples' order; zip -j pred.zip pred.json for Codalab, or "
        "eval.py with the released GT"])


def _entries(data, pred) -> list:
    xyz: dict[int, list] = {}
    for batch in batches(data, pred, fields={"joints_3d", "meta"}):
        for i in range(len(batch)):
            sample = batch.meta_of(i).get("sample")
            if not isinstance(sample, int):
                raise HanddataError(data.path, batch.sample_id[i], "no sample in meta: not a FreiHAND dataset "
                                    "converted by handdata")
            joints = batch.pred[("right", "3d")][i]
            if not np.isfinite(joints).all():
                raise HanddataError(pred.source, f"{batch.sample_id[i]} right hand", "no prediction: eval.py takes "
                                    "one entry per evaluation sample (eval.py:194-197)")
            xyz[sample] = joints[MANO21_TO_OPENPOSE21].astype(np.float64).tolist()  # camera metres, OpenPose order
    return ordered_entries(xyz, lambda k: HanddataError(data.path, None, f"evaluation sample {k} has no row: "
                                                        "pred.json needs every sample, in order (convert the whole "
                                                        "evaluation set)"))


def check(file: Path, dataset=None, offset: bool | None = None) -> tuple[list[str], list[str]]:
    problems, entries = xyz_verts_problems(load_json(file), _camera_frame_problem)
    facts = [f"{entries} entries; the evaluation set has {FREIHAND_DB_SIZE}, which eval.py asserts"]
    if dataset is not None:
        if len(dataset) != entries:
            problems.append(f"{entries} entries for the dataset's {len(dataset)} evaluation samples")
        facts.append(f"coverage checked against {dataset.path}")
    return problems, facts


def _camera_frame_problem(joints: np.ndarray, points: np.ndarray) -> str | None:
    if (joints[:, 2] <= 0).any() or (points[:, 2] <= 0).any():
        return "a z <= 0: not FreiHAND's camera frame (the hand is in front, z > 0)"
    return None
