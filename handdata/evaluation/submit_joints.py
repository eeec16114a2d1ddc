"""DexYCB's HPE result file and HO-3D's pred.json, written from joint predictions, and their checks.

- dexycb: a text file, one line per sample, 64 comma-separated numbers: the toolkit's sample index, then the 21
  joints x, y, z in mm, camera frame, the toolkit's joint order (dex-ycb-toolkit@64551b0 README.md:392-395; read by
  hpe_eval.py:116-130, which asserts a line for every labelled sample, :161). The index is the row's meta
  `dexycb_index`; lines in index order.
- ho3d: `pred.json` = [xyz_list, verts_list], one entry per line of evaluation.txt in its order (the row's meta
  `list_index`), metres, HO-3D's OpenGL camera frame (X_gl = (x, -y, -z) of the schema's OpenCV frame: pred.py:44-46
  refuses joints that all have z > 0), HO-3D's joint order (ho3d@2fd6ee1 eval.py:185-197, pred.py:55-68). handdata
  predictions have no mesh: each verts entry is the same 21 joints, which eval.py scores as a non-MANO point set
  (its mesh error is skipped, its F-scores then describe joints, not a mesh).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from handdata.converters.dexycb import DEXYCB_TO_MANO21
from handdata.core.joints import HO3D_TO_MANO21
from handdata.core.schema import SIDES
from handdata.evaluation.inputs import batches
from handdata.io.atomic import write_atomic, write_json_atomic
from handdata.io.errors import HanddataError

TO_TOOLKIT = np.argsort(DEXYCB_TO_MANO21)  # toolkit[k] = mano21[TO_TOOLKIT[k]]
TO_HO3D = np.argsort(HO3D_TO_MANO21)
OPENCV_TO_OPENGL = np.array([1.0, -1.0, -1.0])  # diag(1, -1, -1), its own inverse
MM = 1000.0
HAND_SIZE_M = (0.04, 0.4)  # a human hand's joints span this, in metres
HO3D_DB_SIZE = {"v2": 11524, "v3": 20137}  # utils/vis_utils.py db_size('evaluation'): eval.py asserts one of them


def _labelled(hand, i: int) -> bool:
    return bool(hand.present[i] and hand.joints_valid[i].all() and np.isfinite(hand.joints_3d[i]).all())


def write_dexycb(data, pred, out: Path) -> tuple[int, int]:
    """(lines, labelled samples); refuses predictions that leave a labelled sample out (the scorer asserts)."""
    lines: dict[int, str] = {}
    labelled = 0
    for batch in batches(data, pred, fields={"joints_3d", "joints_valid", "meta"}):
        for i in range(len(batch)):
            index = batch.meta_of(i).get("dexycb_index")
            if not isinstance(index, int):
                raise HanddataError(data.path, batch.sample_id[i], "no dexycb_index in meta: not a DexYCB dataset "
                                    "converted by handdata")
            for side in SIDES:
                hand, joints = batch.hands[side], batch.pred[(side, "3d")][i]
                needed = _labelled(hand, i)
                labelled += needed
                if not np.isfinite(joints).all():
                    if needed:
                        raise HanddataError(pred.source, f"{batch.sample_id[i]} {side} hand", "no prediction: the "
                                            "toolkit asserts a line for every labelled sample (hpe_eval.py:161)")
                    continue
                if hand.present[i] or needed:
                    mm = joints[TO_TOOLKIT].astype(np.float64) * MM  # metres -> mm, mano21 -> the toolkit's order
                    lines[index] = ",".join([str(index)] + [repr(float(v)) for v in mm.reshape(-1)])
    write_atomic(out, "".join(f"{lines[k]}\n" for k in sorted(lines)))
    return len(lines), labelled


def check_dexycb(file: Path, dataset=None) -> tuple[list[str], list[str]]:
    problems, seen = [], {}
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise HanddataError(file, None, f"unreadable ({exc})") from None
    for number, line in enumerate(text.splitlines(), start=1):
        parts = line.split(",")
        if len(parts) != 64:  # hpe_eval.py:123-126 raises
            problems.append(f"line {number}: {len(parts)} comma-separated numbers, the scorer reads 64")
            continue
        try:
            index, values = int(parts[0]), np.array(parts[1:], np.float64).reshape(21, 3)
        except ValueError:
            problems.append(f"line {number}: not an index and 63 numbers")
            continue
        if index in seen:
            problems.append(f"line {number}: index {index} again (line {seen[index]}): the scorer keeps the last")
        seen[index] = number
        problems += _hand_problems(f"line {number}", values / MM)
    facts = [f"{len(seen)} samples"]
    if dataset is not None:
        from handdata.dataset.open import Dataset

        data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
        table = data.to_table(columns=["meta"] + [f"{s}_{c}" for s in SIDES for c in ("valid", "joints_valid")])
        labelled = np.zeros(table.num_rows, bool)
        for side in SIDES:  # a DexYCB hand is labelled whole: valid, with its 21 joints
            joints_valid = np.array(table.column(f"{side}_joints_valid").to_pylist(), bool).reshape(-1, 21)
            labelled |= np.array(table.column(f"{side}_valid").to_pylist(), bool) & joints_valid.all(1)
        metas = table.column("meta").to_pylist()
        needed = [json.loads(metas[i])["dexycb_index"] for i in np.flatnonzero(labelled)]
        missing = sorted(set(needed) - set(seen))
        if missing:
            problems.append(f"{len(missing)} labelled samples have no line (the first: index {missing[0]}); the "
                            "scorer asserts every one (hpe_eval.py:161)")
        facts.append(f"coverage checked against {dataset}: {len(needed)} labelled samples")
    return problems, facts


def write_ho3d(data, pred, out: Path) -> tuple[int, int]:
    """(entries, entries): one per listed evaluation frame, in evaluation.txt's order."""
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
            gl = joints[TO_HO3D].astype(np.float64) * OPENCV_TO_OPENGL  # OpenCV -> HO-3D's OpenGL, mano21 -> HO-3D
            xyz[meta["list_index"]] = gl.tolist()
    missing = sorted(set(range(max(xyz, default=-1) + 1)) - set(xyz))
    if missing:
        raise HanddataError(data.path, None, f"line {missing[0] + 1} of evaluation.txt has no row: pred.json needs "
                            "every listed frame, in order (convert the whole evaluation split)")
    ordered = [xyz[k] for k in range(len(xyz))]
    write_json_atomic(out, [ordered, ordered], indent=None)
    return len(ordered), len(ordered)


def check_ho3d(file: Path, dataset=None) -> tuple[list[str], list[str]]:
    from handdata.io.jsonfiles import read_json

    value = read_json(file)
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, list) for v in value)):
        return ["expected [xyz_list, verts_list] (eval.py:194)"], []
    xyz, verts = value
    problems = [] if len(xyz) == len(verts) else [f"{len(xyz)} xyz entries but {len(verts)} verts entries"]
    for k, (joints, points) in enumerate(zip(xyz, verts)):
        try:
            joints, points = np.array(joints, np.float64), np.array(points, np.float64)
        except (ValueError, TypeError):
            problems.append(f"entry {k}: not arrays of numbers")
            continue
        if joints.shape != (21, 3) or points.ndim != 2 or points.shape[1:] != (3,) or not len(points):
            problems.append(f"entry {k}: expected 21 x 3 joints and N x 3 vertices, got {joints.shape}, {points.shape}")
            continue
        if (joints[:, 2] > 0).all() or (points[:, 2] > 0).all():
            problems.append(f"entry {k}: every z > 0: not HO-3D's OpenGL frame (pred.py:44-46 refuses it)")
        problems += _hand_problems(f"entry {k}", joints)
    sizes = ", ".join(f"{v} ({k})" for k, v in HO3D_DB_SIZE.items())
    facts = [f"{len(xyz)} entries; a whole evaluation split has {sizes}, which eval.py asserts"]
    if dataset is not None:
        from handdata.dataset.open import Dataset

        rows = len(dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False))
        if rows != len(xyz):
            problems.append(f"{len(xyz)} entries for the dataset's {rows} evaluation frames")
        facts.append(f"coverage checked against {dataset}")
    return problems, facts


def _hand_problems(where: str, joints_m: np.ndarray) -> list[str]:
    if not np.isfinite(joints_m).all():
        return [f"{where}: not finite"]
    extent = float(np.ptp(joints_m, 0).max())
    if not HAND_SIZE_M[0] <= extent <= HAND_SIZE_M[1] and not math.isclose(extent, 0.0):
        return [f"{where}: the hand spans {extent:.3g} m: another unit?"]
    return []
