"""An audit's report: its folder and files (report_folder, report_files: flags.parquet, summary.json,
report.html), and the pieces of its HTML: a flagged hand (HandAudit), a histogram of a measure with its threshold
(SVG), and a hand's crop with its skeleton drawn and its flagged joints ringed (a base64 JPEG). Used by both
audits (handdata.quality.audit, handdata.quality.epichands_audit)."""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from handdata.core import geometry, masks
from handdata.core.joints import FINGERS, MANO21_NAMES, SKELETON_EDGES
from handdata.io.atomic import output_folder
from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import read_json

FINGER_COLOURS = {"thumb": (60, 60, 230), "index": (40, 200, 240), "middle": (70, 200, 70), "ring": (230, 160, 40),
                  "pinky": (200, 80, 200)}  # BGR


@dataclass
class HandAudit:
    sample_id: str
    side: str
    row: int = -1  # the dataset row
    flags: list[tuple[int, str, float]] = field(default_factory=list)  # (joint or -1, code, value)
    measures: dict[str, float] = field(default_factory=dict)  # per check, this hand's worst value (histograms)


def histogram_svg(values: list[float], title: str, axis: str, threshold: float | None, width: int = 320,
                   height: int = 170, bins: int = 20) -> str:
    """A histogram with its title, x axis (measure and unit), y axis (hands) and the check's threshold (red)."""
    values = [v for v in values if np.isfinite(v)]
    if not values:
        return f'<svg width="{width}" height="{height}"><text x="10" y="60">{html.escape(title)}: no values</text></svg>'
    low, high = min(values), max(values)
    if threshold is not None:
        low, high = min(low, threshold), max(high, threshold)
    counts, edges = np.histogram(values, bins=bins, range=(low, high if high > low else low + 1))
    top = max(int(counts.max()), 1)
    left, right, plot_top, plot_bottom = 40, 10, 22, height - 42
    bar = (width - left - right) / bins
    rects = "".join(f'<rect x="{left + i * bar:.1f}" y="{plot_bottom - (c / top) * (plot_bottom - plot_top):.1f}" '
                    f'width="{bar - 1:.1f}" height="{(c / top) * (plot_bottom - plot_top):.1f}" fill="#4a7fb5"/>'
                    for i, c in enumerate(counts))
    line = ""
    if threshold is not None:
        x = left + (threshold - edges[0]) / (edges[-1] - edges[0]) * (width - left - right)
        line = (f'<line x1="{x:.1f}" y1="{plot_top}" x2="{x:.1f}" y2="{plot_bottom}" stroke="#d62728" '
                f'stroke-width="2"/><text x="{x + 3:.1f}" y="{plot_top + 10}" font-size="9" fill="#d62728">'
                f'threshold {threshold:.3g}</text>')
    return (f'<svg width="{width}" height="{height}" role="img"><text x="{left}" y="14" font-size="12">'
            f'{html.escape(title)}</text>{rects}{line}'
            f'<line x1="{left}" y1="{plot_bottom}" x2="{width - right}" y2="{plot_bottom}" stroke="#555"/>'
            f'<text x="{left}" y="{plot_bottom + 12}" font-size="10">{edges[0]:.3g}</text>'
            f'<text x="{width - right - 40}" y="{plot_bottom + 12}" font-size="10">{edges[-1]:.3g}</text>'
            f'<text x="{left}" y="{height - 6}" font-size="10">{html.escape(axis)}</text>'
            f'<text x="4" y="{plot_top + 8}" font-size="10">{top}</text>'
            f'<text x="2" y="{(plot_top + plot_bottom) / 2:.0f}" font-size="10" transform="rotate(-90 10 '
            f'{(plot_top + plot_bottom) / 2:.0f})">hands</text></svg>')


def crop_jpeg(ds, hand: HandAudit) -> str:
    """A base64 JPEG of the hand's crop with its skeleton drawn and flagged joints ringed."""
    row, side, flags = ds[hand.row], hand.side, hand.flags
    image = cv2.cvtColor(row["image"], cv2.COLOR_RGB2BGR)
    joints, valid = row[f"{side}_joints_2d"].astype(np.float64), row[f"{side}_joints_valid"]
    h, w = image.shape[:2]
    box, has = geometry.bbox_from_points(joints[None], valid[None])
    x0, y0, x1, y1 = geometry.crop_box(box[0], 1.6) if has[0] else (0, 0, w, h)
    if x1 - x0 < 160:  # a collapsed hand: show its surroundings
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        x0, y0, x1, y1 = cx - 80, cy - 80, cx + 80, cy + 80
    pad = int(max(0, -x0, -y0, x1 - w, y1 - h)) + 2
    canvas = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(30, 30, 30))
    for name, colour in ((f"{side}_mask", (80, 220, 80)), (f"{'left' if side == 'right' else 'right'}_mask",
                                                          (220, 80, 220))):
        if row.get(name) is not None:  # the masks two checks are about
            mask = cv2.copyMakeBorder(masks.decode(row[name]), pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(canvas, contours, -1, colour, 2)
    shifted = joints + pad
    finger_of = {i: next(f for f in FINGERS if name.startswith(f)) for i, name in enumerate(MANO21_NAMES) if i}
    thickness = max(2, int((x1 - x0) / 120))
    for parent, child in SKELETON_EDGES:
        if valid[parent] and valid[child]:
            cv2.line(canvas, tuple(np.round(shifted[parent]).astype(int)), tuple(np.round(shifted[child]).astype(int)),
                     FINGER_COLOURS[finger_of[child]], thickness, cv2.LINE_AA)
    bad = {j for j, _, _ in flags if j >= 0}
    for j in np.flatnonzero(valid):
        centre = tuple(np.round(shifted[j]).astype(int))
        cv2.circle(canvas, centre, thickness + 2, (255, 255, 255), -1, cv2.LINE_AA)
        if j in bad:
            cv2.circle(canvas, centre, thickness * 4, (0, 0, 255), thickness, cv2.LINE_AA)
    crop = canvas[int(y0) + pad : int(y1) + pad, int(x0) + pad : int(x1) + pad]
    if crop.size == 0:
        crop = canvas
    scale = 240 / max(crop.shape[:2])
    crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return base64.b64encode(cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()).decode()


REPORT_FILES = ("flags.parquet", "summary.json", "report.html")
REPORT_FORMAT = "handdata-audit-report"  # summary.json's "format": what makes a folder an earlier report


def report_folder(folder: str | Path) -> Path:
    """An audit's --report folder, looked at before the work: new, empty, or an earlier audit report and nothing
    else (handdata.io.atomic.output_folder): the report never replaces a file of the user's."""
    return output_folder(folder, _earlier_report, "an earlier audit report")


def _earlier_report(folder: Path) -> set[str] | None:
    try:
        summary = read_json(folder / "summary.json", root=folder)  # a link out of the folder is not read
    except HanddataError:
        return None
    legacy = {"dataset", "hands", "hands_flagged", "checks"}  # a report written before summaries had a format
    if isinstance(summary, dict) and (summary.get("format") == REPORT_FORMAT or legacy <= set(summary)):
        return set(REPORT_FILES)
    return None


def report_files(folder: Path, flags: pa.Table, summary: dict, page: str) -> dict:
    """An audit report's files (flags.parquet, summary.json, report.html), for handdata.io.atomic.replacing."""
    return {folder / "flags.parquet": lambda f: pq.write_table(flags, f),
            folder / "summary.json": json.dumps({"format": REPORT_FORMAT, **summary}, indent=1) + "\n",
            folder / "report.html": page}
