"""EPIC-KITCHENS VISOR sparse annotations into frame rows: hand masks (gloves merged), contact, class names.

Reads, under ROOT = the folder holding GroundTruth-SparseAnnotations/ (formats/visor_hands23_ego4d.md §1;
epic-kitchens/VISOR-HOS data_preparation/gen_coco_format.py):
  GroundTruth-SparseAnnotations/annotations/{split}/PXX_YY.json  {"video_annotations": [{"image": {name, image_path,
                                                                  video, subsequence}, "annotations": [entity]}]}
  GroundTruth-SparseAnnotations/rgb_frames/{split}/PXX/PXX_YY/   extracted frames <name> (flat), or
  GroundTruth-SparseAnnotations/rgb_frames/{split}/PXX/PXX_YY.zip  the shipped zip, read without unpacking
  correct.json (--correct)                                        VISOR-HOS's fixes: {image name: {hand: object id}}
  EPIC_100_noun_classes_v2.csv (--classes, or ROOT/...)           class ids -> keys ("hand:left", "knife", ...)

One unit per video, one row per annotated frame. Per hand (`left hand` / `right hand` entities), as VISOR-HOS's
gen_coco_format.py builds its hands (checked by running it beside this converter):
- mask: all its polygons (in 1920x1080 px, scaled to the stored image) as one RLE, plus those of the glove it is
  in: a glove is merged into a hand only when the hand's `in_contact_object` is that glove and the glove's
  `on_which_hand` lists the hand (the `rigth hand` typo fixed, a missing key read as None). A glove that lists
  hands of which none is annotated stands in for one hand: the left if listed, else the right. Polygons with
  fewer than 3 points are dropped and counted; a malformed polygon is an error for its frame.
- contact: `object` when `in_contact_object` is an entity of the frame (for a hand in a glove, the glove's own
  contact), `none` for hand/glove-not-in-contact, `inconclusive` for none-of-the-above, inconclusive, None or an
  id not in the frame (counted). The contacted entity's id, name and class are in meta.
No intrinsics, no joints: VISOR supervises masks and, through the label stage, grasp.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np

from handdata.core.converter import Unit, unit_id
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.io.fields import AnyOf, Int, ListOf, MapOf, Optional, Record, Spec, Str, check
from handdata.core.frames import Frames, Hand, ImageRef, Polygons
from handdata.io.jsonfiles import read_json
from handdata.io.media import ZipArchive
from handdata.io.paths import open_csv
from handdata.core.options import SourceOptions, option
from handdata.core.schema import SIDES

DATASET = "visor"
ROOT_HELP = "The folder holding GroundTruth-SparseAnnotations/."
ROOT_MARKER = "GroundTruth-SparseAnnotations"  # what ROOT holds (a wrong level is located from it)
LICENSE = "EPIC-KITCHENS VISOR is distributed under CC BY-NC 4.0 (https://epic-kitchens.github.io/VISOR); it binds these shards."
SPARSE = "GroundTruth-SparseAnnotations"
SPARSE_SIZE = (1920, 1080)  # (w, h) of the sparse polygons' pixel space
CAMERA = "0"  # the head-mounted camera, the only one
HANDS = {"left hand": "left", "right hand": "right"}
GLOVES = frozenset({"oven glove", "gloves", "rubber glove", "left glove", "right glove", "glove"})  # HOS glove_ls
ON_HAND_TYPOS = {"rigth hand": "right hand"}  # 13 train images (VISOR-HOS README)
NOT_IN_CONTACT = frozenset({"hand-not-in-contact", "glove-not-in-contact"})
INCONCLUSIVE = frozenset({"none-of-the-above", "inconclusive"})
FRAME_NAME = re.compile(r"^(?P<video>P\d+_\d+)_frame_(?P<frame>\d{1,10})\.jpg$")


class _Any(Spec):
    def __call__(self, value, path=""):
        return value


# What an annotation file holds (formats/visor_hands23_ego4d.md §1.2); polygons are checked in handdata.core.masks.
ENTITY = Record(
    defaults={"segments": []},
    id=Optional(Str()), name=Optional(Str()), class_id=Optional(Int()), segments=Optional(ListOf(_Any())),
    exhaustive=Optional(Str()), in_contact_object=Optional(Str()),
    on_which_hand=Optional(AnyOf((ListOf(Str()), Str()), "a list of hand names")),
)
FRAME = Record(
    defaults={"annotations": []},
    image=Record(name=Str(), image_path=Optional(Str()), subsequence=Optional(Str())),
    annotations=Optional(ListOf(ENTITY)),
)
CORRECTIONS = MapOf(Str(), MapOf(Str(), Str()))  # correct.json


class Split(str, Enum):
    train = "train"
    val = "val"


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.train, "Split to convert.")
    correct: Path | None = option(None, "VISOR-HOS's correct.json (fixes of in_contact_object).")
    classes: Path | None = option(None, "EPIC_100_noun_classes_v2.csv (default: ROOT/EPIC_100_noun_classes_v2.csv).")


@dataclass(frozen=True)
class VisorUnit:
    """One video: its annotation file, where its frames are, and what discovery read for it."""

    root: Path
    split: str
    video: str  # PXX_YY
    annotations: Path
    frames_dir: Path | None  # the extracted frames, or
    frames_zip: Path | None  # the shipped zip
    corrections: dict  # image name -> {hand name: object id}, this video's part of correct.json
    classes: dict  # class id -> key


# ---------------------------------------------------------------------------------------------- discovery


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    split = options.split.value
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
        out.append(Unit(unit_id(video), VisorUnit(
            root, split, video, path, frames_dir=frames_dir if frames_dir.is_dir() else None,
            frames_zip=None if frames_dir.is_dir() else frames_zip,
            corrections={k: v for k, v in corrections.items() if k.startswith(prefix)}, classes=classes)))
    return out


def load_corrections(path: Path) -> dict[str, dict[str, str]]:
    """VISOR-HOS's correct.json: {image name: {hand name: object id}}."""
    return check(CORRECTIONS, read_json(path, "file (--correct)"), path)


def load_classes(path: Path) -> dict[int, str]:
    """EPIC_100_noun_classes_v2.csv: id -> key (e.g. 300 -> 'hand:left')."""
    with open_csv(path, "file (--classes)") as f:
        rows = list(csv.DictReader(f))
    if not rows or not {"id", "key"} <= set(rows[0]):
        raise HanddataError(path, None, "expected the columns id, key, instances, category")
    classes = {}
    for line, row in enumerate(rows, start=2):
        try:
            classes[int(row["id"])] = check(Str(), row["key"], path, f"line {line}")
        except (TypeError, ValueError):
            raise HanddataError(path, f"line {line}", f"id is not a whole number: {row['id']!r}") from None
    return classes


# ----------------------------------------------------------------------------------------- hand semantics


@dataclass
class VisorHand:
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


def frame_hands(entities: list[dict], corrections: dict[str, str], counts: dict[str, int]) -> dict[str, VisorHand]:
    """The two sides of a frame from its entities, as VISOR-HOS's gen_coco_format.py builds them:
    - a hand whose `in_contact_object` is a glove that lists that hand in `on_which_hand` is in that glove: the
      glove's polygons join the hand's, and the glove's own `in_contact_object` is the hand's contact;
    - a glove that lists hands of which none is annotated stands in for one hand: the left if it lists the left
      hand, else the right (a second stand-in for the same side is merged into the first, and counted);
    - any other glove is an object like any other (a hand may be in contact with it)."""
    by_id = {e.get("id"): e for e in entities}
    present = {e.get("name") for e in entities if e.get("name") in HANDS}
    hands: dict[str, VisorHand] = {}
    for entity in entities:
        name = entity.get("name")
        if name not in HANDS:
            continue
        side = HANDS[name]
        if side in hands:
            counts["duplicate_hand_entity"] = counts.get("duplicate_hand_entity", 0) + 1
        hand = hands.setdefault(side, VisorHand(entity_id=entity.get("id"), exhaustive=entity.get("exhaustive")))
        hand.polygons += list(entity.get("segments") or [])
        value = corrections.get(name, entity.get("in_contact_object"))
        glove = by_id.get(value) if isinstance(value, str) else None
        if glove is not None and glove.get("name") in GLOVES and name in on_which_hand(glove):
            hand.glove_ids.append(glove.get("id"))
            hand.polygons += list(glove.get("segments") or [])
            value = glove.get("in_contact_object")  # hand in glove: the glove's own contact decides
        hand.contact, hand.target = _resolve(value, by_id, counts)
    for glove in entities:
        listed = on_which_hand(glove) if glove.get("name") in GLOVES else set()
        if not listed or listed & present:  # not on a hand, or its hand is annotated (and merged above, if in it)
            continue
        side = "left" if "left hand" in listed else "right"
        if side in hands:
            counts["glove_stand_ins_merged"] = counts.get("glove_stand_ins_merged", 0) + 1
        hand = hands.setdefault(side, VisorHand(exhaustive=glove.get("exhaustive")))
        hand.glove_ids.append(glove.get("id"))
        hand.polygons += list(glove.get("segments") or [])
        hand.contact, hand.target = _resolve(glove.get("in_contact_object"), by_id, counts)
    return hands


def _resolve(value, by_id: dict, counts: dict[str, int]) -> tuple[str, dict | None]:
    """in_contact_object -> object (with the entity) / none / inconclusive (VISOR-HOS: 1 / 0 / -1)."""
    if value in NOT_IN_CONTACT:
        return "none", None
    if value is None or value in INCONCLUSIVE or not isinstance(value, str):
        return "inconclusive", None
    target = by_id.get(value)
    if target is None:
        counts["contact_target_missing"] = counts.get("contact_target_missing", 0) + 1
        return "inconclusive", None
    return "object", target


# ------------------------------------------------------------------------------------------------ convert


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    """The video's annotated frames, in frame order: per side the hand's polygons (with its on-hand gloves) as a
    mask in the 1920x1080 annotation space, its contact, and the entity ids behind them in meta."""
    job: VisorUnit = unit.payload
    data = read_json(job.annotations, "annotation file")
    if not isinstance(data, dict) or not isinstance(data.get("video_annotations"), list):
        raise HanddataError(job.annotations, None, "missing key 'video_annotations'")
    rows, seen = [], set()
    for index, raw in enumerate(data["video_annotations"]):
        try:
            frame = check(FRAME, raw, job.annotations, f"video_annotations[{index}]")
            name = frame["image"]["name"]
            match = FRAME_NAME.match(name)
            if not match or match["video"] != job.video:
                raise HanddataError(job.annotations, name, f"image name is not {job.video}_frame_NNNNNNNNNN.jpg")
            if int(match["frame"]) in seen:
                raise HanddataError(job.annotations, name, "annotated twice in this file")
        except HanddataError as exc:
            ctx.error(exc)
            continue
        seen.add(int(match["frame"]))
        rows.append((int(match["frame"]), name, frame))
    rows.sort(key=lambda r: r[0])
    if not rows:
        return
    archive = ZipArchive(job.frames_zip) if job.frames_zip is not None else None
    try:
        yield _frames(rows, job, archive, ctx)
    finally:
        if archive is not None:
            archive.close()


def _frames(rows: list[tuple[int, str, dict]], job: VisorUnit, archive: ZipArchive | None, ctx: Context) -> Frames:
    participant = job.video.split("_")[0]
    base = f"{SPARSE}/rgb_frames/{job.split}/{participant}/{job.video}"
    images = [ImageRef(f"{base}/{name}", file=None if archive else job.frames_dir / name, archive=archive)
              for _, name, _ in rows]
    per_side: dict[str, dict[str, list]] = {s: {"valid": [], "mask": [], "contact": []} for s in SIDES}
    metas = []
    for _, name, frame in rows:
        counts: dict[str, int] = {}
        hands = frame_hands(frame["annotations"] or [], job.corrections.get(name, {}), counts)
        meta = {"image_path": frame["image"].get("image_path"), "subsequence": frame["image"].get("subsequence")}
        for side in SIDES:
            hand = hands.get(side)
            per_side[side]["valid"].append(hand is not None)
            # polygons are in the 1920x1080 space of the sparse annotations, rasterised at the stored size
            per_side[side]["mask"].append(Polygons(hand.polygons, SPARSE_SIZE) if hand else None)
            per_side[side]["contact"].append(hand.contact if hand else None)
            if hand:
                meta[side] = _hand_meta(hand, job.classes)
        for reason, count in counts.items():
            ctx.skip(reason, count)
        metas.append(meta)
    hands = {side: Hand(valid=np.array(v["valid"], bool), mask=v["mask"], contact=v["contact"])
             for side, v in per_side.items()}
    return Frames(dataset=DATASET, split=job.split, sequence=job.video, camera=CAMERA,
                  frame=np.array([r[0] for r in rows], np.int64), images=images, hands=hands, meta=metas,
                  label_file=job.annotations)


def _hand_meta(hand: VisorHand, classes: dict[int, str]) -> dict:
    meta = {"entity_id": hand.entity_id, "glove_ids": hand.glove_ids, "exhaustive": hand.exhaustive}
    if hand.target is not None:
        class_id = hand.target.get("class_id")
        meta.update({"contact_id": hand.target.get("id"), "contact_name": hand.target.get("name"),
                     "contact_class_id": class_id, "contact_class": classes.get(class_id)})
    return meta
