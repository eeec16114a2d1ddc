"""Benchmark: `handdata convert visor` on a generated 300-frame 1920x1080 video, and its mask stage.

The video's frames each hold two hands (two polygons each), an on-hand glove in every other frame and three
objects. It prints the conversion's frames/s (workers=2, frames from the zip and from the extracted folder) and
the mask stage alone: handdata's polygons -> RLE (pycocotools, no dense image) against the dense route a
typical converter takes (cv2.fillPoly into a full-resolution array, then RLE encode), in the same process. A first, untimed conversion
takes the one-off start-up (imports, the worker pool's fork server) out of the figures.
Run: python benchmarks/convert_visor.py [--frames 300]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
from pycocotools import mask as coco_mask

from handdata.core import masks
from handdata.converters.visor import frame_hands
from handdata.converters import convert
from handdata.samples.visor import SPARSE, _blob, _entity, _paint


def write_video(root: Path, frames: int) -> list[dict]:
    rng = np.random.default_rng(0)
    video, records, images = "P01_01", [], {}
    for k in range(frames):
        number = 100 + 7 * k
        jitter = rng.normal(0, 20, 8)
        objects = [_entity(video, number, name, [_blob(400 + 500 * i + jitter[i], 300 + jitter[i + 3], 150, 70)])
                   for i, name in enumerate(("knife", "plate", "pan"))]
        left = _entity(video, number, "left hand", [_blob(520 + jitter[6], 700, 110, 140), _blob(700, 820, 60, 50)],
                       in_contact_object=objects[1]["id"])
        right = _entity(video, number, "right hand", [_blob(1250 + jitter[7], 650, 120, 150), _blob(1400, 800, 50, 40)],
                        in_contact_object=objects[0]["id"])
        entities = [left, right, *objects]
        if k % 2:
            glove = _entity(video, number, "rubber glove", [_blob(560, 640, 120, 90)], on_which_hand=["left hand"],
                            in_contact_object=objects[1]["id"])
            left["in_contact_object"] = glove["id"]
            entities.append(glove)
        name = f"{video}_frame_{number:010d}.jpg"
        records.append({"image": {"name": name, "video": video, "subsequence": f"{video}_seq_{k // 6:05d}",
                                  "image_path": f"{video}/{name}"}, "annotations": entities})
        images[name] = cv2.imencode(".jpg", _paint(entities), [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
    folder = root / SPARSE / "rgb_frames" / "train" / "P01" / video
    folder.mkdir(parents=True)
    with zipfile.ZipFile(folder.with_suffix(".zip"), "w") as zf:
        for name, data in images.items():
            (folder / name).write_bytes(data)
            zf.writestr(name, data)
    path = root / SPARSE / "annotations" / "train" / f"{video}.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"video_annotations": records}))
    return records


def dense_rle(polygons: list, height: int, width: int) -> dict:
    mask = np.zeros((height, width), np.uint8)
    for polygon in polygons:
        if len(polygon) >= 3:
            cv2.fillPoly(mask, [np.round(np.asarray(polygon)).astype(np.int32)], 1)
    return coco_mask.encode(np.asfortranarray(mask))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="handdata-bench-visor-") as tmp:
        root = Path(tmp) / "visor"
        records = write_video(root, args.frames)
        hands = [h for r in records for h in frame_hands(r["annotations"], {}, {}).values()]
        timings = {}
        for label, encode in (("handdata polygons -> RLE", lambda p: masks.polygons_to_rle(p, 1080, 1920)),
                              ("dense fillPoly + encode", lambda p: dense_rle(p, 1080, 1920))):
            start = time.perf_counter()
            for hand in hands:
                encode(hand.polygons)
            timings[label] = time.perf_counter() - start
        ours, dense = timings["handdata polygons -> RLE"], timings["dense fillPoly + encode"]
        print(f"mask stage, {len(hands)} hands: handdata {1e3 * ours / len(hands):.2f} ms/hand, dense "
              f"{1e3 * dense / len(hands):.2f} ms/hand: {dense / ours:.1f}x faster")
        convert("visor", root, Path(tmp) / "warm-up", workers=args.workers)  # the first run pays one-off start-up
        for form in ("zip", "folder"):
            if form == "zip":
                (root / SPARSE / "rgb_frames" / "train" / "P01" / "P01_01").rename(root / "hidden")
            else:
                (root / "hidden").rename(root / SPARSE / "rgb_frames" / "train" / "P01" / "P01_01")
            summary = convert("visor", root, Path(tmp) / f"out_{form}", workers=args.workers)
            frames = summary.manifest.counts.frames
            print(f"convert from the {form}: {frames} frames of 1920x1080 in {summary.seconds['total']:.2f} s: "
                  f"{frames / summary.seconds['total']:.0f} frames/s ({frames / summary.seconds['conversion']:.0f} "
                  f"frames/s in the conversion phase, one unit: one worker)")


if __name__ == "__main__":
    main()
