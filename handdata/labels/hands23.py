"""`handdata label hands23`: the Hands23 detector's output as a label layer (grasp, hand box and mask, contact).

Reads (formats/visor_hands23_ego4d.md §2.3-2.5; EvaCheng-cty/hands23_detector demo.py):
  result.json   {"images": [{"file_name", "predictions": [{hand_id, hand_bbox ["x0", "y0", "x1", "y1"], hand_side
                left_hand|right_hand, contact_state, grasp, grasp_scores {8 names: "0.97"}, hand_pred_score, ...}]}]}
                every number a string; absent values JSON null or the string "None"
  masks/        {2 hand, 3 object, 5 second object}_{hand_id}_{image stem}.png, 3-channel 0/255 at the image's size
                (stem: the file name up to its first dot)

Images are matched to rows by `labels.join` (path, base name, export-images name). Per row and side: with a
ground-truth hand box (the source's, else its mask's) the detection of that side with the highest box IoU at or
above `min_iou` is taken; without one, the detection of that side with the highest score. The grasp is stored as
the detector's class index (0 NP-Palm ... 6 Lat ("Later" in result.json), 7 Other), with all 8 scores.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import masks
from handdata.core.options import RunOptions
from handdata.dataset.store import is_uri
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.io.fields import AnyOf, Choice, Int, Invalid, ListOf, MapOf, Num, Optional, Record, Spec, Str, check
from handdata.io.jsonfiles import read_json
from handdata.labels.join import RowIndex
from handdata.labels.layer import LayerSummary, input_record, read_frame_columns, write_layer
from handdata.io.media import probe
from handdata.io.paths import read_regular
from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.dataset.manifest import read_manifest

GRASPS = ("NP-Palm", "NP-Fin", "Pow-Pris", "Pre-Pris", "Pow-Circ", "Pre-Circ", "Lat", "Other")  # the model's order
GRASP_NAMES = {name: i for i, name in enumerate(GRASPS)} | {"Later": 6, "other": 7}  # demo.py writes "Later"
SIDE_NAMES = {"right_hand": "right", "left_hand": "left"}
MIN_IOU = 0.5


class NumberText(Spec):
    """A number written as a string ("512.48346"), or a number, within [lo, hi]; "None" and null are None."""

    def __init__(self, lo: float = -1e6, hi: float = 1e6):
        self.lo, self.hi = lo, hi

    def __call__(self, value, path=""):
        if value is None or value == "None":
            return None
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise Invalid(path, f"expected a number (as text), got {value!r}") from None
        return Num(self.lo, self.hi)(value, path)


NUMBER = NumberText()  # pixels: |x| <= 1e6
SCORE = NumberText(0.0, 1.0)  # a probability (a "1e300" would be stored as float32 inf)
PREDICTION = Record(
    hand_id=Int(0, 100_000), hand_side=Choice(tuple(SIDE_NAMES)),
    hand_bbox=AnyOf((ListOf(NUMBER, max_len=4),), "[x0, y0, x1, y1] as numbers"),
    contact_state=Optional(Str()), grasp=Optional(Str()), grasp_scores=Optional(MapOf(Str(), SCORE)),
    hand_pred_score=Optional(SCORE),
)
IMAGE = Record(file_name=Str(), predictions=Optional(ListOf(PREDICTION)), defaults={"predictions": []})


@dataclass
class Detection:
    side: str
    hand_id: int
    box: np.ndarray  # x0, y0, x1, y1 px of the detector's input image
    score: float | None
    grasp: int | None
    grasp_scores: np.ndarray | None  # (8,) in GRASPS order
    contact_state: str | None
    mask: Path | None = None


@dataclass
class ImageDetections:
    file_name: str
    detections: list[Detection] = field(default_factory=list)


def parse_result(path: str | Path, masks_dir: str | Path | None, ctx: Context) -> list[ImageDetections]:
    """Every image of a result.json with its detections (an image with a malformed prediction is an error)."""
    data = read_json(path, "detector output")
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise HanddataError(path, None, "expected {\"images\": [...]} (the Hands23 detector's result.json)")
    out = []
    for index, raw in enumerate(data["images"]):
        try:
            image = check(IMAGE, raw, path, f"images[{index}]")
            detections = [_detection(p, image["file_name"], masks_dir, path) for p in image["predictions"] or []]
        except HanddataError as exc:
            ctx.error(exc)
            continue
        out.append(ImageDetections(image["file_name"], detections))
    return out


def _detection(pred: dict, file_name: str, masks_dir: Path | None, path: Path) -> Detection:
    where = f"{file_name} hand {pred['hand_id']}"
    box = pred["hand_bbox"]
    if len(box) != 4 or any(v is None for v in box) or not (box[0] <= box[2] and box[1] <= box[3]):
        raise HanddataError(path, where, f"hand_bbox is not [x0, y0, x1, y1]: {box}")
    grasp = None
    if pred["grasp"] not in (None, "None"):
        if pred["grasp"] not in GRASP_NAMES:
            raise HanddataError(path, where, f"grasp {pred['grasp']!r} is not one of {', '.join(GRASPS)} (or Later)")
        grasp = GRASP_NAMES[pred["grasp"]]
    scores = None
    if pred["grasp_scores"]:
        by_index = {GRASP_NAMES.get(k): v for k, v in pred["grasp_scores"].items()}
        if set(by_index) != set(range(8)) or any(v is None for v in by_index.values()):
            raise HanddataError(path, where, f"grasp_scores do not give the 8 classes {', '.join(GRASPS)}")
        scores = np.array([by_index[i] for i in range(8)], dtype=np.float32)
    contact = None if pred["contact_state"] in (None, "None") else pred["contact_state"]
    mask = None
    if masks_dir is not None:
        candidate = Path(masks_dir) / f"2_{pred['hand_id']}_{Path(file_name).name.split('.')[0]}.png"
        mask = candidate if candidate.is_file() else None
    return Detection(SIDE_NAMES[pred["hand_side"]], pred["hand_id"], np.array(box, dtype=np.float64),
                     pred["hand_pred_score"], grasp, scores, contact, mask)


def read_mask(path: Path, size: tuple[int, int]) -> dict:
    """A Hands23 mask PNG (3-channel 0/255) as RLE; its header is checked before any decoding."""
    try:
        data = read_regular(path, root=path.parent)  # the masks folder: a link out of it is not read
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read ({exc.strerror})") from None
    info = probe(data, path)
    if (info.width, info.height) != size:
        raise HanddataError(path, None, f"mask is {info.width}x{info.height}, its image is {size[0]}x{size[1]}")
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise HanddataError(path, None, "mask PNG does not decode")
    channel = pixels if pixels.ndim == 2 else pixels[:, :, 2 if pixels.shape[2] >= 3 else 0]  # BGR: R = channel 0
    return masks.encode(channel > 128)  # the detector's loader binarises channel 0 at 128


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two x0, y0, x1, y1 boxes."""
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def assign(detections: list[Detection], side: str, gt_box: np.ndarray | None, min_iou: float
           ) -> tuple[Detection | None, float | None]:
    """The detection a row's side takes, and its IoU with the ground truth (None without ground truth)."""
    candidates = [d for d in detections if d.side == side]
    if not candidates:
        return None, None
    if gt_box is None:
        return max(candidates, key=lambda d: (-1.0 if d.score is None else d.score, -d.hand_id)), None
    best = max(candidates, key=lambda d: (box_iou(d.box, gt_box), -d.hand_id))
    iou = box_iou(best.box, gt_box)
    return (best, iou) if iou >= min_iou else (None, iou)


def label_hands23(dataset: str | Path, detections: str | Path, masks_dir: str | Path | None = None,
                  name: str = "hands23", min_iou: float = MIN_IOU, assign_without_gt: bool = True,
                  run: RunOptions | None = None, **run_options) -> LayerSummary:
    """Write the `name` layer of `dataset` from a Hands23 result.json (and its masks). `assign_without_gt=False`
    labels only the sides with a ground-truth hand (EpicHands: a hand its filter removed gets no detection).
    The masks are read by the jobs (`executor` local or ray): on a cluster, at the same path on every node."""
    dataset, detections = (dataset if is_uri(dataset) else Path(dataset)), Path(detections)
    if masks_dir is None and (detections.parent / "masks").is_dir():
        masks_dir = detections.parent / "masks"
    if not 0 <= min_iou <= 1:
        raise HanddataError(None, None, f"--min-iou: must be in [0, 1], got {min_iou}")
    run = RunOptions.of(run, run_options)
    ctx = Context(run.on_error)
    images = parse_result(detections, masks_dir, ctx)
    manifest = read_manifest(dataset)
    index = RowIndex.of_dataset(dataset, manifest)
    ids = index.sample_ids
    by_row: dict[int, ImageDetections] = {}
    counts: Counter = Counter({f"{side}_{key}": 0 for side in SIDES for key in
                               ("rows_with_gt", "matched", "gt_without_match", "assigned_without_gt")})
    counts.update(images_in_file=len(images), detections=sum(len(i.detections) for i in images))
    unmatched_images = []
    for image in images:
        row = index.find(image.file_name, str(detections))
        if row is None:
            unmatched_images.append(image.file_name)
        elif row in by_row:
            raise HanddataError(detections, image.file_name, f"a second entry for row {ids[row]}")
        else:
            by_row[row] = image
    if images and not by_row:
        raise index.nothing_matched(detections, [i.file_name for i in images], "image")
    counts["images_matched"] = len(by_row)
    counts["images_not_in_dataset"] = len(unmatched_images)
    counts["rows_without_detections"] = len(ids) - len(by_row)
    chosen: dict[tuple[int, str], tuple[Detection, float | None]] = {}
    row0 = 0
    for _, _, table in read_frame_columns(dataset, manifest):  # pass 1: which detection each row's side takes
        for side in SIDES:
            valid = np.array(table.column(f"{side}_valid").to_pylist(), dtype=bool)
            boxes = fixed_list_to_numpy(table.column(f"{side}_bbox"))
            for k in range(table.num_rows):
                gt = boxes[k] if valid[k] and np.isfinite(boxes[k]).all() else None
                counts[f"{side}_rows_with_gt"] += gt is not None
                image = by_row.get(row0 + k)
                if image is None or (gt is None and not assign_without_gt):
                    continue
                det, iou = assign(image.detections, side, gt, min_iou)
                if det is None:
                    counts[f"{side}_gt_without_match"] += gt is not None
                    continue
                chosen[(row0 + k, side)] = (det, iou)
                counts[f"{side}_matched" if gt is not None else f"{side}_assigned_without_gt"] += 1
        row0 += table.num_rows
    counts["detections_unassigned"] = counts["detections"] - len(chosen)  # a detection has one image and one side
    counts = dict(sorted(counts.items()))
    counts["images_not_in_dataset_names"] = sorted(unmatched_images)[:20]
    entry = {"stage": "hands23", "options": {"min_iou": min_iou, "masks": str(masks_dir) if masks_dir else None,
                                             "assign_without_gt": assign_without_gt},
             "inputs": [input_record(detections)], "counts": counts, "errors": ctx.errors}
    return write_layer(dataset, name, Hands23Labels(chosen), entry, run)


@dataclass
class Hands23Labels:
    """The layer's columns from the detection chosen for each (dataset row, side); masks are read here, in the job."""

    chosen: dict  # (row, side) -> (Detection, iou or None)

    def part(self, row0: int, rows: int) -> "Hands23Labels":
        return Hands23Labels({key: v for key, v in self.chosen.items() if row0 <= key[0] < row0 + rows})

    def __call__(self, table, row0: int, ctx: Context) -> dict:
        n = table.num_rows
        columns: dict[str, list] = {f"{s}_{c}": [None] * n for s in SIDES for c in
                                    ("grasp", "grasp_scores", "det_bbox", "det_score", "det_mask", "contact_state",
                                     "match_iou")}
        sizes = list(zip(table.column("image_width").to_pylist(), table.column("image_height").to_pylist()))
        for k, side in ((k, side) for k in range(n) for side in SIDES):
            if (row0 + k, side) not in self.chosen:
                continue
            det, iou = self.chosen[(row0 + k, side)]
            columns[f"{side}_grasp"][k] = det.grasp
            columns[f"{side}_grasp_scores"][k] = det.grasp_scores
            columns[f"{side}_det_bbox"][k] = det.box.astype(np.float32)
            columns[f"{side}_det_score"][k] = det.score
            columns[f"{side}_contact_state"][k] = det.contact_state
            columns[f"{side}_match_iou"][k] = iou
            if det.mask is not None:
                try:
                    columns[f"{side}_det_mask"][k] = read_mask(det.mask, sizes[k])
                except HanddataError as exc:
                    ctx.error(exc)
        return columns
