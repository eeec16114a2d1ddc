"""`handdata label wildhands`: WildHands' released pseudo-labels (grasp classes, hand boxes, hand masks) as a layer.

Reads (formats/arctic_and_wildhands.md §8.6-8.8; ap229997/hands src/datasets/epic_grasp_dataset.py,
epic_seg_dataset.py, ego_grasp_dataset.py):
  grasp_visor_train.pkl | grasp_ego.pkl   {image name: {"right_bbox": (x0, y0, x1, y1) | None, "left_bbox": ...,
                                          "right_grasp": "Pow-Pris" | None, "left_grasp": ...}}, pixels of the image
  visor_pred_masks_train.npz | ego_blur_pred_masks.npz   {image name: H x W x 3 uint8}; channel 0: 255 = right
                                          hand, 127 = left hand (the masks predicted by an off-the-shelf model)
  modal_amodal_annot.pkl                  {image name: {"left": 0 | 1, "right": 0 | 1}}: 1 = the hand is unoccluded
                                          (epic_seg_dataset.py:33-35, 81-85: a side not listed counts as 0); VISOR only
Both are pickles from a drive: read with handdata.io.safepickle (a pickle is code). Image names are joined to rows
by `labels.join`. A side has a label where its box is not None; the grasp string is the Hands23 class (None: no
grasp, which WildHands' loader turns into class 8). The box IoU with the row's ground-truth box is kept. With
the modal file, `{side}_unoccluded` holds its label for every labelled image it lists (false for a side it does
not list, as WildHands reads it); images it does not list keep null: WildHands leaves them out of its mask
training set, and handdata's WildHands adapter gives them no mask supervision.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from handdata.core import masks
from handdata.core.options import RunOptions
from handdata.dataset.store import is_uri
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.io.fields import AnyOf, Array, Choice, Optional, Record, check
from handdata.labels.hands23 import GRASP_NAMES, GRASPS, box_iou
from handdata.labels.join import RowIndex
from handdata.labels.layer import LayerSummary, input_record, write_layer
from handdata.io.safepickle import SafeNpz, load_path
from handdata.core.schema import SIDES, fixed_list_to_numpy
from handdata.dataset.manifest import read_manifest

MASK_VALUES = {"right": 255, "left": 127}  # epic_seg_dataset.py: channel 0
BOX = Optional(Array(((4,),), min=-1e5, max=1e5))
MODAL = Record(right=Optional(Choice((0, 1))), left=Optional(Choice((0, 1))))
ENTRY = Record(right_bbox=BOX, left_bbox=BOX, right_grasp=Optional(AnyOf((Choice(tuple(GRASP_NAMES) + ("None",)),),
                                                                          f"a grasp name ({', '.join(GRASPS)})")),
               left_grasp=Optional(AnyOf((Choice(tuple(GRASP_NAMES) + ("None",)),), f"a grasp name ({', '.join(GRASPS)})")))


def label_wildhands(dataset: str | Path, grasp: str | Path, masks_file: str | Path | None = None,
                    name: str = "wildhands", modal: str | Path | None = None, run: RunOptions | None = None,
                    **run_options) -> LayerSummary:
    dataset, grasp = (dataset if is_uri(dataset) else Path(dataset)), Path(grasp)
    run = RunOptions.of(run, run_options)
    ctx = Context(run.on_error)
    entries = load_path(grasp)
    if not isinstance(entries, dict) or not all(isinstance(k, str) for k in entries):
        raise HanddataError(grasp, None, "expected {image name: {right_bbox, left_bbox, right_grasp, left_grasp}}")
    if masks_file is not None:
        SafeNpz(masks_file).close()  # refused here, once, if it is not a safe npz
    modal_labels = _read_modal(Path(modal), ctx) if modal is not None else {}
    manifest = read_manifest(dataset)
    index = RowIndex.of_dataset(dataset, manifest)
    ids = index.sample_ids
    rows: dict[int, tuple[str, dict]] = {}
    unmatched = []
    for key in sorted(entries):
        try:
            entry = check(ENTRY, entries[key], grasp, key)
            for side in SIDES:
                box = entry[f"{side}_bbox"]
                if box is not None and not (box[0] <= box[2] and box[1] <= box[3]):
                    raise HanddataError(grasp, f"{key} {side}_bbox", f"is not (x0, y0, x1, y1) with x0 <= x1 and "
                                        f"y0 <= y1: {np.asarray(box).tolist()}")
            row = index.find(key, str(grasp))
        except HanddataError as exc:
            ctx.error(exc)
            continue
        if row is None:
            unmatched.append(key)
        elif row in rows:
            ctx.error(HanddataError(grasp, key, f"a second entry for row {ids[row]} (also {rows[row][0]})"))
        else:
            rows[row] = (key, {**entry, "modal": modal_labels.get(key)})
    if entries and not rows and not ctx.errors:
        raise index.nothing_matched(grasp, list(entries), "entry")
    counts: Counter = Counter({"right_labels": 0, "left_labels": 0})
    counts.update(entries=len(entries), entries_matched=len(rows), entries_not_in_dataset=len(unmatched))
    if modal is not None:
        counts.update(modal_entries=len(modal_labels),
                      modal_entries_matched=sum(entry["modal"] is not None for _, entry in rows.values()))
    counts = dict(sorted(counts.items()))
    record = {"stage": "wildhands", "options": {},
              "inputs": [input_record(grasp)] + ([input_record(masks_file)] if masks_file else []) +
                        ([input_record(modal)] if modal else []),
              "counts": counts, "errors": ctx.errors, "entries_not_in_dataset_names": unmatched[:20]}
    labeler = WildHandsLabels(rows, Path(masks_file) if masks_file is not None else None)
    return write_layer(dataset, name, labeler, record, run)


@dataclass
class WildHandsLabels:
    """The layer's columns from each matched row's entry; the masks npz is opened by the job that needs it."""

    rows: dict  # dataset row -> (image name, checked entry)
    masks_file: Path | None

    def part(self, row0: int, rows: int) -> "WildHandsLabels":
        return WildHandsLabels({r: v for r, v in self.rows.items() if row0 <= r < row0 + rows}, self.masks_file)

    def __call__(self, table, row0: int, ctx: Context) -> dict:
        n = table.num_rows
        columns: dict[str, list] = {f"{s}_{c}": [None] * n for s in SIDES for c in ("grasp", "det_bbox", "det_mask",
                                                                                     "match_iou", "unoccluded")}
        sizes = list(zip(table.column("image_width").to_pylist(), table.column("image_height").to_pylist()))
        gt = {s: (np.array(table.column(f"{s}_valid").to_pylist(), bool), fixed_list_to_numpy(table.column(f"{s}_bbox")))
              for s in SIDES}
        npz = SafeNpz(self.masks_file) if self.masks_file is not None and any(
            row0 + k in self.rows for k in range(n)) else None
        try:
            for k in range(n):
                found = self.rows.get(row0 + k)
                if found is None:
                    continue
                key, entry = found
                channel = _mask_channel(npz, key, sizes[k], ctx) if npz is not None else None
                for side in SIDES:
                    box = entry[f"{side}_bbox"]
                    if box is None:
                        continue
                    ctx.observe(f"{side}_labels")
                    grasp_name = entry[f"{side}_grasp"]
                    columns[f"{side}_grasp"][k] = None if grasp_name in (None, "None") else GRASP_NAMES[grasp_name]
                    columns[f"{side}_det_bbox"][k] = box.astype(np.float32)
                    valid, boxes = gt[side]
                    if valid[k] and np.isfinite(boxes[k]).all():
                        columns[f"{side}_match_iou"][k] = box_iou(box, boxes[k])
                    if channel is not None:
                        columns[f"{side}_det_mask"][k] = masks.encode(channel == MASK_VALUES[side])
                    if entry["modal"] is not None:  # a side the file does not list is occluded (epic_seg_dataset.py:82-85)
                        columns[f"{side}_unoccluded"][k] = entry["modal"].get(side) == 1
        finally:
            if npz is not None:
                npz.close()
        return columns


def _read_modal(path: Path, ctx: Context) -> dict[str, dict]:
    """modal_amodal_annot.pkl checked entry by entry: {image name: {"left": 0 | 1, "right": 0 | 1}}."""
    data = load_path(path)
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise HanddataError(path, None, 'expected {image name: {"left": 0 or 1, "right": 0 or 1}}')
    out = {}
    for key in sorted(data):
        try:
            out[key] = check(MODAL, data[key], path, key)
        except HanddataError as exc:
            ctx.error(exc)
    return out


def _mask_channel(npz: SafeNpz, key: str, size: tuple[int, int], ctx: Context) -> np.ndarray | None:
    """Channel 0 of the image's mask array, checked against the stored image's (w, h); None when absent."""
    if key not in npz:
        return None
    try:
        array = npz[key]
        if not isinstance(array, np.ndarray) or array.dtype != np.uint8 or array.ndim != 3 \
                or array.shape[:2] != (size[1], size[0]):
            shown = f"{array.dtype} {array.shape}" if isinstance(array, np.ndarray) else type(array).__name__
            raise HanddataError(npz.path, key, f"expected a {size[1]}x{size[0]}x3 uint8 mask, got {shown}")
    except HanddataError as exc:
        ctx.error(exc)
        return None
    return array[:, :, 0]
