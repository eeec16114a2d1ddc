"""Writes a small HInt tree in its release layout: `{SPLIT}_{source}_img/` (and `{VAL,TEST}_ego4d_seq/`) folders of
JPEG + JSON pairs (formats/hot3d_hint.md §2; ddshan/hint README.md:25-39).

Each JSON is a list of one hand {"keypoints": 21 x [x, y] (OpenPose order, image px), "occlusion": 21 of 0 | 1,
"bbox": [[x1, y1, x2, y2]]}; the image shows that hand's skeleton. Names follow each source's form (the converter's
docstring). Frames shared with training sources are planted on purpose, so that overlap has something to find:
- EPIC: with `visor=` (a VISOR sample's root), the first `shared` frames of its train split become HInt EPIC images, bytes and all, named
  `EK_<index>_<video>_frame_<number>_<side>.jpg`; the other EPIC images are of a video VISOR does not have;
- Ego4D: with `ego4d=` (an Ego4D sample's root, whose ego4d.json lists one clip per video), images named after its clips at
  clip frames whose canonical frames are ones a 1-second sampling of the video picks (video frame = CLIP_START +
  clip frame), drawn as that video frame; `ego4d_names=` (e.g. the real ego4d_frame_names.json) names the Ego4D
  images instead (their clips are in no sample metadata).
One EPIC frame has both hands (two images), and one Ego4D hand is annotated twice under two action ids, as in HInt.
"""

from __future__ import annotations

import json
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core.joints import OPENPOSE21_TO_MANO21

SIZE = (320, 240)  # (w, h) of the synthetic images (HInt's are the sources' frames)
FINGER_BASE = (0.30, 0.45, 0.45, 0.42, 0.38)  # distance of each finger's first joint from the wrist (hand units)
EDGES = [(0, 1 + 4 * f) for f in range(5)] + [(1 + 4 * f + k, 2 + 4 * f + k) for f in range(5) for k in range(3)]


@dataclass
class HIntSample:
    root: Path
    annotations: dict[str, dict] = field(default_factory=dict)  # "<folder>/<name>.jpg" -> its hand (and side)
    shared_visor: list[str] = field(default_factory=list)  # VISOR frame names that are HInt EPIC images
    shared_ego4d: list[tuple[str, int]] = field(default_factory=list)  # (video_uid, video frame) in HInt Ego4D


def hand_keypoints(rng: np.random.Generator, size: tuple[int, int] = SIZE) -> np.ndarray:
    """A plausible open hand, 21 x (x, y) in the OpenPose order (wrist, then each finger base to tip), in px."""
    w, h = size
    wrist = np.array([rng.uniform(0.3, 0.7) * w, rng.uniform(0.55, 0.8) * h])
    scale = rng.uniform(0.25, 0.4) * h
    heading = rng.uniform(-0.5, 0.5) - np.pi / 2
    points = [wrist]
    for finger in range(5):
        angle = heading + (finger - 2) * 0.35
        direction = np.array([np.cos(angle), np.sin(angle)])
        for k in range(4):
            points.append(wrist + direction * scale * (FINGER_BASE[finger] + 0.17 * k * (0.8 if finger == 0 else 1)))
    return np.array(points)


def _draw(keypoints: np.ndarray, background: np.ndarray | None = None) -> bytes:
    image = background.copy() if background is not None else np.full((SIZE[1], SIZE[0], 3), 90, np.uint8)
    for a, b in EDGES:
        cv2.line(image, tuple(np.round(keypoints[a]).astype(int)), tuple(np.round(keypoints[b]).astype(int)),
                 (200, 220, 240), 2)
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def _write(sample: HIntSample, folder: str, name: str, side: str, rng: np.random.Generator,
           image: bytes | None = None, keypoints: np.ndarray | None = None) -> None:
    keypoints = hand_keypoints(rng) if keypoints is None else keypoints
    occlusion = (rng.random(21) < 0.3).astype(int)
    pad = 4.0
    box = [float(keypoints[:, 0].min() - pad), float(keypoints[:, 1].min() - pad),
           float(keypoints[:, 0].max() + pad), float(keypoints[:, 1].max() + pad)]
    path = sample.root / folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(image if image is not None else _draw(keypoints))
    hand = {"keypoints": np.round(keypoints, 2).tolist(), "occlusion": occlusion.tolist(), "bbox": [box]}
    path.with_suffix(".json").write_text(json.dumps([hand]))
    sample.annotations[f"{folder}/{name}"] = {**hand, "side": side,
                                              "mano21": np.round(keypoints, 2)[OPENPOSE21_TO_MANO21]}


def write_hint_sample(root: str | Path, *, seed: int = 0, visor: str | Path | None = None,
                      ego4d: str | Path | None = None, shared: int = 2, ego4d_names: dict[str, list[str]] | None = None,
                      per_folder: int = 3) -> HIntSample:
    """`visor` and `ego4d`: the roots of a VISOR and an Ego4D sample tree, whose frames are planted."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    sample = HIntSample(root)
    # EPIC: VISOR's frames (shared), then frames of a video VISOR does not have
    visor_frames = _visor_frames(Path(visor))[:shared] if visor is not None else []
    for index, name in enumerate(visor_frames):
        data = _visor_bytes(Path(visor), name)
        _write(sample, "TEST_epick_img", f"EK_{index:04d}_{name[:-4]}_r.jpg", "right", rng, image=data)
        sample.shared_visor.append(name)
    for split in ("TEST", "TRAIN", "VAL"):
        for k in range(per_folder):
            frame_name = f"P30_05_frame_{1000 + 50 * k:010d}"
            sides = ("l", "r") if k == 0 and split == "TEST" else ("rl"[k % 2],)
            for s in sides:  # k == 0 in TEST: both hands of one frame, two images
                _write(sample, f"{split}_epick_img", f"EK_{100 + k:04d}_{frame_name}_{s}.jpg",
                       {"l": "left", "r": "right"}[s], rng)
        for k in range(per_folder):
            youtube = "".join(rng.choice(list("abcdefghijkLMNOPQ0123456789_-"), 11))
            _write(sample, f"{split}_newdays_img", f"ND_{youtube}_frame{3001 + 600 * k:06d}_{'lr'[k % 2]}.jpg",
                   "left" if k % 2 == 0 else "right", rng)
    # Ego4D: the sample's clips at frames a 1 s sampling of the canonical video picks, or the names given
    if ego4d_names is not None:
        for folder, names in ego4d_names.items():
            for name in names:
                _write(sample, folder, name, "left" if name[-5] == "l" else "right", rng)
    elif ego4d is not None:
        from handdata.samples.ego4d import CLIP_START, FPS, frame_image

        metadata = json.loads((Path(ego4d) / "ego4d.json").read_text())
        for c, clip in enumerate(metadata["clips"]):
            video = next(v for v in metadata["videos"] if v["video_uid"] == clip["video_uid"])
            meta = video["video_metadata"]
            size = (meta["display_resolution_width"], meta["display_resolution_height"])
            if size != SIZE or clip["video_end_frame"] <= int(FPS) * 3:
                continue
            for k, video_frame in enumerate((2 * int(FPS), 3 * int(FPS))):  # sampled at 1 s (and not redacted)
                clip_frame = video_frame - CLIP_START
                action = str(uuid.UUID(int=(seed << 64) + 7000 + 10 * c + k, version=4))
                frame_type = ("pre_45", "pnr_frame")[k]
                image = cv2.imencode(".jpg", frame_image(video_frame, size), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                keypoints = hand_keypoints(rng)
                _write(sample, "TEST_ego4d_img", f"{clip['clip_uid']}_{action}_{clip_frame}_{frame_type}_r.jpg",
                       "right", rng, image=image, keypoints=keypoints)
                if k == 0:  # the same hand again under another action id (HInt has such pairs)
                    other = str(uuid.UUID(int=(seed << 64) + 9000 + c, version=4))
                    _write(sample, "TEST_ego4d_img", f"{clip['clip_uid']}_{other}_{clip_frame}_pre_15_r.jpg",
                           "right", rng, image=image, keypoints=keypoints)
                sample.shared_ego4d.append((clip["video_uid"], video_frame))
            seq_frame = 40 - CLIP_START  # a _seq image at a frame the 1 s sampling does not pick
            action = str(uuid.UUID(int=(seed << 64) + 8000 + c, version=4))
            _write(sample, "TEST_ego4d_seq", f"{clip['clip_uid']}_{action}_{seq_frame}_pre_30_l.jpg", "left", rng)
    return sample


def _visor_frames(root: Path) -> list[str]:
    """The annotated frame names of a VISOR sample's train split, from its annotation files."""
    names = []
    for path in sorted((root / "GroundTruth-SparseAnnotations" / "annotations" / "train").glob("*.json")):
        names += sorted(r["image"]["name"] for r in json.loads(path.read_text())["video_annotations"])
    return names


def _visor_bytes(root: Path, name: str) -> bytes:
    """A VISOR sample frame's JPEG bytes, from the extracted folder or its zip."""
    import zipfile

    video = name.split("_frame_")[0]
    for split in ("train", "val"):
        folder = root / "GroundTruth-SparseAnnotations" / "rgb_frames" / split / video.split("_")[0] / video
        if (folder / name).is_file():
            return (folder / name).read_bytes()
        if folder.with_suffix(".zip").is_file():
            with zipfile.ZipFile(folder.with_suffix(".zip")) as zf:
                if name in zf.namelist():
                    return zf.read(name)
    raise FileNotFoundError(f"{name} is not in the VISOR sample at {root}")
