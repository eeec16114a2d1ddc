"""`handdata epichands audit`: checks of every hand's 2D keypoints, with a reason code each, and a visual report.
The shape rules (outside_image, duplicate_joint, collapsed_hand, finger_order) are those of the audit of every
dataset (handdata.quality.shape_rules.shape_checks); the mask, proportion and visibility rules are EpicHands' own.

Per hand and joint (only joints marked valid are judged; a hand's size is its valid joints' box diagonal):
  outside_image    a joint outside the image                                   value: px outside
  outside_mask     a joint farther from its hand's mask than 10% of the size   value: px from the mask
  in_other_mask    a joint inside the other hand's mask, outside its own (a side swap)   value: px from its own
  duplicate_joint  two joints closer than 1% of the size (at least 1 px)       value: px apart
  collapsed_hand   the valid joints span less than 8 px                        value: span px (hand level)
  bone_length      a bone longer than 2.5x what the hand's own scale predicts from a typical hand's proportions
                   (foreshortening only shortens bones in 2D, so only long ones are flagged)   value: the ratio
  finger_order     a finger doubling back: two consecutive bones pointing in opposite directions (cosine below
                   -0.8), as when two joints of a finger are swapped                 value: the cosine
  too_few_visible  fewer valid joints than --min-visible (default 4, the build's: WildHands' loader keeps sum > 3;
                   a set built with a lower minimum shows its extra hands here)   value: valid joints (hand level)
Writes DIR/flags.parquet (sample_id, side, joint (-1 for a hand), code, value), DIR/summary.json and
DIR/report.html: counts per check, a histogram of each check's measure over all hands, and a gallery of the
flagged hands' crops with the skeleton drawn (mano21 bones, a colour per finger, flagged joints ringed in red),
images embedded so that the page works offline.
"""

from __future__ import annotations

import html
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa


from handdata.core import masks
from handdata.io.atomic import replacing
from handdata.io.errors import HanddataError
from handdata.core.joints import MANO21_NAMES, SKELETON_EDGES, typical_bone_lengths
from handdata.core.schema import SIDES
from handdata.core.audit_flags import THRESHOLDS as SHAPE_THRESHOLDS
from handdata.quality.hand_report import (FINGER_COLOURS, HandAudit, crop_jpeg, histogram_svg, report_files,
                                          report_folder)
from handdata.quality.shape_rules import shape_checks

CHECKS = {
    "outside_image": "joint outside the image",
    "outside_mask": "joint outside its hand's mask (dilated by 10% of the hand's size)",
    "in_other_mask": "joint inside the other hand's mask, not its own (side swap)",
    "duplicate_joint": "two joints at one place",
    "collapsed_hand": "all joints within 8 px",
    "bone_length": "a bone 2.5x longer than the hand's proportions allow",
    "finger_order": "a finger doubles back on itself",
    "too_few_visible": "fewer valid joints than the minimum",
}
MASK_TOLERANCE = 0.10  # of the hand's size
DUPLICATE_FRACTION = SHAPE_THRESHOLDS["duplicate_joint"][0]  # the shape rules' thresholds are the audit's (one place)
COLLAPSED_PX = SHAPE_THRESHOLDS["collapsed_hand"][0]
BONE_RATIO = 2.5
REVERSAL_COSINE = SHAPE_THRESHOLDS["finger_order"][0]
GALLERY_LIMIT = 60
# per check: what the per-hand measure (histograms) and the flag's `value` (flags.parquet) are, in which unit
MEASURES = {
    "outside_image": ("the farthest joint's distance outside the image", "px"),
    "outside_mask": ("the farthest joint's distance from its own mask", "px"),
    "in_other_mask": ("joints inside the other hand's mask and outside its own", "joints"),
    "duplicate_joint": ("the closest two joints' distance", "px"),
    "collapsed_hand": ("the valid joints' box diagonal (the hand's size)", "px"),
    "bone_length": ("the longest bone over its typical length at the hand's scale", "ratio"),
    "finger_order": ("the sharpest turn along a finger: cosine of consecutive bones", "cosine"),
    "too_few_visible": ("valid joints", "joints"),
}


@dataclass
class AuditResult:
    report: Path
    hands: int
    flagged: int
    counts: dict[str, dict[str, int]]


def audit_hand(joints: np.ndarray, valid: np.ndarray, size: tuple[int, int], own_mask: np.ndarray | None,
               other_mask: np.ndarray | None, min_visible: int) -> HandAudit:
    """Every check on one hand: joints (21, 2) px, valid (21,), size (w, h), masks (h, w) bool or None. The shape
    rules (outside_image, collapsed_hand, duplicate_joint, finger_order) are handdata.quality.shape_rules'
    `shape_checks`, the audit of every dataset; the mask, proportion and visibility rules are EpicHands' own."""
    out = HandAudit("", "")
    flags, per_hand = shape_checks(joints[None], valid[None], np.array([True]), np.array([size]))
    out.flags += [(j, code, value) for _, j, code, value, _ in flags]
    out.measures.update({code: float(v[0]) for code, v in per_hand.items() if np.isfinite(v[0])})
    visible = int(valid.sum())
    out.measures["too_few_visible"] = visible
    if visible < min_visible:
        out.flags.append((-1, "too_few_visible", float(visible)))
    if visible == 0 or any(code == "collapsed_hand" for _, code, _ in out.flags):
        return out  # the shape checks below mean nothing for a point
    points = joints[valid]
    extent = np.ptp(points, axis=0) if visible > 1 else np.zeros(2)
    hand_size = float(np.hypot(*extent))
    if own_mask is not None:
        own = _distances(own_mask, joints)
        tolerance = max(8.0, MASK_TOLERANCE * hand_size)
        out.measures["outside_mask"] = float(own[valid].max())
        for j in np.flatnonzero(valid & (own > tolerance)):
            out.flags.append((int(j), "outside_mask", float(own[j])))
        if other_mask is not None:
            inside_other = _distances(other_mask, joints) <= 1.0  # on a mask pixel (joints are not on the grid)
            swapped = valid & inside_other & (own > tolerance)
            out.measures["in_other_mask"] = float(swapped.sum())
            for j in np.flatnonzero(swapped):
                out.flags.append((int(j), "in_other_mask", float(own[j])))
    lengths = np.array([np.linalg.norm(joints[c] - joints[p]) for p, c in SKELETON_EDGES])
    bone_valid = np.array([valid[p] and valid[c] for p, c in SKELETON_EDGES])
    typical = typical_bone_lengths()
    if bone_valid.sum() >= 3:
        ratios = lengths[bone_valid] / typical[bone_valid]
        scale = float(np.median(ratios))
        relative = lengths / (typical * max(scale, 1e-9))
        out.measures["bone_length"] = float(relative[bone_valid].max())
        for (parent, child), r, ok in zip(SKELETON_EDGES, relative, bone_valid):
            if ok and r > BONE_RATIO:
                out.flags.append((int(child), "bone_length", float(r)))
    return out


def _distances(mask: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Each joint's distance (px) to the nearest pixel of `mask` (0 inside): one distance transform over the
    window that holds the mask and the joints (a joint outside the image adds its distance to the border)."""
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return np.full(len(joints), np.inf)
    lo = np.floor(np.minimum([xs.min(), ys.min()], joints.min(0))).astype(int) - 16
    hi = np.ceil(np.maximum([xs.max(), ys.max()], joints.max(0))).astype(int) + 16
    lo, hi = np.maximum(lo, 0), np.minimum(hi, [w - 1, h - 1])
    window = mask[lo[1] : hi[1] + 1, lo[0] : hi[0] + 1]
    field_ = cv2.distanceTransform((~window).astype(np.uint8), cv2.DIST_L2, 5)
    clipped = np.clip(np.round(joints), lo, hi).astype(int)
    return field_[clipped[:, 1] - lo[1], clipped[:, 0] - lo[0]] + np.linalg.norm(joints - clipped, axis=1)


def audit_dataset(dataset: str | Path, report_dir: str | Path, min_visible: int | None = None,
                  gallery: int = GALLERY_LIMIT) -> AuditResult:
    """Audit every valid hand of a dataset (EpicHands, or any with 2D joints) and write the report."""
    from handdata.converters.epichands import MIN_VISIBLE
    from handdata.dataset.open import Dataset

    min_visible = MIN_VISIBLE if min_visible is None else min_visible
    report_dir = report_folder(report_dir)
    ds = Dataset(dataset, decode=False).select_columns(
        ["sample_id", "image_width", "image_height"] + [f"{s}_{c}" for s in SIDES for c in
                                                         ("valid", "joints_2d", "joints_valid", "mask")])
    audits: list[HandAudit] = []
    for index, row in enumerate(ds):
        size = (row["image_width"], row["image_height"])
        decoded = {s: (masks.decode(row[f"{s}_mask"]).astype(bool) if row[f"{s}_mask"] is not None else None)
                   for s in SIDES}
        for side in SIDES:
            if not row[f"{side}_valid"]:
                continue
            other = "left" if side == "right" else "right"
            hand = audit_hand(row[f"{side}_joints_2d"].astype(np.float64), row[f"{side}_joints_valid"], size,
                              decoded[side], decoded[other] if row[f"{other}_valid"] else None, min_visible)
            hand.sample_id, hand.side, hand.row = row["sample_id"], side, index
            audits.append(hand)
    if audits and not any(h.measures.get("too_few_visible", 0) for h in audits):
        raise HanddataError(dataset, None, f"has no 2D keypoints to audit (none of its {len(audits)} hands has a valid "
                            "joint): the audit checks keypoints, as EpicHands or H2O have them")
    counts = {code: {"hands": 0, "joints": 0} for code in CHECKS}
    for hand in audits:
        for code in {c for _, c, _ in hand.flags}:
            counts[code]["hands"] += 1
        for joint, code, _ in hand.flags:
            counts[code]["joints"] += joint >= 0
    flagged = [h for h in audits if h.flags]
    summary = {"dataset": str(dataset), "hands": len(audits), "hands_flagged": len(flagged), "min_visible": min_visible,
               "checks": {code: {"meaning": CHECKS[code], **counts[code]} for code in CHECKS},
               "thresholds": {"mask_tolerance": MASK_TOLERANCE, "duplicate_fraction": DUPLICATE_FRACTION,
                              "collapsed_px": COLLAPSED_PX, "bone_ratio": BONE_RATIO, "reversal_cosine": REVERSAL_COSINE}}
    with replacing(report_files(report_dir, _flags_table(audits), summary,
                                _report_html(dataset, summary, audits, flagged[:gallery])), parents=True):
        pass
    return AuditResult(report_dir / "report.html", len(audits), len(flagged), counts)


def _flags_table(audits: list[HandAudit]) -> pa.Table:
    rows = [(h.sample_id, h.side, j, code, v) for h in audits for j, code, v in h.flags]
    table = pa.table({"sample_id": pa.array([r[0] for r in rows], pa.string()),
                      "side": pa.array([r[1] for r in rows], pa.string()),
                      "joint": pa.array([r[2] for r in rows], pa.int8()),  # mano21 index; -1: the whole hand
                      "joint_name": pa.array([MANO21_NAMES[r[2]] if r[2] >= 0 else "hand" for r in rows], pa.string()),
                      "code": pa.array([r[3] for r in rows], pa.string()),
                      "value": pa.array([r[4] for r in rows], pa.float32()),
                      "unit": pa.array([_flag_unit(r[3]) for r in rows], pa.string())})
    return table


def _flag_unit(code: str) -> str:
    """The unit of a flag's `value`: the joint's own measure (px, ratio, cosine), or the hand's count."""
    return {"in_other_mask": "px", "too_few_visible": "joints"}.get(code, MEASURES[code][1])


# ------------------------------------------------------------------------------------------------- report


def _report_html(dataset, summary: dict, audits: list[HandAudit], gallery: list[HandAudit]) -> str:
    from handdata.dataset.open import Dataset

    ds = Dataset(dataset, decode=True)
    measures = defaultdict(list)
    for hand in audits:
        for code, value in hand.measures.items():
            measures[code].append(value)
    rows = "".join(f"<tr><td><code>{code}</code></td><td>{html.escape(info['meaning'])}</td><td>{info['hands']}</td>"
                   f"<td>{info['joints']}</td></tr>" for code, info in summary["checks"].items())
    thresholds = {"outside_image": 0.0, "collapsed_hand": COLLAPSED_PX, "bone_length": BONE_RATIO,
                  "finger_order": REVERSAL_COSINE, "too_few_visible": summary["min_visible"]}
    charts = "".join(f'<figure>{histogram_svg(measures[code], code, f"{MEASURES[code][0]} ({MEASURES[code][1]})", thresholds.get(code))}'
                     f'</figure>' for code in CHECKS)
    swatch = "".join(f'<span class="sw" style="background:rgb({c[2]},{c[1]},{c[0]})"></span>{f} '
                     for f, c in FINGER_COLOURS.items())
    legend = (f'<p class="legend">Bones by finger: {swatch}; white dots: valid joints; red rings: flagged joints; '
              'green outline: the hand\'s mask; magenta: the other hand\'s mask.</p>')
    tiles = []
    for hand in gallery:
        codes = sorted({c for _, c, _ in hand.flags})
        caption = f"{html.escape(hand.sample_id)} {hand.side}: {', '.join(codes)}"
        tiles.append(f'<figure class="tile"><img alt="{caption}" src="data:image/jpeg;base64,'
                     f'{crop_jpeg(ds, hand)}"/><figcaption>{caption}'
                     f'</figcaption></figure>')
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>handdata keypoint audit</title>
<style>body{{font-family:sans-serif;margin:24px;background:#fafafa;color:#222}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px}} .charts{{display:flex;flex-wrap:wrap;gap:12px}}
.gallery{{display:flex;flex-wrap:wrap;gap:10px}} .tile{{margin:0;width:250px;font-size:11px}}
.tile img{{width:240px;height:auto;border:1px solid #999;background:#333}}</style></head>
<body><h1>Keypoint audit of {html.escape(str(dataset))}</h1>
<p>{summary['hands']} hands checked, {summary['hands_flagged']} flagged (minimum visible joints: {summary['min_visible']}).</p>
<h2>Checks</h2><table><tr><th>code</th><th>meaning</th><th>hands</th><th>joints</th></tr>{rows}</table>
<h2>Per check, over all hands</h2><div class="charts">{charts}</div>
<h2>Flagged hands ({len(gallery)} shown)</h2>{legend}<div class="gallery">{''.join(tiles)}</div>
</body></html>
"""
