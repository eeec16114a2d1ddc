"""Benchmark: memory and speed of `handdata convert interhand` on generated splits of the release's shape.

The four annotation files have InterHand2.6M v1.0's structure (data.json: COCO images and annotations with
joint_valid nested (42, 1); camera.json per capture and camera; joint_3d.json and MANO_NeuralAnnot.json per capture
and frame), 40 cameras per capture as the release's rigs have dozens; images are hard links to a few 334x512 JPEGs,
so the tree is cheap to write. For each size it prints the JSON sizes, the peak RSS of a plain `json.load` of the
four files (the floor any loader reading them whole pays; the official dataset.py does that), the peak RSS of the
conversion's main process and of its largest worker, and frames/s.
Run: python benchmarks/convert_interhand.py [--images 20000 80000] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from json_annotations import measure, print_summary, write_annotations  # noqa: E402

CAMERAS = [f"4000{c:02d}" for c in range(40)]
SEQUENCES = 10  # per capture
FRAMES = 25  # per sequence


def write_split(root: Path, images: int) -> dict[str, int]:
    rng = np.random.default_rng(0)
    templates = []
    for i in range(4):
        path = root / f"template_{i}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        texture = cv2.GaussianBlur(rng.normal(0, 40, (512, 334, 3)), (0, 0), 3) + 90
        cv2.imwrite(str(path), np.clip(texture, 0, 255).astype(np.uint8))
        templates.append(path)
    per_capture = SEQUENCES * FRAMES * len(CAMERAS)
    data = {"images": [], "annotations": []}
    cameras, joints, mano = {}, {}, {}
    image_id = 0
    for capture in range(-(-images // per_capture)):
        c = str(capture)
        cameras[c] = {"campos": {}, "camrot": {}, "focal": {}, "princpt": {}}
        for cam in CAMERAS:
            cameras[c]["campos"][cam] = rng.normal(0, 500, 3).round(4).tolist()
            cameras[c]["camrot"][cam] = np.eye(3).round(6).tolist()
            cameras[c]["focal"][cam] = [1260.5, 1261.25]
            cameras[c]["princpt"][cam] = [167.5, 256.25]
        joints[c], mano[c] = {}, {}
        for s in range(SEQUENCES):
            seq = f"{s:04d}_dh_sequence"
            for f in range(FRAMES):
                frame = 1000 * s + 3 * f
                joints[c][str(frame)] = {"world_coord": rng.normal([0, 0, 1000], 60, (42, 3)).round(4).tolist(),
                                         "joint_valid": [[True]] * 42, "hand_type": "interacting",
                                         "hand_type_valid": True}
                mano[c][str(frame)] = {side: {"pose": rng.normal(0, 0.3, 48).round(5).tolist(),
                                              "shape": rng.normal(0, 0.5, 10).round(5).tolist(),
                                              "trans": rng.normal(0, 0.1, 3).round(5).tolist()} for side in ("right", "left")}
                for k, cam in enumerate(CAMERAS):
                    image_id += 1
                    if image_id > images:
                        break
                    name = f"Capture{capture}/{seq}/cam{cam}/image{frame}.jpg"
                    path = root / "images" / "train" / name
                    path.parent.mkdir(parents=True, exist_ok=True)
                    os.link(templates[k % 4], path)
                    data["images"].append({"id": image_id, "file_name": name, "width": 334, "height": 512,
                                           "capture": capture, "subject": capture, "seq_name": seq, "camera": cam,
                                           "frame_idx": frame})
                    data["annotations"].append({"id": image_id, "image_id": image_id, "bbox": [40.5, 80.25, 200.0, 190.75],
                                                "joint_valid": [[1]] * 42, "hand_type": "interacting",
                                                "hand_type_valid": 1})
    return write_annotations(root / "annotations" / "train", {
        "data": data, "camera": cameras, "joint_3d": joints, "MANO_NeuralAnnot": mano}, "InterHand2.6M_train_{kind}.json")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, nargs="+", default=[20000, 80000])
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="handdata-bench-ih-") as tmp:
        for images in args.images:
            root = Path(tmp) / f"ih_{images}"
            t = time.perf_counter()
            sizes = write_split(root, images)
            print(f"[{images} images] wrote the split in {time.perf_counter() - t:.1f} s: "
                  + ", ".join(f"{k} {v / 1e6:.0f} MB" for k, v in sizes.items()))
            row = measure("interhand", root, Path(tmp) / f"out_{images}", args.workers, sizes)
            rows.append(row)
            print(f"[{images} images] {row['seconds']:.1f} s ({row['frames_per_s']:.0f} frames/s) | peak RSS: json.load "
                  f"{row['json_load_mb']:.0f} MB, convert main {row['main_mb']:.0f} MB, worker {row['worker_mb']:.0f} MB")
    print_summary(rows, args.workers)


if __name__ == "__main__":
    main()
