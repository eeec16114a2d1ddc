"""Writes a tiny EPIC-KITCHENS VISOR sparse tree in the release's layout, for tests and the demo.

Layout (formats/visor_hands23_ego4d.md §1.1-1.2): GroundTruth-SparseAnnotations/annotations/{split}/PXX_YY.json
and rgb_frames/{split}/PXX/PXX_YY.zip (flat members) and/or the extracted PXX_YY/ folder; 1920x1080 frames named
PXX_YY_frame_NNNNNNNNNN.jpg, with each hand and object painted where its polygons are.
The frames cover: a hand of two polygons plus an empty and a 2-point polygon; contact by id; a hand in a glove
whose own contact decides; a glove on both hands with the `rigth hand` typo; a glove without `on_which_hand`;
a glove whose hand is not annotated; a glove listing a hand that is not in it; a glove on both hands, neither
annotated; not in contact, none-of-the-above, inconclusive and None; and, given
VISOR-HOS's correct.json, the frames it names with the entity ids it points to (written with the wrong contact,
so that applying the fix shows).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from hashlib import md5
from pathlib import Path

import cv2
import numpy as np

SPARSE = "GroundTruth-SparseAnnotations"
SIZE = (1920, 1080)
CLASS_IDS = {"left hand": 300, "right hand": 301, "knife": 4, "plate": 2, "pan": 5, "sponge": 9, "cup": 13,
             "rubber glove": 60, "oven glove": 60, "glove": 60}  # EPIC_100_noun_classes_v2.csv: 60 glove


@dataclass
class VisorSample:
    root: Path
    frames: dict[str, dict] = field(default_factory=dict)  # image name -> the frame record written


def _id(*parts) -> str:
    return md5("/".join(map(str, parts)).encode()).hexdigest()  # 32 hex chars, like VISOR's mask ids


def _blob(cx: float, cy: float, rx: float, ry: float, n: int = 12) -> list[list[float]]:
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    radius = 1 + 0.15 * np.sin(3 * angles)
    return [[round(cx + rx * r * np.cos(a), 2), round(cy + ry * r * np.sin(a), 2)] for a, r in zip(angles, radius)]


def _entity(video: str, frame: int, name: str, segments: list, **extra) -> dict:
    entity = {"id": _id(video, frame, name, extra.get("tag", "")), "name": name, "class_id": CLASS_IDS[name],
              "segments": segments, "exhaustive": "y"}
    entity.update({k: v for k, v in extra.items() if k != "tag"})
    return entity


def _scenes(video: str) -> dict[int, list[dict]]:
    """frame number -> entities, for the scenarios of the module docstring."""
    scenes = {}
    f = 140
    knife = _entity(video, f, "knife", [_blob(1100, 600, 120, 40)])
    scenes[f] = [
        _entity(video, f, "left hand", [_blob(500, 700, 110, 140), _blob(700, 820, 60, 50), [], [[10, 10], [20, 20]]],
                in_contact_object="hand-not-in-contact"),
        _entity(video, f, "right hand", [_blob(1250, 650, 120, 150)], in_contact_object=knife["id"]),
        knife,
    ]
    f = 212
    plate = _entity(video, f, "plate", [_blob(600, 400, 200, 80)])
    glove = _entity(video, f, "rubber glove", [_blob(560, 640, 120, 90)], on_which_hand=["left hand"],
                    in_contact_object=plate["id"])
    scenes[f] = [
        _entity(video, f, "left hand", [_blob(520, 720, 100, 120)], in_contact_object=glove["id"]),
        glove, plate,
        _entity(video, f, "right hand", [_blob(1300, 700, 110, 140)], in_contact_object="none-of-the-above"),
    ]
    f = 305
    oven = _entity(video, f, "oven glove", [_blob(960, 700, 300, 120)], on_which_hand=["left hand", "rigth hand"],
                   in_contact_object="glove-not-in-contact")
    scenes[f] = [
        _entity(video, f, "left hand", [_blob(700, 750, 90, 110)], in_contact_object=oven["id"]),
        _entity(video, f, "right hand", [_blob(1220, 750, 90, 110)], in_contact_object=oven["id"]),
        oven,
    ]
    f = 388
    loose = _entity(video, f, "glove", [_blob(1500, 300, 80, 60)], in_contact_object=None)  # no on_which_hand key
    scenes[f] = [
        _entity(video, f, "right hand", [_blob(1400, 400, 100, 120)], in_contact_object=loose["id"]),
        _entity(video, f, "left hand", [_blob(450, 800, 100, 130)], in_contact_object="inconclusive"),
        loose,
    ]
    f = 451
    pan = _entity(video, f, "pan", [_blob(1000, 500, 250, 100)])
    scenes[f] = [
        _entity(video, f, "glove", [_blob(1200, 650, 110, 130)], on_which_hand=["right hand"],
                in_contact_object=pan["id"]),
        pan,
        _entity(video, f, "left hand", [_blob(500, 700, 100, 130)], in_contact_object=None),
    ]
    f = 530  # a glove listing the left hand, which does not point at it: not merged; the right hand touches it
    plate = _entity(video, f, "plate", [_blob(900, 300, 200, 80)])
    glove = _entity(video, f, "rubber glove", [_blob(600, 500, 100, 80)], on_which_hand=["left hand"],
                    in_contact_object=plate["id"])
    scenes[f] = [
        _entity(video, f, "left hand", [_blob(500, 750, 100, 120)], in_contact_object="hand-not-in-contact"),
        glove, plate,
        _entity(video, f, "right hand", [_blob(1300, 700, 110, 140)], in_contact_object=glove["id"]),
    ]
    f = 602  # a glove on both hands, neither annotated: it stands in for one hand, the left
    scenes[f] = [_entity(video, f, "oven glove", [_blob(960, 650, 280, 120)], on_which_hand=["left hand", "right hand"],
                         in_contact_object="glove-not-in-contact")]
    return scenes


def _corrected_scene(video: str, frame: int, fixes: dict[str, str]) -> list[dict]:
    """A frame named in correct.json: the objects it points to exist, the hands say not in contact."""
    entities = []
    for hand, object_id in sorted(fixes.items()):
        x = 500 + 800 * (hand == "right hand")
        entities.append(_entity(video, frame, hand, [_blob(x, 700, 100, 130)], in_contact_object="hand-not-in-contact"))
        if all(e["id"] != object_id for e in entities):
            entities.append({"id": object_id, "name": "cup", "class_id": CLASS_IDS["cup"], "exhaustive": "y",
                             "segments": [_blob(x, 450, 90, 60)]})
    return entities


def _paint(entities: list[dict]) -> np.ndarray:
    image = np.full((SIZE[1], SIZE[0], 3), 90, np.uint8)
    image[:, :, 0] = np.linspace(40, 140, SIZE[0], dtype=np.uint8)[None, :]
    for entity in entities:
        color = (60, 160, 230) if entity["name"] in ("left hand", "right hand") else (200, 200, 200)
        for polygon in entity["segments"]:
            if len(polygon) >= 3:
                cv2.fillPoly(image, [np.round(np.array(polygon) * 16).astype(np.int32)], color, cv2.LINE_AA, shift=4)
    return image


def write_visor_sample(root: str | Path, *, corrections: dict | None = None, zipped: bool = True,
                       extracted: bool = True, videos: dict[str, list[str]] | None = None) -> VisorSample:
    """Write the tree under `root`; `corrections` (VISOR-HOS's correct.json) adds the frames it names for the
    videos written; frames are written zipped and/or extracted."""
    root = Path(root)
    videos = videos or {"train": ["P01_01", "P02_03", "P03_101"], "val": ["P04_109"]}
    sample = VisorSample(root)
    corrections = corrections or {}
    for split, names in videos.items():
        for video in names:
            scenes = _scenes(video) if video in ("P01_01", "P04_109") else {
                k: v for k, v in list(_scenes(video).items())[:2]}
            for name, fixes in corrections.items():
                if name.startswith(f"{video}_frame_"):
                    scenes[int(name.split("_frame_")[1][:-4])] = _corrected_scene(video, int(name[-14:-4]), fixes)
            records = []
            participant = video.split("_")[0]
            folder = root / SPARSE / "rgb_frames" / split / participant / video
            images = {}
            for k, (frame, entities) in enumerate(sorted(scenes.items())):
                name = f"{video}_frame_{frame:010d}.jpg"
                subsequence = f"{video}_seq_{k // 3:05d}"
                record = {"image": {"name": name, "video": video, "subsequence": subsequence,
                                    "image_path": f"{video}/Part_001/{subsequence}/frame_{frame:010d}/{name}"},
                          "annotations": entities}
                records.append(record)
                sample.frames[name] = record
                images[name] = cv2.imencode(".jpg", _paint(entities), [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
            if extracted:
                folder.mkdir(parents=True, exist_ok=True)
                for name, data in images.items():
                    (folder / name).write_bytes(data)
            if zipped:
                folder.parent.mkdir(parents=True, exist_ok=True)
                with zipfile.ZipFile(folder.with_suffix(".zip"), "w", zipfile.ZIP_STORED) as zf:
                    for name, data in images.items():
                        zf.writestr(name, data)
            path = root / SPARSE / "annotations" / split / f"{video}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"video_annotations": records}))
    return sample


def write_visor_from_images(root: str | Path, images: dict[str, tuple[bytes, dict[str, list]]], split: str = "val"
                            ) -> VisorSample:
    """A VISOR sparse tree (extracted frames) holding the given images: {frame name: (JPEG bytes, {"left hand" |
    "right hand": polygon})}, e.g. real EPIC frames with hands drawn where a detector found them."""
    root = Path(root)
    sample = VisorSample(root)
    by_video: dict[str, list] = {}
    for name, (data, hands) in sorted(images.items()):
        video = name.split("_frame_")[0]
        frame = int(name.split("_frame_")[1][:-4])
        entities = [_entity(video, frame, hand, [polygon], in_contact_object="hand-not-in-contact")
                    for hand, polygon in sorted(hands.items())]
        record = {"image": {"name": name, "video": video, "subsequence": f"{video}_seq_00000",
                            "image_path": f"{video}/Part_001/{video}_seq_00000/frame_{frame:010d}/{name}"},
                  "annotations": entities}
        by_video.setdefault(video, []).append(record)
        sample.frames[name] = record
        folder = root / SPARSE / "rgb_frames" / split / video.split("_")[0] / video
        folder.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
    for video, records in by_video.items():
        path = root / SPARSE / "annotations" / split / f"{video}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"video_annotations": records}))
    return sample
