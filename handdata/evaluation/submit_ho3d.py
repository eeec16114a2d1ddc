"""HO-3D's pred.json, written from joint predictions, and its check.

`pred.json` = [xyz_list, verts_list], one entry per line of evaluation.txt in its order (the row's meta
`list_index`), metres, HO-3D's OpenGL camera frame (X_gl = (x, -y, -z) of the schema's OpenCV frame: pred.py:44-46
refuses joints that all have z > 0), HO-3D's joint order (ho3d@2fd6ee1 eval.py:185-197, pred.py:55-68). handdata
predictions have no mesh: each verts entry is the same 21 joints, which eval.py scores as a non-MANO point set (its
mesh error is skipped, its F-scores then describe joints, not a mesh).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handdata.core.joints import MANO21_TO_HO3D21
from handdata.evaluation.inputs import batches
from handdata.evaluation.submit import SubmitSummary, WriteChecked, load_json, numbers, units_problem
from handdata.io.atomic import json_bytes
from handdata.io.errors import HanddataError

OPENCV_TO_OPENGL = np.array([1.0, -1.0, -1.0])  # diag(1, -1, -1), its own inverse
HO3D_DB_SIZE = {"v2": 11524, "v3": 20137}  # utils/vis_utils.py db_size('evaluation'): eval.py asserts one of them


def write(dataset, predictions, out: Path, write_checked: WriteChecked, offset: bool = False) -> SubmitSummary:
    """One entry per listed evaluation frame, in evaluation.txt's order."""
    from handdata.evaluation.submit import open_joints_3d

    data, pred = open_joints_3d(dataset, predictions, "ho3d")
    try:
        ordered = _entries(data, pred)
    finally:
        pred.close()
    write_checked(json_bytes([ordered, ordered], indent=None))
    return SubmitSummary("ho3d", out, len(ordered), len(ordered), ["OpenGL metres in evaluation.txt's order; zip -j "
                                                                   "pred.zip pred.json for Codalab, or eval.py with "
                                                                   "the released GT"])


def _entries(data, pred) -> list:
    xyz: dict[int, list] = {}
    for batch in batches(data, pred, fields={"joints_3d", "joints_valid", "meta"}):
        for i in range(len(batch)):
            meta = batch.meta_of(i)
            if meta.get("release") != "ho3d" or not isinstance(meta.get("list_index"), int):
                raise HanddataError(data.path, batch.sample_id[i], "not an HO-3D row converted by handdata (H2O-3D's "
                                    "two hands are not what ho3d's eval.py scores)")
            joints = batch.pred[("right", "3d")][i]
            if not np.isfinite(joints).all():
                raise HanddataError(pred.source, f"{batch.sample_id[i]} right hand", "no prediction: eval.py takes "
                                    "one entry per line of evaluation.txt (eval.py:194-197)")
            gl = joints[MANO21_TO_HO3D21].astype(np.float64) * OPENCV_TO_OPENGL  # OpenCV -> HO-3D's OpenGL, mano21 -> HO-3D
            xyz[meta["list_index"]] = gl.tolist()
    missing = sorted(set(range(max(xyz, default=-1) + 1)) - set(xyz))
    if missing:
        raise HanddataError(data.path, None, f"line {missing[0] + 1} of evaluation.txt has no row: pred.json needs "
                            "every listed frame, in order (convert the whole evaluation split)")
    return [xyz[k] for k in range(len(xyz))]


def check(file: Path, dataset=None, offset: bool | None = None) -> tuple[list[str], list[str]]:
    value = load_json(file)
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, list) for v in value)):
        return ["expected [xyz_list, verts_list] (eval.py:194)"], []
    xyz, verts = value
    problems = [] if len(xyz) == len(verts) else [f"{len(xyz)} xyz entries but {len(verts)} verts entries"]
    hands = []
    for k, (joints, points) in enumerate(zip(xyz, verts)):
        joints, points = numbers(joints, (21, 3)), numbers(points, (None, 3))
        if isinstance(joints, str) or isinstance(points, str) or not len(points):
            why = joints if isinstance(joints, str) else points if isinstance(points, str) else "no vertices"
            problems.append(f"entry {k}: expected 21 x 3 joints and N x 3 vertices: {why}")
            continue
        if (joints[:, 2] > 0).all() or (points[:, 2] > 0).all():
            problems.append(f"entry {k}: every z > 0: not HO-3D's OpenGL frame (pred.py:44-46 refuses it)")
        hands.append(joints)
    problems += units_problem(hands, 1.0, "metres")
    sizes = ", ".join(f"{v} ({k})" for k, v in HO3D_DB_SIZE.items())
    facts = [f"{len(xyz)} entries; a whole evaluation split has {sizes}, which eval.py asserts"]
    if dataset is not None:
        if len(dataset) != len(xyz):
            problems.append(f"{len(xyz)} entries for the dataset's {len(dataset)} evaluation frames")
        facts.append(f"coverage checked against {dataset.path}")
    return problems, facts
