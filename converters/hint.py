"""HInt (HaMeR's in-the-wild 2D benchmark): one row per image, 21 2D keypoints with occlusion labels.

Pavlakos et al., CVPR 2024: frames of Ego4D, EPIC-KITCHENS VISOR and Hands23's New Days; one hand per image.

Reads, under ROOT = the folder holding `{TRAIN,VAL,TEST}_{ego4d,epick,newdays}_img/` and `{VAL,TEST}_ego4d_seq/`
(HInt_annotation, or HInt_annotation_partial without the Ego4D frames) (formats/hot3d_hint.md §2; ddshan/hint
README.md:25-39, visualize_HInt/draw_hand.py:17-37, fast_visualizer.py:33-86, prep_HInt/prep_ego4d.py:141-142):
  <FOLDER>/<name>.jpg + <name>.json   the JSON is a list of one hand {"keypoints": 21 x (x, y[, conf]) in image px,
                                      OpenPose order; "occlusion": 21 of 0 | 1 (1 = occluded); "bbox": [[x1, y1,
                                      x2, y2]] (a flat box of 4 is read too)}
Image names (the side is the `_l` / `_r` suffix; no JSON key holds it):
  Ego4D     <clip_uid>_<action_id>_<clip_frame>_<frame type: pre_45|pre_30|pre_15|pre_frame|contact_frame|
            pnr_frame|post_frame>_<l|r>.jpg; the image is the clip's 0-based frame <clip_frame> (prep_ego4d.py
            decodes frame clip_frame + 1 of ffmpeg's 1-based numbering)
  EPIC      EK_<index>_<PXX_YY>_frame_<10 digits>_<l|r>.jpg: VISOR's frame of that video and number
  New Days  ND_<YouTube id, 11 characters>_frame<6 digits>_<l|r>.jpg
(finalize_HInt.py:3-27 lists names of each kind.)

Rows: one per image. Identity columns carry the source frame, so `handdata overlap` knows it: `sequence` is the
source video (EPIC `PXX_YY`; Ego4D the canonical video_uid, from the clip's `video_start_frame` in ego4d.json
(--ego4d-metadata, or ROOT/ego4d.json), else the clip_uid; New Days the YouTube id) and `frame` its frame number
(Ego4D: the canonical video's 0-based frame, video_start_frame + clip_frame; else the clip's). `camera` names the
source and the annotated instance, `<source>-<img|seq>-<instance>` (`ego4d_clip` for an Ego4D row whose clip is
not mapped to its video; the instance is `<action_id>-<frame type>-<side>` for Ego4D, `<index>-<side>` for EPIC,
`<side>` for New Days): HInt annotates some hands twice, under two action ids, and both are kept, as HaMeR scores
them. A keypoint is valid where it is finite (and, with a third column, its confidence > 0.5, HaMeR's rule,
pose_utils.py:309); occluded joints are located too (HaMeR's OCC subset scores them). `<side>_joints_occluded`
holds the occlusion label (HaMeR's VIS / OCC subsets select on it), `<side>_bbox` the box as HInt gives it.
"""

from __future__ import annotations

import logging
import os
import re
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import ijson
import numpy as np

from handdata.core.context import Context
from handdata.core.converter import Unit, unit_id
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import OPENPOSE21_TO_MANO21
from handdata.core.options import SourceOptions, option
from handdata.core.schema import SIDES
from handdata.io.errors import HanddataError
from handdata.io.fields import MAX_FRAME, Array, Int, Optional, Record, Str, check
from handdata.io.jsonfiles import read_json, streaming

log = logging.getLogger(__name__)

DATASET = "hint"
ROOT_HELP = ("The folder holding {TRAIN,VAL,TEST}_{ego4d,epick,newdays}_img/ (HInt_annotation or "
             "HInt_annotation_partial).")
LICENSE = ("HInt's annotations come with HaMeR (github.com/ddshan/hint, code MIT; the annotations' licence is not "
           "stated); its frames are under their sources' terms: Ego4D's licence agreement, EPIC-KITCHENS' CC BY-NC 4.0, "
           "and New Days' YouTube frames for research use (Hands23). They bind these shards.")
SOURCES = ("ego4d", "epick", "newdays")
FRAME_TYPES = ("pre_45", "pre_30", "pre_15", "pre_frame", "contact_frame", "pnr_frame", "post_frame")
SIDE_OF = {"l": "left", "r": "right"}
UUID = r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}"
NAMES = {
    "ego4d": re.compile(rf"^(?P<clip>{UUID})_(?P<action>{UUID})_(?P<frame>\d{{1,7}})_"
                        rf"(?P<type>{'|'.join(FRAME_TYPES)})_(?P<side>[lr])$"),
    "epick": re.compile(r"^EK_(?P<index>\d{1,6})_(?P<video>P\d{2}_\d{2,3})_frame_(?P<frame>\d{10})_(?P<side>[lr])$"),
    "newdays": re.compile(r"^ND_(?P<video>[A-Za-z0-9_-]{11})_frame(?P<frame>\d{6})_(?P<side>[lr])$"),
}
CONFIDENT = 0.5  # a third keypoint column is a confidence: HaMeR counts a keypoint where it is > 0.5
MAX_PX = 1e5
HAND = Record(
    keypoints=Array(((21, None),), finite=False, min=-MAX_PX, max=MAX_PX, nulls=True),
    occlusion=Array(((21,),), min=0, max=1),
    bbox=Array(((1, 4), (4,)), min=-MAX_PX, max=MAX_PX),  # [[x1, y1, x2, y2]] as HInt writes it, or flat
)
CLIP = Record(clip_uid=Str(), video_uid=Str(), video_start_frame=Int(0, MAX_FRAME),
              video_end_frame=Optional(Int(0, MAX_FRAME)))


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


class Source(str, Enum):
    ego4d = "ego4d"
    epick = "epick"
    newdays = "newdays"
    all = "all"


class Folders(str, Enum):
    img = "img"
    seq = "seq"
    all = "all"


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.test, "Split to convert (HaMeR scores TEST).")
    source: Source = option(Source.all, "Frames of one source (ego4d, epick, newdays) or all.")
    folders: Folders = option(Folders.img, "The _img folders (HaMeR's benchmark), the Ego4D _seq folders, or all.")
    ego4d_metadata: Path | None = option(None, "Ego4D's ego4d.json (its clips[] map a clip to its canonical video; "
                                         "default: ROOT/ego4d.json when present).")


@dataclass(frozen=True)
class Image:
    """One image of a folder, as its name says: where its frame comes from."""

    stem: str
    source: str  # ego4d | ego4d_clip | epick | newdays
    sequence: str
    frame: int
    camera: str
    side: str
    meta: tuple  # (key, value) pairs of what the name says


@dataclass(frozen=True)
class HIntUnit:
    root: Path
    split: str
    folder: str  # e.g. TEST_epick_img
    sequence: str
    images: tuple[Image, ...]


def frame_source(camera: str) -> str:
    """Where a HInt row's frame comes from, from its `camera` (`<source>-...`): ego4d, ego4d_clip (an Ego4D clip not
    mapped to its video), epick or newdays."""
    return camera.split("-", 1)[0]


def subset(camera: str) -> str:
    """The HInt subset a row belongs to (ego4d, epick, newdays), as HaMeR reports them."""
    source = frame_source(camera)
    return "ego4d" if source == "ego4d_clip" else source


def folder_names(split: str, source: str, folders: str) -> list[str]:
    """The folders a run reads: `{SPLIT}_{source}_{img|seq}` (only Ego4D has _seq folders, in VAL and TEST)."""
    out = []
    for src in SOURCES if source == "all" else (source,):
        for kind in ("img", "seq") if folders == "all" else (folders,):
            if kind == "seq" and (src != "ego4d" or split == "train"):
                continue
            out.append(f"{split.upper()}_{src}_{kind}")
    return out


def parse_name(name: str, source: str, where: Path) -> dict:
    """What an image name says: the source frame and the hand side (a name of another form is an error)."""
    stem = name[:-4] if name.endswith(".jpg") else name
    match = NAMES[source].match(stem)
    if match is None:
        forms = {"ego4d": "<clip_uid>_<action_id>_<clip_frame>_<frame type>_<l|r>.jpg",
                 "epick": "EK_<index>_<PXX_YY>_frame_<10 digits>_<l|r>.jpg",
                 "newdays": "ND_<YouTube id>_frame<6 digits>_<l|r>.jpg"}
        raise HanddataError(where / f"{stem}.jpg", None, f"not a HInt {source} image name ({forms[source]})")
    return match.groupdict()


def explain_empty(root: Path, options: Options) -> str | None:
    present = sorted(p.name for p in root.iterdir() if p.is_dir() and re.match(r"^(TRAIN|VAL|TEST)_\w+_(img|seq)$", p.name))
    return f"the HInt folders here: {', '.join(present)} (--split, --source, --folders)" if present else \
        f"{root} holds no HInt folder ({{TRAIN,VAL,TEST}}_{{ego4d,epick,newdays}}_img/)"


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    wanted = folder_names(options.split.value, options.source.value, options.folders.value)
    present = [f for f in wanted if (root / f).is_dir()]
    if not present:
        return []
    stems = {folder: _pairs(root / folder, ctx) for folder in present}  # each folder listed once
    clips, metadata = None, None
    if any("_ego4d_" in f for f in present):
        metadata = options.ego4d_metadata or (root / "ego4d.json" if (root / "ego4d.json").is_file() else None)
        wanted_clips = {s.split("_", 1)[0] for f in present if "_ego4d_" in f for s in stems[f]}
        clips = _clip_starts(Path(metadata), wanted_clips) if metadata else {}
    out = []
    for folder in present:
        source = folder.split("_")[1]
        kind = folder.rsplit("_", 1)[1]
        groups: dict[str, list[Image]] = defaultdict(list)
        for stem in stems[folder]:
            try:
                image = _image(stem, source, kind, root / folder, clips)
            except HanddataError as exc:
                ctx.error(exc)
                continue
            groups[image.sequence].append(image)
        for sequence in sorted(groups):
            images = tuple(sorted(groups[sequence], key=lambda im: (im.frame, im.stem)))
            out.append(Unit(unit_id(folder, sequence), HIntUnit(root, options.split.value, folder, sequence, images),
                            frames=len(images)))
    unmapped = sum(1 for u in out for im in u.payload.images if im.source == "ego4d_clip")
    if unmapped:
        ctx.observe("ego4d_clip_not_mapped", unmapped)
        if metadata:
            log.warning("%s: %d Ego4D images keep their clip's identity (clip_uid, clip frame): their clips are not "
                        "in the ego4d.json given (%s): another Ego4D release?", root, unmapped, metadata)
        else:
            log.warning("%s: %d Ego4D images keep their clip's identity (clip_uid, clip frame): no ego4d.json; give "
                        "--ego4d-metadata (Ego4D's ego4d.json) to map them to their canonical videos", root, unmapped)
    return out


def _pairs(folder: Path, ctx: Context) -> list[str]:
    """The stems with both a .jpg and a .json; a file without its pair is an error naming it."""
    jpg, js = set(), set()
    with os.scandir(folder) as entries:
        for entry in entries:
            if entry.name.endswith(".jpg"):
                jpg.add(entry.name[:-4])
            elif entry.name.endswith(".json"):
                js.add(entry.name[:-5])
    for stem in sorted(js - jpg):
        ctx.error(HanddataError(folder / f"{stem}.jpg", None, f"missing (its annotation {stem}.json is here)"))
    for stem in sorted(jpg - js):
        ctx.error(HanddataError(folder / f"{stem}.json", None, f"missing (the image {stem}.jpg has no annotation)"))
    return sorted(jpg & js)


def _image(stem: str, source: str, kind: str, folder: Path, clips: dict | None) -> Image:
    parts = parse_name(stem, source, folder)
    side = SIDE_OF[parts["side"]]
    if source == "epick":
        return Image(stem, source, parts["video"], int(parts["frame"]), f"epick-{kind}-{int(parts['index']):04d}-{parts['side']}",
                     side, (("index", int(parts["index"])),))
    if source == "newdays":
        return Image(stem, source, parts["video"], int(parts["frame"]), f"newdays-{kind}-{parts['side']}", side, ())
    clip_frame = int(parts["frame"])
    meta = (("clip_uid", parts["clip"]), ("action_id", parts["action"]), ("clip_frame", clip_frame),
            ("frame_type", parts["type"]))
    instance = f"{parts['action']}-{parts['type']}-{parts['side']}"
    start = (clips or {}).get(parts["clip"])
    if start is None:
        return Image(stem, "ego4d_clip", parts["clip"], clip_frame, f"ego4d_clip-{kind}-{instance}", side,
                     meta + (("video_uid", None),))
    video_uid, first, end = start
    if end is not None and first + clip_frame >= end:
        raise HanddataError(folder / f"{stem}.jpg", None, f"clip frame {clip_frame} is past the clip's end in "
                            f"ego4d.json (video frames {first} to {end})")
    return Image(stem, "ego4d", video_uid, first + clip_frame, f"ego4d-{kind}-{instance}", side,
                 meta + (("video_uid", video_uid),))


def _clip_starts(path: Path, wanted: set[str]) -> dict[str, tuple[str, int, int | None]]:
    """clip_uid -> (video_uid, video_start_frame, video_end_frame) for the `wanted` clips, from ego4d.json's clips[]
    (streamed: the file is large)."""
    out = {}
    listed = 0
    with streaming(path, "Ego4D metadata (ego4d.json)") as f:
        for index, clip in enumerate(ijson.items(f, "clips.item", use_float=True)):
            listed += isinstance(clip, dict) and "clip_uid" in clip
            if not isinstance(clip, dict) or clip.get("clip_uid") not in wanted:
                continue
            clip = check(CLIP, clip, path, f"clips[{index}]")
            out[clip["clip_uid"]] = (clip["video_uid"], clip["video_start_frame"], clip["video_end_frame"])
    if not listed:  # another file, or another shape: no clip would be mapped
        raise HanddataError(path, None, "holds no clips[] of {clip_uid, video_uid, video_start_frame, ...}: not "
                            "Ego4D's ego4d.json")
    return out


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    job: HIntUnit = unit.payload
    folder = job.root / job.folder
    rows = []
    for image in job.images:
        path = folder / f"{image.stem}.json"
        try:
            rows.append((image, _hand(read_json(path, "HInt annotation"), path)))
        except HanddataError as exc:
            ctx.error(exc)
    if not rows:
        return
    n = len(rows)
    hands = {}
    for side in SIDES:
        mine = np.array([im.side == side for im, _ in rows])
        if not mine.any():
            continue

        def stack(key, shape, fill, mine=mine):
            return np.stack([hand[key] if m else np.full(shape, fill) for m, (_, hand) in zip(mine, rows)])

        hands[side] = Hand(valid=mine, joints_2d=stack("joints", (21, 2), np.nan),
                           joints_valid=stack("valid", (21,), False), bbox=stack("bbox", (4,), np.nan),
                           occluded=stack("occluded", (21,), False))
    metas = [{"image_name": f"{im.stem}.jpg", "folder": job.folder, "source": im.source, **dict(im.meta)}
             for im, _ in rows]
    yield Frames(
        dataset=DATASET, split=job.split, sequence=job.sequence, camera=[im.camera for im, _ in rows],
        frame=np.array([im.frame for im, _ in rows], np.int64),
        images=[ImageRef.under(job.root, f"{job.folder}/{im.stem}.jpg", folder) for im, _ in rows],
        hands=hands, meta=metas, expected_size=np.full((n, 2), -1), label_file=folder)


def _hand(data, path: Path) -> dict:
    """A HInt annotation: a list of one hand -> mano21 joints, validity, occlusion and box."""
    if not isinstance(data, list) or len(data) != 1:
        count = f"{len(data)} items" if isinstance(data, list) else type(data).__name__
        raise HanddataError(path, None, f"expected a list of one hand (HInt annotates one hand per image), got {count}")
    hand = check(HAND, data[0], path, "[0]")
    keypoints = hand["keypoints"]
    if keypoints.shape[1] < 2:
        raise HanddataError(path, "[0]", f"keypoints: expected 21 x (x, y[, confidence]), got {keypoints.shape}")
    valid = np.isfinite(keypoints[:, :2]).all(1)
    if keypoints.shape[1] >= 3:
        valid &= keypoints[:, 2] > CONFIDENT
    box = hand["bbox"].reshape(4)
    if not (box[2] >= box[0] and box[3] >= box[1]):
        raise HanddataError(path, "[0]", f"bbox: expected x1, y1, x2, y2 with x2 >= x1 and y2 >= y1, got {box.tolist()}")
    joints = np.where(valid[:, None], keypoints[:, :2], np.nan)
    return {"joints": joints[OPENPOSE21_TO_MANO21], "valid": valid[OPENPOSE21_TO_MANO21],
            "occluded": (hand["occlusion"] > 0.5)[OPENPOSE21_TO_MANO21], "bbox": box}
