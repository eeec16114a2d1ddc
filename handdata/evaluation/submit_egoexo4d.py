"""The Ego-Exo4D hand-pose challenge's prediction file, and its check (EGO4D/ego-exo4d-egopose@2494c0d1
handpose/evaluation/README.md:9-21, evaluate.py:84-132).

`{take_uid: {frame: {"right_hand_3d": 21 x 3, "left_hand_3d": ...}}}`: metres, the Aria camera frame, OpenPose
joint order. evaluate.py walks the ground truth (take, frame, right then left) and, for every hand whose GT
`{side}_hand_3d` is not empty, reads the prediction as a (21, 3) array (evaluate.py:103-108: a missing one
raises KeyError, another shape AssertionError); other entries are never read. `offset=True` writes
wrist-relative joints for `evaluate.py --offset` (the scorer adds the GT wrist back), else absolute ones.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from handdata.core.joints import MANO21_TO_OPENPOSE21, parents
from handdata.core.schema import SIDES, given
from handdata.evaluation.inputs import UnitsCheck, batches
from handdata.evaluation.submit import (SubmitSummary, WriteChecked, bone_order_problem, load_json, numbers,
                                        units_problem)
from handdata.io.atomic import json_bytes
from handdata.io.errors import HanddataError

OPENPOSE_PARENTS = parents("openpose21")
KEYS = tuple(f"{side}_hand_3d" for side in SIDES)


def write(dataset, predictions, out: Path, write_checked: WriteChecked, offset: bool = False) -> SubmitSummary:
    from handdata.evaluation.submit import open_joints_3d

    data, pred = open_joints_3d(dataset, predictions, "egoexo4d")
    try:
        result, hands = _entries(data, pred, offset)
    finally:
        pred.close()
    write_checked(json_bytes(result, indent=None))
    note = ("wrist-relative joints: score with evaluate.py --offset" if offset else
            "absolute camera-frame joints: score with evaluate.py without --offset")
    return SubmitSummary("egoexo4d", out, hands, sum(len(f) for f in result.values()), [note])


def _entries(data, pred, offset: bool) -> tuple[dict, int]:
    result: dict[str, dict[str, dict]] = {}
    hands = 0
    units = UnitsCheck(pred.source)  # eval's rule: hands 10x the GT's are another unit
    for batch in batches(data, pred):
        units.add(batch)
        for side in SIDES:
            hand = batch.hands[side]
            needed = hand.present & np.isfinite(hand.joints_3d[:, 0]).all(1)  # the scorer's "non-empty hand_3d"
            joints = batch.pred[(side, "3d")]
            have = np.isfinite(joints).all((1, 2))
            missing = needed & ~have
            if missing.any():
                i = int(np.argmax(missing))
                meta = batch.meta_of(i)
                raise HanddataError(pred.source, f"take {meta.get('take_uid')} frame {int(batch.frame[i])} {side} hand",
                                    "no prediction: Ego-Exo4D's evaluate.py scores every annotated hand and raises "
                                    "without one (evaluate.py:103-108)")
            for i in np.flatnonzero(have):
                take = batch.meta_of(i).get("take_uid")
                if not isinstance(take, str):
                    raise HanddataError(data.path, batch.sample_id[i], "no take_uid in meta: not an Ego-Exo4D dataset")
                value = joints[i] - joints[i, 0] if offset else joints[i]
                result.setdefault(take, {}).setdefault(str(int(batch.frame[i])), {})[f"{side}_hand_3d"] = \
                    value[MANO21_TO_OPENPOSE21].round(7).tolist()  # 0.1 µm
                hands += 1
    units.check()
    return result, hands


def check(file: Path, dataset, offset: bool | None = None) -> tuple[list[str], list[str]]:
    value = load_json(file)
    problems, facts, hands = [], [], []
    if not isinstance(value, dict):
        return ["expected {take_uid: {frame: {right_hand_3d, left_hand_3d}}}"], facts
    for take, frames in value.items():
        if not isinstance(frames, dict):
            problems.append(f"take {take}: expected {{frame: {{...}}}}")
            continue
        for frame, entry in frames.items():
            if not isinstance(entry, dict) or not set(entry) & set(KEYS):
                problems.append(f"take {take} frame {frame}: expected right_hand_3d and/or left_hand_3d")
                continue
            for key in KEYS:
                if key in entry:
                    joints = numbers(entry[key], (21, 3))
                    if isinstance(joints, str):
                        problems.append(f"take {take} frame {frame} {key}: {joints} (evaluate.py reads 21 x 3 "
                                        "numbers)")
                    else:
                        hands.append(joints)
    if hands:
        relative = bool(np.abs(np.array([h[0] for h in hands])).max() < 1e-6)
        facts.append(f"{len(hands)} hands; joints are "
                     + ("wrist-relative (evaluate.py --offset)" if relative else "absolute (evaluate.py without --offset)"))
        if offset is not None and offset != relative:
            problems.append("the joints are " + ("wrist-relative" if relative else "absolute") + " but the check was "
                            "asked for " + ("--offset" if offset else "absolute joints"))
        problems += units_problem(hands, 1.0, "metres")
        problems += bone_order_problem(hands[:200], OPENPOSE_PARENTS, parents("mano21"),
                                       "OpenPose (wrist, thumb 1-4, index 1-4, ...)", "mano21")
    if dataset is not None:
        problems += _coverage(value, dataset)
        facts.append(f"coverage checked against {dataset.path}")
    return problems, facts


def _coverage(value: dict, data) -> list[str]:
    """The first GT hand evaluate.py would find no (21, 3) prediction for, in the order it reads them."""
    columns = ["sample_id", "frame", "meta"] + [f"{s}_{c}" for s in SIDES for c in ("valid", "joints_3d")]
    for table in data.iter_batches(columns):
        metas = table.column("meta").to_pylist()
        frames = table.column("frame").to_pylist()
        needed = {side: [bool(p) and h for p, h in zip(table.column(f"{side}_valid").to_pylist(),
                                                        given(table.column(f"{side}_joints_3d")).tolist())]
                  for side in SIDES}
        for i in range(table.num_rows):  # frame by frame, right then left: the order evaluate.py reads them in
            for side in SIDES:
                if needed[side][i]:
                    take = json.loads(metas[i]).get("take_uid")
                    frames_of = value.get(take) if isinstance(take, str) else None
                    entry = frames_of.get(str(frames[i])) if isinstance(frames_of, dict) else None
                    if not isinstance(entry, dict) or f"{side}_hand_3d" not in entry:
                        return [f"take {take} frame {frames[i]} {side} hand: missing (evaluate.py would raise here; "
                                "the first missing one)"]
    return []
