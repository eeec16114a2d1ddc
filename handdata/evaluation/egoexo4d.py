"""The `egoexo4d` protocol: the Ego-Exo4D hand-pose challenge's scorer (EGO4D/ego-exo4d-egopose@2494c0d1,
handpose/evaluation/evaluate.py:30-132).

A GT hand is scored when the ground truth has its 3D (`{side}_hand_3d` non-empty: handdata's `{side}_valid` with
3D joints); its joints are the valid 3D ones (`{side}_hand_valid_3d`). Per hand: MPJPE = the mean over those joints
of || P - G || (camera frame, no alignment), x 1000; with `--offset` (mpjpe_offset_mm) the prediction is taken
as wrist-relative and the GT wrist added back, i.e. here || (P - P_0) + G_0 - G ||; PA-MPJPE = the similarity
Procrustes error on the same joints (reflections removed). Both are means over hand instances (all frames, both
sides), not over joints. A scored hand without a prediction makes the official script raise: here it is an
error naming the first one (`handdata submit egoexo4d` writes a file that has them all).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.io.errors import HanddataError
from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol
from handdata.core.schema import SIDES

MM = 1000.0


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    for side in SIDES:
        hand = batch.hands[side]
        scored = hand.present & np.isfinite(hand.joints_3d[:, 0]).all(1)
        valid = hand.joints_valid & np.isfinite(hand.joints_3d).all(-1)
        pred = batch.pred[(side, "3d")]
        predicted = np.isfinite(pred).all((1, 2))
        missing = scored & ~predicted
        if missing.any():
            i = int(np.argmax(missing))
            raise HanddataError(None, f"sample_id {batch.sample_id[i]}", f"no {side} hand prediction: Ego-Exo4D's "
                                "evaluate.py scores every GT hand and raises without one (evaluate.py:103-108)")
        g = hand.joints_3d
        out[f"{side}_mpjpe"] = np.where(scored, metrics.hand_means(metrics.joint_errors(pred, g), valid) * MM, np.nan)
        offset = pred - pred[:, :1] + g[:, :1]
        out[f"{side}_offset"] = np.where(scored, metrics.hand_means(metrics.joint_errors(offset, g), valid) * MM, np.nan)
        aligned = metrics.similarity_align(pred, g, valid, min_joints=2)  # p_mpjpe aligns 2 joints too
        out[f"{side}_pa"] = np.where(scored, metrics.hand_means(metrics.joint_errors(aligned, g), valid) * MM, np.nan)
        out[f"{side}_scored"] = scored
        out[f"{side}_few"] = scored & (valid.sum(1) < 2)
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    def over_hands(key: str) -> float | None:
        return metrics.nanmean(np.concatenate([v[f"{s}_{key}"][rows & v[f"{s}_scored"]] for s in SIDES]))

    return {"metrics": {"mpjpe_mm": over_hands("mpjpe"), "mpjpe_offset_mm": over_hands("offset"),
                        "pa_mpjpe_mm": over_hands("pa")},
            "counts": {"hands": int(sum((v[f"{s}_scored"] & rows).sum() for s in SIDES)),
                       "hands_under_2_valid_joints": int(sum((v[f"{s}_few"] & rows).sum() for s in SIDES))}}


PROTOCOL = Protocol(
    name="egoexo4d",
    title="Ego-Exo4D's hand pose challenge (evaluate.py), with and without --offset",
    source="EGO4D/ego-exo4d-egopose@2494c0d1 handpose/evaluation/evaluate.py:30-132",
    choices={"root": "none (mpjpe_mm: camera frame); --offset (mpjpe_offset_mm): the GT wrist added to "
                     "wrist-relative predictions", "alignment": "pa_mpjpe: similarity, no reflection",
             "joints": "the valid 3D joints of each GT hand with 3D", "averaging": "per hand, then over hand instances",
             "2d_normaliser": "-", "quantisation": "none",
             "missing_hands": "an error (the official script raises)", "units": "mm"},
    headline=(("MPJPE mm", ("mpjpe_mm",)), ("MPJPE --offset mm", ("mpjpe_offset_mm",)),
              ("P-MPJPE mm", ("pa_mpjpe_mm",))),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d", "joints_valid"}),
    rows=rows, reduce=reduce,
    departs=("a GT hand with fewer than 2 valid 3D joints (counts: hands_under_2_valid_joints): evaluate.py's "
             "p_mpjpe divides by a zero norm and raises LinAlgError ('SVD did not converge') with one such joint, and "
             "makes both final means NaN with none (evaluate.py:47-81, 129-130; run out of tree); here MPJPE scores "
             "its one valid joint and PA-MPJPE leaves the hand out",),
    quoted_by="the Ego-Exo4D hand pose challenge (EvalAI) and its baselines",
)
