"""Writes a tiny Ego4D tree in the CLI's layout (`v2/`): ego4d.json and small real mp4 videos.

Layout (formats/visor_hands23_ego4d.md §3.1-3.2): ego4d.json {date, version, videos[] {video_uid, scenarios,
video_metadata {fps, num_frames, display_resolution_width/height, ...}, redacted_intervals, ...}} and
full_scale/<video_uid>.mp4 (+ full_scale/manifest.csv). Videos are written with cv2.VideoWriter (mp4v); every
frame shows its own index, so a frame decoded from the wrong position is told apart. The set covers several
scenarios (one with the curly apostrophe of "BBQ’ing/picnics"), resolutions, a redacted interval, a video
shorter than its metadata, and metadata whose resolution disagrees with the video.
"""

from __future__ import annotations

import csv
import json
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

FPS = 30.0
VIDEOS = [  # (scenarios, (w, h) written, frames written, frames in the metadata, metadata (w, h), redacted (sec))
    (["Cooking", "Cleaning / laundry"], (320, 240), 120, 120, (320, 240), [(1.0, 1.5)]),
    (["BBQ’ing/picnics", "Eating"], (256, 144), 90, 90, (256, 144), []),
    (["Car mechanic"], (320, 240), 60, 60, (320, 240), []),
    (["Making coffee"], (240, 180), 60, 90, (1920, 1080), []),  # short, and metadata from another device
]


@dataclass
class Ego4DSample:
    root: Path
    videos: list[dict] = field(default_factory=list)  # the ego4d.json video entries
    frames: dict[str, int] = field(default_factory=dict)  # video_uid -> frames actually written


def frame_image(index: int, size: tuple[int, int]) -> np.ndarray:
    """Frame `index` of a sample video: a moving gradient with the index written on it."""
    w, h = size
    x = np.linspace(0, 1, w)[None, :]
    y = np.linspace(0, 1, h)[:, None]
    phase = index / 15.0
    image = np.stack([120 + 80 * np.sin(6 * x + phase) + 0 * y, 110 + 60 * np.cos(5 * y + phase) + 0 * x,
                      100 + 50 * np.sin(4 * (x + y) - phase)], -1)
    image = np.clip(image, 0, 255).astype(np.uint8)
    cv2.putText(image, str(index), (w // 8, h // 2), cv2.FONT_HERSHEY_SIMPLEX, h / 120, (255, 255, 255), 2)
    return image


def write_video(path: Path, size: tuple[int, int], frames: int, fps: float = FPS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise RuntimeError("OpenCV cannot write mp4v video here")
    for i in range(frames):
        writer.write(frame_image(i, size))
    writer.release()


def write_ego4d_sample(root: str | Path, seed: int = 0) -> Ego4DSample:
    root = Path(root)
    sample = Ego4DSample(root)
    manifest = []
    for i, (scenarios, size, written, listed, meta_size, redacted) in enumerate(VIDEOS):
        uid = str(uuid.UUID(int=(seed << 64) + i + 1, version=4))
        write_video(root / "full_scale" / f"{uid}.mp4", size, written)
        sample.frames[uid] = written
        duration = listed / FPS
        sample.videos.append({
            "video_uid": uid, "duration_sec": duration, "scenarios": scenarios, "video_source": "handdata",
            "device": "GoPro Hero Black 7", "split_em": None, "split_av": None, "split_fho": "train",
            "video_metadata": {"fps": FPS, "num_frames": listed, "video_codec": "mpeg4",
                               "display_resolution_width": meta_size[0], "display_resolution_height": meta_size[1],
                               "sample_resolution_width": meta_size[0], "sample_resolution_height": meta_size[1],
                               "mp4_duration_sec": duration, "video_start_sec": 0.0, "video_duration_sec": duration},
            "has_redacted_regions": bool(redacted),
            "redacted_intervals": [{"start_sec": a, "end_sec": b, "start_frame": int(a * FPS), "end_frame": int(b * FPS)}
                                   for a, b in redacted],
        })
        manifest.append({"video_uid": uid, "path": f"full_scale/{uid}.mp4", "duration_sec": duration,
                         "scenarios": str(scenarios), "canonical_fps": FPS, "canonical_num_frames": listed,
                         "canonical_display_width": meta_size[0], "canonical_display_height": meta_size[1]})
    (root / "ego4d.json").write_text(json.dumps({"date": "2026-01-01", "version": "v2", "description": "handdata sample",
                                                 "videos": sample.videos, "clips": [], "concurrent_video_sets": [],
                                                 "physical_settings": []}, ensure_ascii=False))
    with open(root / "full_scale" / "manifest.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(manifest[0]))
        writer.writeheader()
        writer.writerows(manifest)
    return sample
