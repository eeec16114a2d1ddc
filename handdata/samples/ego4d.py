"""Writes a tiny Ego4D tree in the CLI's layout (`v2/`): ego4d.json and small real mp4 videos.

Layout (formats/visor_hands23_ego4d.md §3.1-3.2): ego4d.json {date, version, videos[] {video_uid, scenarios,
video_metadata {fps, num_frames, display_resolution_width/height, ...}, redacted_intervals, ...}} and
full_scale/<video_uid>.mp4 (+ full_scale/manifest.csv); clips[] {clip_uid, video_uid, video_start_frame,
video_end_frame, ...}, one clip per video (what HInt's Ego4D names refer to). Videos are written with
cv2.VideoWriter (mp4v); every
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

from handdata.core.extras import require

FPS = 30.0
CLIP_START = 15  # each video's clip starts at this canonical frame (clip frame c is video frame CLIP_START + c)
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
    clips: list[dict] = field(default_factory=list)  # the ego4d.json clip entries (one per video, from CLIP_START)


BARCODE_BITS = 12  # frames up to 4095 carry their index as a row of black/white bars (survives VP9 at CRF 30)


def frame_image(index: int, size: tuple[int, int]) -> np.ndarray:
    """Frame `index` of a sample video: a moving gradient with the index written on it, and as a barcode."""
    w, h = size
    x = np.linspace(0, 1, w)[None, :]
    y = np.linspace(0, 1, h)[:, None]
    phase = index / 15.0
    image = np.stack([120 + 80 * np.sin(6 * x + phase) + 0 * y, 110 + 60 * np.cos(5 * y + phase) + 0 * x,
                      100 + 50 * np.sin(4 * (x + y) - phase)], -1)
    image = np.clip(image, 0, 255).astype(np.uint8)
    cv2.putText(image, str(index), (w // 8, h // 2), cv2.FONT_HERSHEY_SIMPLEX, h / 120, (255, 255, 255), 2)
    bar = w // BARCODE_BITS
    for bit in range(BARCODE_BITS):
        image[-h // 6 :, bit * bar : (bit + 1) * bar] = 235 if index >> bit & 1 else 20
    return image


def read_barcode(image: np.ndarray) -> int:
    """The index a sample frame (BGR or RGB) carries in its barcode."""
    h, w = image.shape[:2]
    bar = w // BARCODE_BITS
    strip = image[-h // 12 :].mean(axis=(0, 2))
    return sum(1 << bit for bit in range(BARCODE_BITS) if strip[bit * bar + bar // 4 : (bit + 1) * bar - bar // 4].mean() > 128)


CODECS = ("mp4v", "vp9", "h264")


def write_video(path: Path, size: tuple[int, int], frames: int, fps: float = FPS, codec: str = "mp4v") -> None:
    """mp4v through OpenCV (no extra needed); vp9 and h264 through PyAV (the dev extra) as the canonical Ego4D
    videos are built: VP9 with key frames 240 apart and hidden alt-ref frames; H.264 with B-frames, and a
    first frame at a non-zero time (pts 1024 of 1/15360 s, as Ego4D's time base)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if codec == "mp4v":
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        if not writer.isOpened():
            raise RuntimeError("OpenCV cannot write mp4v video here")
        for i in range(frames):
            writer.write(frame_image(i, size))
        writer.release()
        return
    import fractions

    av = require("av", f"a {codec} sample video")

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libvpx-vp9" if codec == "vp9" else "libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        stream.time_base = fractions.Fraction(1, 15360)
        if codec == "vp9":
            stream.codec_context.options = {"g": "240", "auto-alt-ref": "1", "lag-in-frames": "25", "crf": "30",
                                            "b": "0", "deadline": "realtime", "cpu-used": "8"}
        else:
            stream.codec_context.options = {"g": "240", "bf": "3", "preset": "ultrafast", "crf": "23"}
        step, start = int(15360 / fps), 1024 if codec == "h264" else 0
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(cv2.cvtColor(frame_image(i, size), cv2.COLOR_BGR2RGB), format="rgb24")
            frame.pts, frame.time_base = start + i * step, stream.time_base
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_ego4d_sample(root: str | Path, seed: int = 0, codec: str = "mp4v", videos: list | None = None) -> Ego4DSample:
    root = Path(root)
    sample = Ego4DSample(root)
    manifest = []
    for i, (scenarios, size, written, listed, meta_size, redacted) in enumerate(videos or VIDEOS):
        uid = str(uuid.UUID(int=(seed << 64) + i + 1, version=4))
        write_video(root / "full_scale" / f"{uid}.mp4", size, written, codec=codec)
        sample.frames[uid] = written
        duration = listed / FPS
        sample.videos.append({
            "video_uid": uid, "duration_sec": duration, "scenarios": scenarios, "video_source": "handdata",
            "device": "GoPro Hero Black 7", "split_em": None, "split_av": None, "split_fho": "train",
            "video_metadata": {"fps": FPS, "num_frames": listed, "video_codec": {"vp9": "vp9", "h264": "h264"}.get(codec, "mpeg4"),
                               "display_resolution_width": meta_size[0], "display_resolution_height": meta_size[1],
                               "sample_resolution_width": meta_size[0], "sample_resolution_height": meta_size[1],
                               "mp4_duration_sec": duration, "video_start_sec": 0.0, "video_duration_sec": duration},
            "has_redacted_regions": bool(redacted),
            "redacted_intervals": [{"start_sec": a, "end_sec": b, "start_frame": int(a * FPS), "end_frame": int(b * FPS)}
                                   for a, b in redacted],
        })
        clip_uid = str(uuid.UUID(int=(seed << 64) + (1 << 32) + i + 1, version=4))
        sample.clips.append({"clip_uid": clip_uid, "video_uid": uid, "video_start_sec": CLIP_START / FPS,
                             "video_end_sec": written / FPS, "video_start_frame": CLIP_START,
                             "video_end_frame": written, "clip_metadata": {"fps": FPS, "num_frames": written - CLIP_START}})
        manifest.append({"video_uid": uid, "path": f"full_scale/{uid}.mp4", "duration_sec": duration,
                         "scenarios": str(scenarios), "canonical_fps": FPS, "canonical_num_frames": listed,
                         "canonical_display_width": meta_size[0], "canonical_display_height": meta_size[1]})
    (root / "ego4d.json").write_text(json.dumps({"date": "2026-01-01", "version": "v2", "description": "handdata sample",
                                                 "videos": sample.videos, "clips": sample.clips, "concurrent_video_sets": [],
                                                 "physical_settings": []}, ensure_ascii=False))
    with open(root / "full_scale" / "manifest.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(manifest[0]))
        writer.writeheader()
        writer.writerows(manifest)
    return sample
