"""EPIC-KITCHENS VISOR sparse annotations into frame rows: hand masks (gloves merged), contact, class names.

Reads, under ROOT = the folder holding GroundTruth-SparseAnnotations/ (formats/visor_hands23_ego4d.md §1;
epic-kitchens/VISOR-HOS data_preparation/gen_coco_format.py):
  GroundTruth-SparseAnnotations/annotations/{split}/PXX_YY.json  {"video_annotations": [{"image": {name, image_path,
                                                                  video, subsequence}, "annotations": [entity]}]}
  GroundTruth-SparseAnnotations/rgb_frames/{split}/PXX/PXX_YY/   extracted frames <name> (flat), or
  GroundTruth-SparseAnnotations/rgb_frames/{split}/PXX/PXX_YY.zip  the shipped zip, read without unpacking
  correct.json (--correct)                                        VISOR-HOS's fixes: {image name: {hand: object id}}
  EPIC_100_noun_classes_v2.csv (--classes, or ROOT/...)           class ids -> keys ("hand:left", "knife", ...)

One unit per video, one row per annotated frame. Per hand (`left hand` / `right hand` entities):
- mask: all its polygons (in 1920x1080 px, scaled to the stored image) as one RLE, plus those of every glove on
  that hand (`on_which_hand`, the `rigth hand` typo fixed, a missing key read as None); a glove whose hand is
  not annotated counts as that hand (VISOR-HOS). Polygons with fewer than 3 points are dropped and counted.
- contact: `object` when `in_contact_object` is an entity of the frame (through an on-hand glove to the glove's
  own contact), `none` for hand/glove-not-in-contact, `inconclusive` for none-of-the-above, inconclusive, None
  or an id not in the frame (counted). The contacted entity's id, name and class are in meta.
No intrinsics, no joints: VISOR supervises masks and, through the label stage, grasp.
"""

from __future__ import annotations

import csv
import json
import re
import zipfile
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa

from handdata import masks
from handdata.converter import Unit, unit_id
from handdata.errors import Context, HanddataError, ImageMode
from handdata.jsonfiles import read_json
from handdata.media import LoadedImages, images_from_bytes, load_images
from handdata.schema import SIDES, frame_schema

DATASET = "visor"
SPARSE = "GroundTruth-SparseAnnotations"
SPARSE_SIZE = (1920, 1080)  # (w, h) of the sparse polygons' pixel space
CAMERA = "0"  # the head-mounted camera, the only one
HANDS = {"left hand": "left", "right hand": "right"}
GLOVES = frozenset({"oven glove", "gloves", "rubber glove", "left glove", "right glove", "glove"})  # HOS glove_ls
ON_HAND_TYPOS = {"rigth hand": "right hand"}  # 13 train images (VISOR-HOS README)
NOT_IN_CONTACT = frozenset({"hand-not-in-contact", "glove-not-in-contact"})
INCONCLUSIVE = frozenset({"none-of-the-above", "inconclusive"})
FRAME_NAME = re.compile(r"^(?P<video>P\d+_\d+)_frame_(?P<frame>\d+)\.jpg$")
BATCH_ROWS = 64
MAX_CHAIN = 4  # hand -> glove -> object; a longer chain is a loop


class Split(str, Enum):
    train = "train"
    val = "val"


@dataclass(frozen=True)
class Options:
    split: Split = Split.train
    correct: Path | None = None  # VISOR-HOS's correct.json
    classes: Path | None = None  # EPIC_100_noun_classes_v2.csv; default ROOT/EPIC_100_noun_classes_v2.csv


# ---------------------------------------------------------------------------------------------- discovery


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    split = Split(options.split).value
    folder = root / SPARSE / "annotations" / split
    paths = sorted(folder.glob("*.json"))
    if not paths:
        raise HanddataError(folder, None, f"no annotation files (expected {SPARSE}/annotations/{split}/PXX_YY.json)")
    corrections = load_corrections(options.correct) if options.correct else {}
    classes_path = options.classes or root / "EPIC_100_noun_classes_v2.csv"
    classes = load_classes(classes_path) if options.classes or classes_path.exists() else {}
    out = []
    for path in paths:
        video = path.stem
        participant = video.split("_")[0]
        frames_dir = root / SPARSE / "rgb_frames" / split / participant / video
        frames_zip = frames_dir.with_suffix(".zip")
        if not frames_dir.is_dir() and not frames_zip.is_file():
            ctx.error(HanddataError(frames_dir, None, f"no frames: neither this folder nor {frames_zip.name}"),
                      unit=unit_id(video))
            continue
        prefix = f"{video}_frame_"
        out.append(Unit(unit_id(video), {
            "root": str(root), "split": split, "video": video, "annotations": str(path),
            "frames_dir": str(frames_dir) if frames_dir.is_dir() else None,
            "frames_zip": str(frames_zip) if not frames_dir.is_dir() else None,
            "corrections": {k: v for k, v in corrections.items() if k.startswith(prefix)}, "classes": classes}))
    return out


def load_corrections(path: Path) -> dict[str, dict[str, str]]:
    value = read_json(path, "file (--correct)")
    if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
        raise HanddataError(path, None, "expected {image name: {hand name: object id}}")
    return value


def load_classes(path: Path) -> dict[int, str]:
    """EPIC_100_noun_classes_v2.csv: id -> key (e.g. 300 -> 'hand:left')."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        raise HanddataError(path, None, "missing file (--classes)") from None
    if not rows or not {"id", "key"} <= set(rows[0]):
        raise HanddataError(path, None, "expected the columns id, key, instances, category")
    return {int(r["id"]): r["key"] for r in rows}


# ----------------------------------------------------------------------------------------- hand semantics


@dataclass
class Hand:
    """One side of one frame: its polygons (hand + on-hand gloves), contact and the ids behind them."""

    entity_id: str | None = None  # None: the glove stands for a hand that is not annotated
    glove_ids: list[str] = field(default_factory=list)
    polygons: list = field(default_factory=list)
    contact: str = "inconclusive"
    target: dict | None = None  # the contacted entity
    exhaustive: str | None = None


def on_which_hand(entity: dict) -> set[str]:
    """The hands a glove is on: typo fixed; None, a missing key or 'inconclusive' -> none."""
    value = entity.get("on_which_hand")
    if not isinstance(value, (list, tuple)):
        return set()
    hands = {ON_HAND_TYPOS.get(v, v) for v in value}
    return hands & set(HANDS)


def frame_hands(entities: list[dict], corrections: dict[str, str], counts: dict[str, int]) -> dict[str, Hand]:
    """The two sides of a frame from its entities (VISOR-HOS semantics; see the module docstring)."""
    by_id = {e.get("id"): e for e in entities}
    gloves = [e for e in entities if e.get("name") in GLOVES]
    hands: dict[str, Hand] = {}
    for entity in entities:
        name = entity.get("name")
        if name not in HANDS:
            continue
        side = HANDS[name]
        if side in hands:
            counts["duplicate_hand_entity"] = counts.get("duplicate_hand_entity", 0) + 1
        hand = hands.setdefault(side, Hand(entity_id=entity.get("id"), exhaustive=entity.get("exhaustive")))
        hand.polygons += list(entity.get("segments") or [])
        on_this = [g for g in gloves if name in on_which_hand(g)]
        for glove in on_this:
            if glove.get("id") not in hand.glove_ids:
                hand.glove_ids.append(glove.get("id"))
                hand.polygons += list(glove.get("segments") or [])
        value = corrections.get(name, entity.get("in_contact_object"))
        hand.contact, hand.target = _resolve(value, {g.get("id") for g in on_this}, by_id, counts)
    for glove in gloves:  # a glove whose hand is not annotated counts as that hand
        for name in sorted(on_which_hand(glove)):
            side = HANDS[name]
            if side in hands and hands[side].entity_id is not None:
                continue
            hand = hands.setdefault(side, Hand(exhaustive=glove.get("exhaustive")))
            hand.glove_ids.append(glove.get("id"))
            hand.polygons += list(glove.get("segments") or [])
            hand.contact, hand.target = _resolve(glove.get("in_contact_object"), set(), by_id, counts)
    return hands


def _resolve(value, on_hand_gloves: set, by_id: dict, counts: dict[str, int]) -> tuple[str, dict | None]:
    """Follow in_contact_object from a hand (through its on-hand glove) to object / none / inconclusive."""
    for _ in range(MAX_CHAIN):
        if value in NOT_IN_CONTACT:
            return "none", None
        if value is None or value in INCONCLUSIVE or not isinstance(value, str):
            return "inconclusive", None
        target = by_id.get(value)
        if target is None:
            counts["contact_target_missing"] = counts.get("contact_target_missing", 0) + 1
            return "inconclusive", None
        if value in on_hand_gloves:  # hand in glove: the glove's own contact decides
            on_hand_gloves = on_hand_gloves - {value}
            value = target.get("in_contact_object")
            continue
        return "object", target
    return "inconclusive", None


# ------------------------------------------------------------------------------------------------ convert


class _Frames:
    """The frames of one video, from the extracted folder or straight from the zip (members by base name)."""

    def __init__(self, source: dict):
        self.dir = Path(source["frames_dir"]) if source["frames_dir"] else None
        self.zip = zipfile.ZipFile(source["frames_zip"]) if source["frames_zip"] else None
        self.zip_path = source["frames_zip"]
        self.members = {Path(n).name: n for n in self.zip.namelist()} if self.zip else {}

    def load(self, names: list[str], rels: list[str], mode: ImageMode) -> LoadedImages:
        if self.dir is not None:
            return load_images([(self.dir / n, r) for n, r in zip(names, rels)], mode)
        if mode is ImageMode.reference:
            raise HanddataError(self.zip_path, None, "--images reference needs extracted frames (zip members have "
                                "no path of their own)")
        items = []
        for name, rel in zip(names, rels):
            where = f"{self.zip_path}: {name}"
            member = self.members.get(name)
            try:
                data = self.zip.read(member) if member else None
            except (zipfile.BadZipFile, OSError) as exc:
                raise HanddataError(self.zip_path, name, f"unreadable zip member ({exc})") from None
            items.append((data, rel, where))
        return images_from_bytes(items)

    def close(self) -> None:
        if self.zip:
            self.zip.close()


def convert(unit: Unit, options: Options, ctx: Context) -> Iterator[pa.RecordBatch]:
    source = unit.source
    path = Path(source["annotations"])
    data = read_json(path, "annotation file")
    if not isinstance(data, dict) or not isinstance(data.get("video_annotations"), list):
        raise HanddataError(path, None, "missing key 'video_annotations'")
    frames = data["video_annotations"]
    rows = []
    for frame in frames:
        name = (frame.get("image") or {}).get("name", "")
        match = FRAME_NAME.match(name)
        if not match:
            ctx.error(HanddataError(path, name or "an image", "image name is not PXX_YY_frame_NNNNNNNNNN.jpg"))
            continue
        rows.append((int(match["frame"]), name, frame))
    rows.sort(key=lambda r: r[0])
    reader = _Frames(source)
    try:
        for start in range(0, len(rows), BATCH_ROWS):
            yield from _batch(rows[start : start + BATCH_ROWS], reader, source, ctx)
    finally:
        reader.close()


def _batch(rows: list[tuple[int, str, dict]], reader: _Frames, source: dict, ctx: Context) -> Iterator[pa.RecordBatch]:
    participant = source["video"].split("_")[0]
    base = f"{SPARSE}/rgb_frames/{source['split']}/{participant}/{source['video']}"
    loaded = reader.load([r[1] for r in rows], [f"{base}/{r[1]}" for r in rows], ctx.images)
    for exc in loaded.errors:
        ctx.error(exc)
    rows = [r for r, ok in zip(rows, loaded.ok) if ok]
    if not rows:
        return
    n = len(rows)
    columns: dict[str, list] = {f"{s}_{c}": [] for s in SIDES for c in ("valid", "mask", "bbox", "contact")}
    metas = []
    for (_, name, frame), info in zip(rows, loaded.infos):
        counts: dict[str, int] = {}
        hands = frame_hands(frame.get("annotations") or [], source["corrections"].get(name, {}), counts)
        scale = (info.width / SPARSE_SIZE[0], info.height / SPARSE_SIZE[1])
        meta = {"image_path": frame["image"].get("image_path"), "subsequence": frame["image"].get("subsequence")}
        for side in SIDES:
            hand = hands.get(side)
            rle, dropped = masks.polygons_to_rle(hand.polygons, info.height, info.width, scale) if hand else (None, 0)
            counts["polygon_under_3_points"] = counts.get("polygon_under_3_points", 0) + dropped
            box = masks.bbox(rle) if rle else None
            columns[f"{side}_valid"].append(hand is not None)
            columns[f"{side}_mask"].append(rle)
            columns[f"{side}_bbox"].append(None if box is None else box.astype(np.float32))
            columns[f"{side}_contact"].append(hand.contact if hand else None)
            if hand:
                meta[side] = _hand_meta(hand, source["classes"])
        for reason, count in counts.items():
            ctx.skip(reason, count)
        metas.append(json.dumps(meta, sort_keys=True))
    numbers = [r[0] for r in rows]
    nan_joints = np.full((n, 21, 2), np.nan, np.float32)
    columns.update({
        "sample_id": [f"{DATASET}/{source['video']}/{CAMERA}/{k}" for k in numbers],
        "dataset": [DATASET] * n, "split": [source["split"]] * n, "sequence": [source["video"]] * n,
        "camera": [CAMERA] * n, "frame": np.array(numbers, np.int64), "image": loaded.column,
        "image_width": np.array([i.width for i in loaded.infos], np.int32),
        "image_height": np.array([i.height for i in loaded.infos], np.int32), "meta": metas,
        **{f"{s}_joints_2d": nan_joints for s in SIDES},
        **{f"{s}_joints_valid": np.zeros((n, 21), bool) for s in SIDES},
    })
    columns.update({f"{s}_valid": np.array(columns[f"{s}_valid"], bool) for s in SIDES})
    yield frame_schema().batch(columns, n)


def _hand_meta(hand: Hand, classes: dict[int, str]) -> dict:
    meta = {"entity_id": hand.entity_id, "glove_ids": hand.glove_ids, "exhaustive": hand.exhaustive}
    if hand.target is not None:
        class_id = hand.target.get("class_id")
        meta.update({"contact_id": hand.target.get("id"), "contact_name": hand.target.get("name"),
                     "contact_class_id": class_id, "contact_class": classes.get(class_id)})
    return meta
