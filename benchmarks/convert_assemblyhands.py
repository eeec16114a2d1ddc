"""Benchmark: memory and speed of `handdata convert assemblyhands` on generated splits of realistic shape.

The annotation files have the release's structure (COCO-like ego_data with 42 joint_valid and two boxes per
image; joint_3d and ego_calib keyed by sequence and %06d frame, 4 cameras per headset, frames stepping by 2);
images are hard links to a few 636x480 JPEGs, so the tree is cheap to write. For two sizes it prints the JSON
sizes, the peak RSS of a plain `json.load` of the three files (the baseline: what a loader that reads them whole
holds), the peak RSS of the conversion's main process and of its largest worker, and frames/s.
Run: python benchmarks/convert_assemblyhands.py [--sequences 4 12] [--frames 1500]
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

CAMERAS = ["HMC_21176875", "HMC_21176623", "HMC_21110305", "HMC_21179183"]


def write_split(root: Path, sequences: int, frames: int) -> dict[str, int]:
    rng = np.random.default_rng(0)
    templates = []
    for i in range(4):
        path = root / f"template_{i}.jpg"
        path.parent.mkdir(parents=True, exist_ok=True)
        texture = cv2.GaussianBlur(rng.normal(0, 40, (480, 636)), (0, 0), 3) + rng.normal(0, 4, (480, 636))
        cv2.imwrite(str(path), np.clip(texture + np.linspace(60, 160, 636)[None, :], 0, 255).astype(np.uint8))
        templates.append(path)
    images, annotations, joints, calib = [], [], {}, {}
    image_id = 0
    for s in range(sequences):
        seq = f"nusar-2021_action_both_90{s:02d}-c00a_90{s:02d}_user_id_2021-02-01_1000{s:02d}"
        joints[seq], calib[seq] = {}, {"intrinsics": {c + "_mono10bit": [[133.7, 0, 321.2], [0, 133.9, 237.8], [0, 0, 1]]
                                                      for c in CAMERAS}, "extrinsics": {}}
        for f in range(frames):
            key = f"{2 * f:06d}"
            world = rng.normal([0, 0, 450], 60, (42, 3)).round(3)
            joints[seq][key] = {"world_coord": world.tolist(), "joint_valid": [[1]] * 42}
            calib[seq]["extrinsics"][key] = {c + "_mono10bit": np.hstack([np.eye(3), rng.normal(0, 5, (3, 1))]).round(6).tolist()
                                             for c in CAMERAS}
            for c, cam in enumerate(CAMERAS):
                image_id += 1
                name = f"ego_images_rectified/train/{seq}/{cam}_mono10bit/{key}.jpg"
                path = root / "images" / name
                path.parent.mkdir(parents=True, exist_ok=True)
                os.link(templates[c], path)
                images.append({"id": image_id, "file_name": name, "width": 636, "height": 480, "seq_name": seq,
                               "camera": cam, "frame_idx": 2 * f})
                annotations.append({"id": image_id, "image_id": image_id, "joint_valid": [1] * 42,
                                    "bbox": {"right": [100.5, 120.25, 220.0, 260.75], "left": None if f % 7 == 0 else
                                             [300.5, 110.0, 420.25, 250.5]}})
    return write_annotations(root / "annotations" / "train", {
        "ego_data": {"images": images, "annotations": annotations}, "joint_3d": {"annotations": joints},
        "ego_calib": {"calibration": calib}}, "assemblyhands_train_{kind}_v1-1.json")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=int, nargs="+", default=[4, 12])
    parser.add_argument("--frames", type=int, default=1500, help="annotated frames per sequence (x4 cameras)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="handdata-bench-ah-") as tmp:
        for sequences in args.sequences:
            root = Path(tmp) / f"ah_{sequences}"
            t = time.perf_counter()
            sizes = write_split(root, sequences, args.frames)
            print(f"[{sequences} sequences] wrote the split in {time.perf_counter() - t:.1f} s: "
                  + ", ".join(f"{k} {v / 1e6:.0f} MB" for k, v in sizes.items()))
            row = measure("assemblyhands", root, Path(tmp) / f"out_{sequences}", args.workers, sizes)
            image_mb = sum(p.stat().st_size for p in root.glob("template_*.jpg")) / 4 * row["images"] / 1e6
            row["image_mb_per_s"] = image_mb / row["seconds"]
            rows.append(row)
            print(f"[{sequences} sequences] {row['images']} images: {row['seconds']:.1f} s ({row['frames_per_s']:.0f} frames/s, "
                  f"{row['image_mb_per_s']:.0f} MB/s of JPEG) "
                  f"| peak RSS: json.load baseline {row['json_load_mb']:.0f} MB, convert main {row['main_mb']:.0f} MB "
                  f"({row['main_mb'] / row['json_load_mb']:.2f} of baseline), worker {row['worker_mb']:.0f} MB")
    print_summary(rows, args.workers)


if __name__ == "__main__":
    main()
