"""The `ho3d` protocol: HO-3D's joint scores (shreyashampali/ho3d@2fd6ee1 eval.py:46-93, 200-300, 326-336;
utils/eval_util.py), FreiHAND's scorer re-purposed (README.md:180-181).

Samples: hands with all 21 joints (the scorer compares every joint, `vis = ones`); the evaluation split as HO-3D
releases it gives only the root joint, so its rows are counted (`hands_root_only`) and not scored unless they were
converted with the released ground truth. Three alignments, each on metres: unaligned; scale and translation
(align_sc_tr: the prediction scaled by || GT_j4 - GT_j0 || / || P_j4 - P_j0 || (j4: middle1; left unscaled where
|| P_j4 - P_j0 || = 0) and moved to the GT wrist); Procrustes (align_w_scale: unit-norm + 1e-8, orthogonal
Procrustes, a reflection may be chosen, + scale). EvalUtil: per keypoint the mean error and the AUC of its PCK
curve over linspace(0, 0.05, 100) m, then the mean over keypoints; means in cm as scores.txt writes them. The
scorer reads OpenGL coordinates: every score here is invariant under the flip to OpenCV (a rotation of both sets),
so rows are scored as they are stored. Mesh scores need 778 vertices: not computed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from handdata.core.joints import MANO21_NAMES
from handdata.core.schema import SIDES
from handdata.evaluation import metrics
from handdata.evaluation.inputs import Batch
from handdata.evaluation.protocol import Protocol

CM = 100.0
THRESHOLDS_M = np.linspace(0.0, 0.05, 100)  # get_measures(0.0, 0.05, 100)
SCALE_JOINT = MANO21_NAMES.index("middle1")  # align_sc_tr's mtx[4] in HO-3D's order (MANO's), by name
KEYS = (("raw", "xyz"), ("procrustes", "xyz_procrustes_al"), ("scale_trans", "xyz_scale_trans_al"))


def align_scale_translation(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """eval.py:46-65 for (N, 21, 3): pred scaled to the GT's wrist -> middle1 length, its wrist put on the GT's."""
    s = metrics.lengths(pred[:, SCALE_JOINT] - pred[:, 0])
    scaled = np.where((s > 0)[:, None, None], pred / np.where(s > 0, s, 1.0)[:, None, None], pred)
    scaled = scaled * metrics.lengths(gt[:, SCALE_JOINT] - gt[:, 0])[:, None, None]
    return scaled - scaled[:, :1] + gt[:, :1]


def rows(batch: Batch) -> dict[str, np.ndarray]:
    out = {}
    for side in SIDES:
        hand = batch.hands[side]
        gt, pred = hand.joints_3d, batch.pred[(side, "3d")]
        complete = hand.present & hand.joints_valid.all(1) & np.isfinite(gt).all((1, 2))
        scored = complete & np.isfinite(pred).all((1, 2))
        weights = np.repeat(scored[:, None], gt.shape[1], 1)
        errors = {"raw": metrics.joint_errors(pred, gt),
                  "procrustes": metrics.joint_errors(metrics.freihand_align(gt, pred, weights), gt),
                  "scale_trans": metrics.joint_errors(align_scale_translation(gt, pred), gt)}
        for name, value in errors.items():
            out[f"{side}_{name}"] = np.where(scored[:, None], value, np.nan)
        out[f"{side}_missing"] = complete & ~scored
        out[f"{side}_root_only"] = hand.present & ~complete & hand.joints_valid[:, 0] & (hand.joints_valid.sum(1) == 1)
    return out


def reduce(v: dict[str, np.ndarray], rows: np.ndarray) -> dict[str, Any]:
    out = {}
    for key, name in KEYS:
        errors = np.concatenate([v[f"{s}_{key}"][rows] for s in SIDES])
        m = metrics.per_keypoint(errors, np.isfinite(errors), THRESHOLDS_M)
        out[f"{name}_mean3d"] = None if m["mean"] is None else m["mean"] * CM
        out[f"{name}_auc3d"] = m["auc"]
    count = lambda key: int(sum((v[f"{s}_{key}"] & rows).sum() for s in SIDES))  # noqa: E731
    hands = int(sum(np.isfinite(v[f"{s}_raw"][rows]).all(1).sum() for s in SIDES))
    return {"metrics": out, "counts": {"hands": hands, "hands_missing": count("missing"),
                                       "hands_root_only": count("root_only")}}


PROTOCOL = Protocol(
    name="ho3d",
    title="HO-3D's joint error and AUC: unaligned, scale-translation aligned, Procrustes aligned (cm)",
    source="shreyashampali/ho3d@2fd6ee1 eval.py:46-93, 200-300, 326-336; utils/eval_util.py:53-94",
    choices={"root": "none (unaligned); the wrist (scale-translation); the centroid (Procrustes)",
             "alignment": "none / align_sc_tr (scale by wrist -> middle1, wrist to the GT's) / align_w_scale",
             "joints": "all 21 (vis = ones); hands with only the root joint are counted, not scored",
             "averaging": "per keypoint over hands (mean, PCK AUC), then the mean over keypoints",
             "2d_normaliser": "-", "quantisation": "none", "missing_hands": "left out and counted",
             "units": "cm (means, as scores.txt), AUC over linspace(0, 0.05, 100) m"},
    headline=(("KP err cm", ("xyz_mean3d",)), ("ST err cm", ("xyz_scale_trans_al_mean3d",)),
              ("PA err cm", ("xyz_procrustes_al_mean3d",)), ("PA AUC", ("xyz_procrustes_al_auc3d",))),
    kinds=frozenset({"3d"}),
    reads=frozenset({"joints_3d", "joints_valid"}),
    rows=rows, reduce=reduce, datasets=("ho3d",),
    reproduces=("align_sc_tr leaves the prediction unscaled where its wrist -> middle1 length is 0 (eval.py:52-53): "
                "finite, while the README's zero predictor shows NaN (the server ran other code)",),
    departs=("mesh errors and F-scores are not computed: predictions here are joints",
             "a hand without a prediction is left out and counted: eval.py asserts one entry per listed frame "
             "(eval.py:194-197); `handdata submit ho3d` refuses such predictions"),
    quoted_by="HO-3D v2/v3 Codalab leaderboards and the papers reporting them (HaMeR, WiLoR, HandOccNet, ...)",
)
