"""EpicHands (WildHands, ECCV 2024): 21-joint 2D annotations on EPIC-KITCHENS VISOR val frames, the 2D test set.

Reads (formats/arctic_and_wildhands.md §8.5; ap229997/hands src/datasets/epic_dataset.py), ROOT = VISOR's root:
  hands_5000.pkl (--keypoints)   {image name: {"right": {"joints": 21 x (x, y) in 1920x1080 px, AssemblyHands order,
                                 "joints_valid": 21 x {0, 1}, "bbox": (x0, y0, x1, y1), the whole arm}, "left": ...}}
  ROOT/GroundTruth-SparseAnnotations/annotations/val/PXX_YY.json and rgb_frames/val/...  (the VISOR converter's)
  result.json (--detections)     the Hands23 detector's output on those frames (labels/hands23.py)

Image-name keys are matched to VISOR val frames by base name. Per side, the paper's protocol as an explicit,
counted filter: a side the pickle does not annotate is not a hand (`<side>_no_annotation`); one with fewer than
`--min-visible` valid joints is removed (`<side>_removed_fewer_than_<k>_visible`; the default 4 is WildHands' own
rule, `joints_valid.sum() > 3` (epic_dataset.py:499-500), where the paper says "at least 3"); with --detections, one
that no same-side Hands23 detection overlaps by `--min-iou` is removed (`<side>_removed_no_detection`). A removed
hand keeps its row with `<side>_valid = false` and its joints and `<side>_joints_valid` as the pickle gives them
(WildHands' own loader and `handdata eval --protocol wildhands` read them so); a frame with no hand left has no
row. The hands that remain are
`counts.<side>.valid`. Each remaining hand has `<side>_eval_box`: the square crop of 1.5 x its valid joints' box
(geometry.crop_box) in which 2D error is scored at 224 px, stored so that every model is scored on the same crops.
Joints are remapped AssemblyHands -> mano21; masks and contact are VISOR's (as the VISOR converter reads them);
`<side>_bbox` is the box of the VISOR hand outline (the detection was matched against it), else of the joints.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from handdata.core import geometry
from handdata.core.converter import Unit, unit_id
from handdata.converters import visor
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.io.fields import Array, Optional, Record, check
from handdata.core.frames import Frames, Hand, ImageRef, Polygons
from handdata.core.joints import ASSEMBLYHANDS21_TO_MANO21
from handdata.io.jsonfiles import read_json
from handdata.labels.hands23 import Detection, assign, parse_result
from handdata.labels.join import base_names
from handdata.io.media import ZipArchive
from handdata.core.options import SourceOptions, option
from handdata.io.safepickle import load_path
from handdata.core.schema import SIDES

MIN_VISIBLE = 4  # WildHands keeps joints_valid.sum() > 3 (epic_dataset.py:499-500), the build and audit default
DATASET = "epichands"
ROOT_HELP = "VISOR's root (the folder holding GroundTruth-SparseAnnotations/), val split."
ROOT_MARKER = "GroundTruth-SparseAnnotations"  # what ROOT holds (a wrong level is located from it)
LICENSE = visor.LICENSE + " The EpicHands keypoints are WildHands' (github.com/ap229997/hands)."
SPLIT = "val"
KEYPOINT_SIZE = (1920, 1080)  # epic_dataset.py: joints in the original VISOR frame
EVAL_CROP_SCALE = 1.5  # WildHands crops EPIC hands at 1.5 x the box of the valid joints

# hands_5000.pkl, per image and side (joints of invalid joints may be anything, so no finiteness is required)
SIDE_KEYPOINTS = Record(joints=Array(((21, 2),), finite=False, min=-1e5, max=1e5),
                        joints_valid=Array(((21,), (21, 1)), min=0, max=1), bbox=Optional(Array(((4,),), finite=False)))
ENTRY = Record(right=Optional(SIDE_KEYPOINTS), left=Optional(SIDE_KEYPOINTS))


@dataclass(frozen=True)
class Options(SourceOptions):
    keypoints: Path | None = option(None, "WildHands' hands_5000.pkl (EpicHands' keypoints).")
    detections: Path | None = option(None, "Hands23 result.json on the frames: keep only the hands it detects.")
    min_visible: int = option(MIN_VISIBLE, "Hands need at least this many valid joints (default 4: WildHands' "
                              "loader keeps sum > 3; the paper says 3).",
                              min=1)
    min_iou: float = option(0.3, "Box IoU a detection needs with the hand to count as detecting it.", min=0.0)
    correct: Path | None = option(None, "VISOR-HOS's correct.json (fixes of in_contact_object).")


@dataclass(frozen=True)
class EpicHandsUnit:
    """One VISOR val video: its annotated keypoint frames and what the detector found in them."""

    root: Path
    video: str
    annotations: Path
    frames_dir: Path | None
    frames_zip: Path | None
    keypoints_file: Path
    keypoints: tuple  # ((frame name, key, entry), ...) sorted by frame number
    detections: dict  # frame name -> [Detection, ...] (absent: not detected; None for the whole unit: no --detections)
    min_visible: int
    min_iou: float
    corrections: dict


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    if options.keypoints is None:
        raise HanddataError(None, None, "--keypoints is required (WildHands' hands_5000.pkl)")
    entries = load_path(options.keypoints)
    if not isinstance(entries, dict):
        raise HanddataError(options.keypoints, None, "expected {image name: {right, left}}")
    by_video: dict[str, list] = defaultdict(list)
    for key in sorted(entries, key=str):
        try:
            name = _frame_name(key, options.keypoints)
            entry = check(ENTRY, entries[key], options.keypoints, key)
        except HanddataError as exc:
            ctx.error(exc)
            continue
        by_video[visor.FRAME_NAME.match(name)["video"]].append((name, key, entry))
    detections = _detections_by_frame(options.detections, ctx) if options.detections else None
    corrections = visor.load_corrections(options.correct) if options.correct else {}
    out = []
    folder = root / visor.SPARSE / "annotations" / SPLIT
    for video in sorted(by_video):
        path = folder / f"{video}.json"
        frames_dir = root / visor.SPARSE / "rgb_frames" / SPLIT / video.split("_")[0] / video
        if not path.is_file() or not (frames_dir.is_dir() or frames_dir.with_suffix(".zip").is_file()):
            missing = path if not path.is_file() else frames_dir
            ctx.error(HanddataError(options.keypoints, f"{len(by_video[video])} keys of {video}",
                                    f"not in this VISOR val tree ({missing} is missing)"), unit=unit_id(video))
            continue
        frames = tuple(sorted(by_video[video], key=lambda item: item[0]))
        found = None if detections is None else {n: detections.get(n, []) for n, _, _ in frames}
        out.append(Unit(unit_id(video), EpicHandsUnit(
            root, video, path, frames_dir if frames_dir.is_dir() else None,
            None if frames_dir.is_dir() else frames_dir.with_suffix(".zip"), Path(options.keypoints), frames, found,
            options.min_visible, options.min_iou, {k: v for k, v in corrections.items() if k.startswith(video)}),
            frames=len(frames)))
    return out


def _frame_name(key, where: Path) -> str:
    """The VISOR frame name an image key stands for (keys may be paths; matched by base name)."""
    if isinstance(key, str):
        for base in base_names(key):
            if visor.FRAME_NAME.match(base):
                return base
    raise HanddataError(where, str(key)[:80], "is not (a path to) a VISOR frame PXX_YY_frame_NNNNNNNNNN.jpg")


def _detections_by_frame(path: Path, ctx: Context) -> dict[str, list[Detection]]:
    out: dict[str, list[Detection]] = {}
    for image in parse_result(path, None, ctx):
        names = [b for b in base_names(image.file_name) if visor.FRAME_NAME.match(b)]
        if names:
            out[names[-1]] = image.detections
    return out


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    job: EpicHandsUnit = unit.payload
    data = read_json(job.annotations, "annotation file")
    if not isinstance(data, dict) or not isinstance(data.get("video_annotations"), list):
        raise HanddataError(job.annotations, None, "missing key 'video_annotations'")
    annotated = {}
    for index, raw in enumerate(data["video_annotations"]):
        try:
            frame = check(visor.FRAME, raw, job.annotations, f"video_annotations[{index}]")
        except HanddataError as exc:
            ctx.error(exc)
            continue
        annotated[frame["image"]["name"]] = frame
    rows = []
    for name, key, entry in job.keypoints:
        if name not in annotated:
            ctx.error(HanddataError(job.keypoints_file, key, f"not an annotated frame of {job.annotations.name}"))
            continue
        row = _row(name, key, entry, annotated[name], job, ctx)
        if row is not None:
            rows.append(row)
    if not rows:
        return
    archive = ZipArchive(job.frames_zip) if job.frames_zip is not None else None
    try:
        yield _frames(rows, job, archive)
    finally:
        if archive is not None:
            archive.close()


def _row(name: str, key: str, entry: dict, frame: dict, job: EpicHandsUnit, ctx: Context) -> dict | None:
    """One frame's hands after the filter, or None when no hand is left."""
    counts: dict[str, int] = {}
    visor_hands = visor.frame_hands(frame["annotations"] or [], job.corrections.get(name, {}), counts)
    row = {"name": name, "frame": int(visor.FRAME_NAME.match(name)["frame"]), "hands": {},
           "meta": {"keypoints_key": key, "image_path": frame["image"].get("image_path")}}
    for side in SIDES:
        keypoints = entry[side]
        if keypoints is None:
            ctx.observe(f"{side}_no_annotation")
            continue
        ctx.observe(f"{side}_annotated")
        joints = keypoints["joints"][ASSEMBLYHANDS21_TO_MANO21]  # AssemblyHands order -> mano21, 1920x1080 px
        valid = keypoints["joints_valid"].reshape(-1)[ASSEMBLYHANDS21_TO_MANO21] > 0
        hand = visor_hands.get(side)
        outline = _outline_box(hand.polygons) if hand else None
        box = outline if outline is not None else _joints_box(joints, valid)
        removed = None
        if valid.sum() < job.min_visible:
            removed = f"fewer_than_{job.min_visible}_visible"
        elif job.detections is not None and assign(job.detections.get(name, []), side, box, job.min_iou)[0] is None:
            removed = "no_detection"  # (a hand with a valid joint has a box)
        if removed:
            ctx.observe(f"{side}_removed_{removed}")
        joint_box = _joints_box(joints, valid)
        row["hands"][side] = {
            "joints": joints, "valid": valid, "kept": removed is None, "box": box,
            "eval_box": geometry.crop_box(joint_box, EVAL_CROP_SCALE) if removed is None and joint_box is not None
            else np.full(4, np.nan),
            "mask": Polygons(hand.polygons, visor.SPARSE_SIZE) if hand else None,
            "contact": hand.contact if hand else None}
        row["meta"][side] = {"visible_joints": int(valid.sum()), "removed": removed,
                             "keypoints_bbox": None if keypoints["bbox"] is None else keypoints["bbox"].tolist(),
                             **(visor._hand_meta(hand, {}) if hand else {})}
    return row if any(h["kept"] for h in row["hands"].values()) else None


def _outline_box(polygons: list) -> np.ndarray | None:
    """x0, y0, x1, y1 of a hand's outline polygons (1920x1080 px), float32 as rows store it; None when empty."""
    points = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polygons
              if isinstance(p, list) and len(p) >= 3 and all(isinstance(v, list) and len(v) == 2 for v in p)]
    if not points:
        return None
    allp = np.concatenate(points)
    if not np.isfinite(allp).all():
        return None
    return np.concatenate([allp.min(0), allp.max(0)]).astype(np.float32).astype(np.float64)


def _joints_box(joints: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
    box, has = geometry.bbox_from_points(joints[None], valid[None])
    return box[0].astype(np.float64) if has[0] else None


def _frames(rows: list[dict], job: EpicHandsUnit, archive: ZipArchive | None) -> Frames:
    n = len(rows)
    hands = {}
    for side in SIDES:
        def get(key, default, side=side):
            return [r["hands"][side][key] if side in r["hands"] else default for r in rows]

        hands[side] = Hand(
            valid=np.array(get("kept", False), bool),
            joints_2d=np.stack(get("joints", np.full((21, 2), np.nan))),
            joints_valid=np.stack(get("valid", np.zeros(21, bool))),
            bbox=np.stack([b if b is not None else np.full(4, np.nan) for b in get("box", None)]),
            mask=get("mask", None), contact=get("contact", None),
            eval_box=np.stack(get("eval_box", np.full(4, np.nan))))
    base = f"{visor.SPARSE}/rgb_frames/{SPLIT}/{job.video.split('_')[0]}/{job.video}"
    images = [ImageRef(f"{base}/{r['name']}", file=None if archive else job.frames_dir / r["name"], archive=archive)
              for r in rows]
    return Frames(dataset=DATASET, split=SPLIT, sequence=job.video, camera=visor.CAMERA,
                  frame=np.array([r["frame"] for r in rows], np.int64), images=images, hands=hands,
                  meta=[r["meta"] for r in rows], expected_size=np.tile(KEYPOINT_SIZE, (n, 1)),
                  expected_size_note="(EpicHands keypoints are in 1920x1080 px)", label_file=job.keypoints_file)
