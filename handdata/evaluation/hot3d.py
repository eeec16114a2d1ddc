"""The `hot3d` protocol: the Multiview Egocentric Hand Tracking Challenge's pose metrics on HOT3D
(facebookresearch/hand_tracking_toolkit@ffb20d0 hand_tracking_toolkit/metrics.py:32-58, 132-275, evaluation.py:101-146;
scripts/write_annotations_files.py:78-138).

Entries: one per (clip, frame, hand) for every 10th frame (frame % 10 == 0: the README's `--every-n-frames 10`,
counted in tar order, which is frame order), for the hands the ground truth has an entry for: those with a crop
camera (`hot3d_entry` in the frame's meta, written by the converter), whatever their visibility. Each entry is
scored on one row: the first stream (214-1, 1201-1, 1201-2) whose row has the hand's joints (a stream that does not
see it has them too, with `{side}_valid` false) and a prediction for it; `handdata submit hot3d` takes the MANO
prediction of the same first stream, so both score the same prediction. Landmarks: the toolkit's 19
(`LANDMARKS_TO_EVAL`: the 20 canonical UmeTrack landmarks without the wrist, "MANO's wrist location is very
different from UmeTrack's"), as mano21 joints by name; absolute, no alignment (distances are the same in the
world and in the row's camera frame, where handdata keeps joints), millimetres. Per clip: MPJPE (mean over
entries x 19), PCK_AUC (the PCK curve at 101 thresholds 0..50 mm, in percent, trapezoid area / 50) and
FINGERTIP_PCK_AUC (the same on the five fingertips); then the clips' average weighted by their entries.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.converters.hot3d import STREAM_ORDER
from handdata.core import umetrack
from handdata.core.joints import MANO21_NAMES, UMETRACK21_NAMES
from handdata.core.schema import SIDES
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol

MM = 1000.0
EVERY_N_FRAMES = 10
THRESHOLDS_MM = np.linspace(0, 50, 101)  # metrics.py:32-33 (torch.linspace(0, 50, 101))
STREAM_RANK = {stream: rank for rank, stream in enumerate(STREAM_ORDER)}  # the converter's order of entry rows
# LANDMARKS_TO_EVAL (metrics.py:37-58): the 20 canonical UmeTrack landmarks (HOT3D's order) without the wrist
EVAL_NAMES = tuple(n for n in UMETRACK21_NAMES[:20] if n != "wrist")
EVAL_JOINTS = np.array([MANO21_NAMES.index(n) for n in EVAL_NAMES])  # LANDMARKS_TO_EVAL, metrics.py:37-58
FINGERTIPS = slice(0, 5)  # FINGERTIP_IDX = range(5), of the 19


def rows(batch: Batch) -> dict[str, np.ndarray]:
    n = len(batch)
    scored = (batch.frame % EVERY_N_FRAMES == 0) & (batch.dataset == "hot3d")
    entries = {side: np.zeros(n, bool) for side in SIDES}
    for i in np.flatnonzero(scored):
        for side in batch.meta_of(i).get("hot3d_entry") or ():
            if side in entries:
                entries[side][i] = True
    out = {"key": np.array([f"{s}/{f}" for s, f in zip(batch.groups["sequence"], batch.frame)], dtype=object),
           "sequence": batch.groups["sequence"],
           "rank": np.array([STREAM_RANK.get(c, 9) for c in batch.groups["camera"]])}
    for side in SIDES:
        hand = batch.hands[side]
        gt = hand.joints_3d[:, EVAL_JOINTS]
        pred = batch.pred[(side, "3d")][:, EVAL_JOINTS]
        has_gt = scored & ~hand.excluded & np.isfinite(gt).all((1, 2))  # seen in this stream or not (the GT's rule)
        predicted = np.isfinite(pred).all((1, 2))
        out[f"{side}_entry"] = entries[side]
        out[f"{side}_candidate"] = has_gt & predicted
        out[f"{side}_gt"] = has_gt
        with np.errstate(invalid="ignore"):
            out[f"{side}_errors"] = np.linalg.norm(pred - gt, axis=-1) * MM  # (n, 19)
    return out


def pck_auc(errors: np.ndarray) -> float:
    """metrics.py:132-201: the PCK curve (percent) at THRESHOLDS_MM over all errors, trapezoid area / 50."""
    flat = errors.reshape(-1)
    curve = np.array([(flat <= t).mean() * 100 if flat.size else 0.0 for t in THRESHOLDS_MM])
    area = (np.diff(THRESHOLDS_MM) * (curve[1:] + curve[:-1]) * 0.5).sum()
    return float(area / (THRESHOLDS_MM[-1] - THRESHOLDS_MM[0]))


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    chosen: dict[tuple[str, str], tuple[int, int]] = {}  # (frame key, side) -> (rank, row) of the row scored
    wanted, missing = set(), 0
    for side in SIDES:
        wanted.update((k, side) for k in v["key"][rows & v[f"{side}_entry"]])
        for i in np.flatnonzero(rows & v[f"{side}_candidate"]):
            entry = (v["key"][i], side)
            if entry not in chosen or v["rank"][i] < chosen[entry][0]:
                chosen[entry] = (int(v["rank"][i]), int(i))
    per_sequence: dict[str, list[np.ndarray]] = {}
    for key, side in sorted(wanted):
        if (key, side) not in chosen:
            missing += 1
            continue
        i = chosen[(key, side)][1]
        per_sequence.setdefault(v["sequence"][i], []).append(v[f"{side}_errors"][i])
    metrics: dict[str, Any] = {"MPJPE": None, "PCK_AUC": None, "FINGERTIP_PCK_AUC": None}
    if per_sequence:
        values, weights = [], []
        for sequence in sorted(per_sequence):
            errors = np.stack(per_sequence[sequence])  # (entries, 19) mm
            values.append((errors.mean(), pck_auc(errors), pck_auc(errors[:, FINGERTIPS])))
            weights.append(len(errors))
        mean = np.average(np.array(values), axis=0, weights=weights)  # evaluation.py:101-113
        metrics = {"MPJPE": float(mean[0]), "PCK_AUC": float(mean[1]), "FINGERTIP_PCK_AUC": float(mean[2])}
    return {"metrics": metrics, "counts": {"entries": len(wanted), "scored": len(wanted) - missing,
                                           "hands_missing": missing, "sequences": len(per_sequence)}}


PROTOCOL = Protocol(
    name="hot3d",
    title="The hand tracking challenge's MPJPE and PCK-AUC on HOT3D (19 landmarks, absolute)",
    source="facebookresearch/hand_tracking_toolkit@ffb20d0 hand_tracking_toolkit/metrics.py:32-58, 132-275, "
           "evaluation.py:101-146; scripts/write_annotations_files.py:78-138",
    choices={"root": "none (absolute positions)", "alignment": "none",
             "joints": "19 landmarks: the 20 canonical UmeTrack ones without the wrist",
             "averaging": "per clip over its entries (every 10th frame, each hand with a crop camera), then the "
                          "clips' mean weighted by their entries",
             "2d_normaliser": "-", "quantisation": "none", "missing_hands": "left out and counted",
             "units": "mm; PCK-AUC in percent over 0..50 mm (101 thresholds)"},
    headline=(("MPJPE mm", ("MPJPE",)), ("PCK-AUC %", ("PCK_AUC",)), ("fingertip PCK-AUC %", ("FINGERTIP_PCK_AUC",))),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d", "frame", "groups", "meta"}),
    rows=rows, reduce=reduce, datasets=("hot3d",),
    departs=("predictions are joints, compared as they are: the challenge computes them by MANO forward kinematics "
             "of the submitted pose with the GT shape (which needs MANO's licensed files); `handdata submit hot3d` "
             "writes that submission",
             "an entry without a prediction is left out and counted: the official scorer pairs entries by position "
             "and would compare the ones after it with the wrong hands"),
    quoted_by="the Multiview Egocentric Hand Tracking Challenge (ECCV 2024 HANDS workshop) and the papers on HOT3D",
)
