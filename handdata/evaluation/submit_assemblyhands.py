"""The AssemblyHands 3D pose challenge's (HANDS23) prediction file, and its check (ut-vision/HANDS2023-AssemblyHands
@8bdf13e challenge_submit.py:14-40, README.md:24-45).

`{"annotations": {seq: {"%06d" frame: {"world_coord": 42 x 3}}}}`: world millimetres, right hand joints 0-20, left
21-41, in AssemblyHands' order; one entry per frame of the template. A frame's hand is the mean of the predictions
of its cameras where the data file gives the hand's box (handdata's `{side}_valid`), each mapped to the world with
that frame's extrinsics ("merge them by ensemble", README.md:33-35); a hand whose box no camera gives is zeros
("Leave the prediction blank (fill in 0s) if the hand bbox is not provided in the data file", README.md:27),
whatever was predicted for it. A hand with a box that no camera predicts is zeros too, and counted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handdata.core import linalg
from handdata.core.joints import ASSEMBLYHANDS42_SIDES, MANO21_TO_ASSEMBLYHANDS21
from handdata.core.schema import SIDES
from handdata.evaluation.inputs import UnitsCheck, batches
from handdata.evaluation.submit import SubmitSummary, WriteChecked, load_json, numbers, units_problem
from handdata.io.atomic import json_bytes

MM = 1000.0


def write(dataset, predictions, out: Path, write_checked: WriteChecked, offset: bool = False) -> SubmitSummary:
    from handdata.evaluation.submit import open_joints_3d

    data, pred = open_joints_3d(dataset, predictions, "assemblyhands")
    try:
        sums, counts, boxed, unmapped = _world_sums(data, pred)
    finally:
        pred.close()
    annotations: dict[str, dict[str, dict]] = {}
    hands = unpredicted = 0
    for (seq, frame), total in sorted(sums.items()):
        n = np.repeat(counts[(seq, frame)], 21)[:, None]
        mean = np.where(n > 0, total / np.maximum(n, 1), 0.0)
        hands += int((counts[(seq, frame)] > 0).sum())
        unpredicted += int((boxed[(seq, frame)] & (counts[(seq, frame)] == 0)).sum())
        annotations.setdefault(seq, {})[f"{frame:06d}"] = {"world_coord": mean.round(4).tolist()}
    write_checked(json_bytes({"annotations": annotations}, indent=None))
    notes = ["world mm, right 0-20 and left 21-41 in AssemblyHands' order; zip it for the server"]
    if unpredicted:
        notes.append(f"{unpredicted} hands with a GT box have no prediction in any camera: written as zeros")
    if unmapped:
        notes.append(f"{unmapped} camera predictions left out: their frame has no extrinsics for that camera")
    return SubmitSummary("assemblyhands", out, hands, sum(len(f) for f in annotations.values()), notes)


def _world_sums(data, pred) -> tuple[dict, dict, dict, int]:
    """Per (sequence, frame): the sum of the world predictions (42, 3) mm, the cameras summed per side, the sides
    some camera gives a box for; and how many predictions had no extrinsics to map them with."""
    sums: dict[tuple[str, int], np.ndarray] = {}
    counts: dict[tuple[str, int], np.ndarray] = {}
    boxed: dict[tuple[str, int], np.ndarray] = {}
    unmapped = 0
    units = UnitsCheck(pred.source)
    for batch in batches(data, pred):
        units.add(batch)
        for i in range(len(batch)):
            key = (str(batch.groups["sequence"][i]), int(batch.frame[i]))
            sums.setdefault(key, np.zeros((42, 3)))
            counts.setdefault(key, np.zeros(2))
            boxed.setdefault(key, np.zeros(2, bool))
            extrinsics = None
            for k, side in enumerate(SIDES):
                if not batch.hands[side].present[i]:
                    continue  # no box in this camera: its prediction is not used (README.md:27)
                boxed[key][k] = True
                joints = batch.pred[(side, "3d")][i]
                if not np.isfinite(joints).all():
                    continue
                if extrinsics is None:
                    extrinsics = batch.meta_of(i).get("extrinsics_mm")
                    extrinsics = np.asarray(extrinsics, np.float64) if isinstance(extrinsics, list) else np.zeros(0)
                if extrinsics.shape != (3, 4):
                    unmapped += 1
                    continue
                rotation, translation = extrinsics[:, :3], extrinsics[:, 3]
                world = linalg.matmul(joints * MM - translation, rotation)  # camera (m) -> world (mm): R^T (x - t)
                sums[key][ASSEMBLYHANDS42_SIDES[side]] += world[MANO21_TO_ASSEMBLYHANDS21]
                counts[key][k] += 1
    units.check()
    return sums, counts, boxed, unmapped


def check(file: Path, dataset, offset: bool | None = None) -> tuple[list[str], list[str]]:
    value = load_json(file)
    problems, facts, hands = [], [], []
    annotations = value.get("annotations") if isinstance(value, dict) else None
    if not isinstance(annotations, dict):
        return ['expected {"annotations": {seq: {frame: {"world_coord": 42 x 3}}}}'], facts
    coords: dict[tuple[str, str], np.ndarray] = {}
    for seq, frames in annotations.items():
        if not isinstance(frames, dict):
            problems.append(f"{seq}: expected {{frame: {{\"world_coord\": 42 x 3}}}}")
            continue
        for frame, entry in frames.items():
            array = numbers(entry.get("world_coord") if isinstance(entry, dict) else None, (42, 3))
            if isinstance(array, str):
                problems.append(f"{seq} {frame}: world_coord: {array} (mm)")
                continue
            coords[(seq, frame)] = array
            hands += [array[ASSEMBLYHANDS42_SIDES[s]] for s in SIDES if array[ASSEMBLYHANDS42_SIDES[s]].any()]
    problems += units_problem(hands, MM, "world millimetres")
    facts.append(f"{len(coords)} frames, {len(hands)} hands predicted")
    if dataset is not None:
        found, unpredicted = _coverage(coords, annotations, dataset)
        problems += found
        if unpredicted:
            facts.append(f"{unpredicted} hands with a GT box are zeros (no prediction)")
        facts.append(f"coverage checked against {dataset.path}")
    return problems, facts


def _coverage(coords: dict, annotations: dict, data) -> tuple[list[str], int]:
    """Problems: a frame of the dataset missing (the first), a hand whose box no camera gives that is not zeros;
    and the number of hands with a box that are zeros."""
    table = data.to_table(columns=["sequence", "frame", "right_valid", "left_valid"])
    boxed: dict[tuple[str, int], np.ndarray] = {}
    for seq, frame, right, left in zip(*(table.column(c).to_pylist() for c in table.column_names)):
        boxed.setdefault((seq, frame), np.zeros(2, bool))
        boxed[(seq, frame)] |= [bool(right), bool(left)]
    problems, unboxed, unpredicted = [], [], 0
    for (seq, frame), sides in sorted(boxed.items()):
        key = (seq, f"{frame:06d}")
        if key not in coords:
            if not isinstance(annotations.get(seq), dict) or key[1] not in annotations[seq]:
                problems.append(f"{seq} frame {key[1]}: missing (the template lists every frame)")
            continue
        for k, side in enumerate(SIDES):
            given = coords[key][ASSEMBLYHANDS42_SIDES[side]].any()
            if given and not sides[k]:
                unboxed.append(f"{seq} frame {key[1]} {side}")
            unpredicted += int(sides[k] and not given)
    if len(problems) > 1:
        problems = problems[:1] + [f"... and {len(problems) - 1} more frames missing"]
    if unboxed:
        problems.append(f"{unboxed[0]}: not zeros, but no camera has its box (README.md:27: fill in 0s); "
                        f"{len(unboxed)} hand(s) like it")
    return problems, unpredicted
