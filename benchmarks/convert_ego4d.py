"""Benchmark: decoding 200 frames spread over a generated 2-minute 1080p video, handdata's reader vs seeking.

The video (mp4v, 30 fps, 3600 frames of 1920x1080) is written once. handdata's FrameReader reads through short
gaps (grab() without colour conversion) and seeks across long ones; the baseline seeks to every frame
(CAP_PROP_POS_FRAMES, then read()), as a naive loader does. Both run in this process on the same frames and are
checked to return the same pixels; then the whole conversion (decode + JPEG q95 + shards) is timed.
Run: python benchmarks/convert_ego4d.py [--frames 200] [--seconds 120]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import uuid
from pathlib import Path

import cv2
import numpy as np

from handdata.converters.ego4d import FrameReader, Options
from handdata.converters import convert


def write_video(path: Path, seconds: int, size=(1920, 1080), fps=30.0) -> int:
    w, h = size
    base = np.zeros((h, w + 400, 3), np.uint8)
    base[..., 0] = np.linspace(30, 220, w + 400, dtype=np.uint8)[None, :]
    base[..., 1] = np.linspace(200, 40, h, dtype=np.uint8)[:, None]
    base[..., 2] = (np.add.outer(np.arange(h), np.arange(w + 400)) % 255).astype(np.uint8)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    frames = int(seconds * fps)
    for i in range(frames):
        offset = (i * 3) % 400
        image = np.ascontiguousarray(base[:, offset : offset + w])
        cv2.putText(image, str(i), (200, 540), cv2.FONT_HERSHEY_SIMPLEX, 8, (255, 255, 255), 12)
        writer.write(image)
    writer.release()
    return frames


def seek_each(path: Path, wanted: list[int]) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    out = []
    for frame in wanted:
        capture.set(cv2.CAP_PROP_POS_FRAMES, frame)
        out.append(capture.read()[1])
    capture.release()
    return out


def read_handdata(path: Path, wanted: list[int]) -> list[np.ndarray]:
    reader = FrameReader(path)
    out = [reader.read(f) for f in wanted]
    reader.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--seconds", type=int, default=120)
    args = parser.parse_args()
    run(args)


def run(args) -> None:
    with tempfile.TemporaryDirectory(prefix="handdata-bench-ego4d-") as tmp:
        root = Path(tmp) / "v2"
        uid = str(uuid.UUID(int=7, version=4))
        path = root / "full_scale" / f"{uid}.mp4"
        path.parent.mkdir(parents=True)
        t = time.perf_counter()
        total = write_video(path, args.seconds)
        print(f"wrote a {args.seconds} s 1080p video ({total} frames, {path.stat().st_size / 1e6:.0f} MB) "
              f"in {time.perf_counter() - t:.0f} s")
        wanted = np.linspace(0, total - 1, args.frames).round().astype(int).tolist()
        timings, results = {}, {}
        for label, read in (("seek per frame (baseline)", seek_each), ("handdata FrameReader", read_handdata)):
            start = time.perf_counter()
            results[label] = read(path, wanted)
            timings[label] = time.perf_counter() - start
        same = all(np.array_equal(a, b) for a, b in zip(*results.values()))
        base, ours = timings["seek per frame (baseline)"], timings["handdata FrameReader"]
        print(f"decode {args.frames} frames spread over {args.seconds} s: seek per frame "
              f"{args.frames / base:.1f} frames/s, handdata {args.frames / ours:.1f} frames/s: {base / ours:.2f}x; "
              f"same pixels: {same}")
        (root / "ego4d.json").write_text(json.dumps({"videos": [{"video_uid": uid, "scenarios": ["Cooking"],
                                          "video_metadata": {"fps": 30.0, "num_frames": total,
                                                             "display_resolution_width": 1920,
                                                             "display_resolution_height": 1080}}]}))
        csv_path = Path(tmp) / "frames.csv"
        csv_path.write_text("".join(f"{uid},{f}\n" for f in wanted))
        summary = convert("ego4d", root, Path(tmp) / "out", Options(frames=csv_path), workers=1)
        frames = summary.manifest.counts.frames
        print(f"convert (decode + JPEG q95 + shards): {frames} frames in {summary.seconds['total']:.2f} s "
              f"({frames / summary.seconds['total']:.1f} frames/s)")


if __name__ == "__main__":
    main()
