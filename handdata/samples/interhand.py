"""Writes a tiny InterHand2.6M v1.0 tree in the release's layout, for tests and the demo.

Layout (formats/next_datasets.md §5; facebookresearch/InterHand2.6M@5d0e456 data/InterHand2.6M/dataset.py:38-76):
  annotations/skeleton.txt                                 `name id parent` lines, r_thumb4 ... l_wrist (load_skeleton)
  annotations/{split}/InterHand2.6M_{split}_data.json      COCO: images[] {id, file_name, width, height, capture,
                                                           subject, seq_name, camera, frame_idx}, annotations[] {id,
                                                           image_id, bbox [x, y, w, h], joint_valid (42, 1),
                                                           hand_type, hand_type_valid}
  annotations/{split}/InterHand2.6M_{split}_camera.json    {capture: {campos, camrot, focal, princpt: {camera: ...}}}
  annotations/{split}/InterHand2.6M_{split}_joint_3d.json  {capture: {frame_idx: {world_coord (42, 3) mm,
                                                           joint_valid (42, 1) bools, hand_type, hand_type_valid}}}
  annotations/{split}/InterHand2.6M_{split}_MANO_NeuralAnnot.json  {capture: {frame_idx: {right, left: {pose 48,
                                                           shape 10, trans 3 (world, m)} | null}}}
  images/{split}/Capture<c>/<seq_name>/cam<camera>/image<frame_idx>.jpg
The value forms follow the release as mmpose's excerpt of it shows them (open-mmlab/mmpose tests/data/
interhand2.6m): capture an int, camera a string, joint_valid nested (42, 1) (ints in data, bools in joint_3d),
hand_type_valid 1 / true, an unannotated joint's world_coord the placeholder [1, 1, 1] mm, portrait 334x512 images,
no `categories` in the data file (pycocotools' index then needs no category_id).

Pitfalls planted (recorded in the returned sample): an interacting frame whose left wrist is not valid (the loader
then drops the whole left hand), a hand with three joints not valid, hand_type_valid 0 on one image, joint_3d's own
validity differing from data's on one frame, a frame the MANO file lacks, an image without an annotation, a camera
whose JPEGs are stored transposed against the JSON's width and height (InterHand2.6M#157), a grey camera (cam41*).
All numbers are float32 values, as in the release; the images show the projected skeletons.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import linalg
from handdata.samples.assemblyhands import draw_two_hands, skeleton_text, two_hands_mm

PORTRAIT = (334, 512)  # (w, h) of most InterHand2.6M cameras
PLACEHOLDER = 1.0  # world_coord of a joint the release does not annotate, mm
# capture -> (subject, {camera: (grey, transposed)}, {seq_name: (hand_type, first frame_idx)})
CAPTURES = {
    3: (3, {"400026": (False, False), "410053": (True, False)},
        {"0266_dh_pray": ("interacting", 44669), "ROM03_RT_No_Occlusion": ("right", 20006)}),
    7: (6, {"400012": (False, True), "400030": (False, False)},
        {"0115_rocker_backside": ("left", 29590), "0390_dh_touchROM": ("interacting", 69148)}),
}


@dataclass
class InterHandSample:
    root: Path
    split: str
    data: dict = field(default_factory=dict)
    camera: dict = field(default_factory=dict)
    joint_3d: dict = field(default_factory=dict)
    mano: dict = field(default_factory=dict)
    left_root_invalid: tuple[int, int] = (0, 0)  # (capture, frame_idx): interacting, left wrist not valid
    partial: tuple[int, int, list] = (0, 0, [])  # (capture, frame_idx, joints of 42 not valid)
    type_not_valid: list = field(default_factory=list)  # image ids with hand_type_valid 0
    joint_3d_disagrees: tuple[int, int, list] = (0, 0, [])  # (capture, frame_idx, joints) invalid in joint_3d only
    no_mano: tuple[int, int] = (0, 0)  # (capture, frame_idx) missing from the MANO file
    no_annotation: int = 0  # image id without an annotation
    transposed: tuple[int, str] = (0, "")  # (capture, camera) whose JPEGs are h x w of the JSON's w x h


def _float32(values) -> list:
    """Numbers as the release stores them: float32 values (printed as the float64 of that float32)."""
    return np.asarray(values, dtype=np.float64).astype(np.float32).astype(np.float64).tolist()


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """camrot: the world -> camera rotation of a camera at `centre` looking at `target`, y down."""
    z = target - centre
    z = z / np.sqrt((z * z).sum())
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.sqrt((x * x).sum())
    return np.stack([x, np.cross(z, x), z])


def _world_hands(t: float) -> np.ndarray:
    """(42, 3) world joints in mm, InterHand2.6M order: right 0-20 then left 21-41, each tip -> wrist."""
    wobble = 12 * np.array([np.sin(t), np.cos(t), np.sin(2 * t)])
    return np.round(two_hands_mm(((50.0, 40.0, 1000.0), (-55.0, 45.0, 1010.0)), wobble), 3)


def _cameras(rng: np.random.Generator, cameras: dict) -> dict:
    """Per camera: campos (mm, world), camrot, focal, princpt, around the hands about 1 m away."""
    out = {"campos": {}, "camrot": {}, "focal": {}, "princpt": {}}
    target = np.array([0.0, 0.0, 1005.0])
    for k, camera in enumerate(cameras):
        angle = 0.35 * (k - 0.5) + rng.normal(0, 0.05)
        centre = target + 1000.0 * np.array([np.sin(angle), rng.normal(0, 0.05), -np.cos(angle)])
        w, h = PORTRAIT  # the stored JPEG's (a transposed camera's JSON says h x w)
        out["campos"][camera] = _float32(np.round(centre, 4))
        out["camrot"][camera] = _float32(np.round(_look_at(centre, target), 7))
        out["focal"][camera] = _float32(np.round(1260 + rng.uniform(0, 15, 2), 4))
        out["princpt"][camera] = _float32(np.round(np.array([w / 2, h / 2]) + rng.normal(0, 8, 2), 4))
    return out


def write_interhand_sample(root: str | Path, split: str = "train", frames_per_sequence: int = 3,
                           seed: int = 0) -> InterHandSample:
    root = Path(root)
    rng = np.random.default_rng(seed)
    sample = InterHandSample(root, split)
    images, annotations = [], []
    image_id = 1000 * (seed + 1)
    first = True
    for capture, (subject, cameras, sequences) in CAPTURES.items():
        cam = _cameras(rng, cameras)
        sample.camera[str(capture)] = cam
        joints3d, mano = {}, {}
        for seq_name, (hand_type, first_frame) in sequences.items():
            for f in range(frames_per_sequence):
                frame = first_frame + 3 * f
                world = _world_hands(0.4 * f + capture)
                valid = np.ones(42, dtype=int)
                valid[21:] = hand_type != "right"
                valid[:21] = hand_type != "left"
                if hand_type == "interacting" and capture == 3 and f == 1:
                    valid[41] = 0  # the left wrist: the official loader drops the whole left hand
                    sample.left_root_invalid = (capture, frame)
                if hand_type == "right" and f == 1:
                    valid[[0, 4, 9]] = 0  # thumb tip, index tip, middle PIP
                    sample.partial = (capture, frame, [0, 4, 9])
                world[valid == 0] = PLACEHOLDER
                valid_3d = valid.astype(bool)
                if hand_type == "interacting" and capture == 7 and f == 0:
                    valid_3d[[25, 26]] = False
                    sample.joint_3d_disagrees = (capture, frame, [25, 26])
                joints3d[str(frame)] = {"world_coord": _float32(world), "joint_valid": valid_3d[:, None].tolist(),
                                        "hand_type": hand_type, "hand_type_valid": True}
                if not (capture == 7 and seq_name == "0115_rocker_backside" and f == 2):
                    mano[str(frame)] = {side: (_mano(rng) if present else None) for side, present in
                                        (("right", hand_type != "left"), ("left", hand_type != "right"))}
                else:
                    sample.no_mano = (capture, frame)
                for camera, (grey, transposed) in cameras.items():
                    image_id += 1
                    file_name = f"Capture{capture}/{seq_name}/cam{camera}/image{frame}.jpg"
                    w, h = PORTRAIT
                    images.append({"id": image_id, "file_name": file_name, "width": h if transposed else w,
                                   "height": w if transposed else h, "capture": capture, "subject": subject,
                                   "seq_name": seq_name, "camera": camera, "frame_idx": frame})
                    uv = _project(world, cam, camera)
                    if transposed:
                        sample.transposed = (capture, camera)
                    if first:  # an image the data file lists without an annotation
                        sample.no_annotation, first = image_id, False
                    else:
                        shown = uv[valid > 0]
                        box = np.concatenate([shown.min(0) - 10, shown.max(0) - shown.min(0) + 20])
                        type_valid = 0 if (capture == 7 and seq_name == "0390_dh_touchROM" and f == 1) else 1
                        if not type_valid:
                            sample.type_not_valid.append(image_id)
                        annotations.append({"id": image_id, "image_id": image_id, "bbox": _float32(np.round(box, 3)),
                                            "joint_valid": valid[:, None].tolist(), "hand_type": hand_type,
                                            "hand_type_valid": type_valid})
                    _write_image(root / "images" / split / file_name, uv, valid, grey, (w, h))
        sample.joint_3d[str(capture)] = joints3d
        sample.mano[str(capture)] = mano
    sample.data = {"images": images, "annotations": annotations}  # no categories, as mmpose's excerpt
    folder = root / "annotations" / split
    folder.mkdir(parents=True, exist_ok=True)
    (root / "annotations" / "skeleton.txt").write_text(skeleton_text())
    for kind, value in (("data", sample.data), ("camera", sample.camera), ("joint_3d", sample.joint_3d),
                        ("MANO_NeuralAnnot", sample.mano)):
        (folder / f"InterHand2.6M_{split}_{kind}.json").write_text(json.dumps(value))
    return sample


def _mano(rng: np.random.Generator) -> dict:
    """NeuralAnnot MANO parameters: axis-angle pose 48 (world frame), shape 10, trans 3 (world, m)."""
    pose = np.concatenate([rng.normal(0, 0.8, 3), rng.normal(0, 0.2, 45)])
    return {"pose": _float32(np.round(pose, 5)), "shape": _float32(np.round(rng.normal(0, 0.5, 10), 5)),
            "trans": _float32(np.round(rng.normal([0.0, -0.03, 1.0], 0.05), 5))}


def _project(world_mm: np.ndarray, cam: dict, camera: str) -> np.ndarray:
    """(42, 2) pixels: X_cam = camrot (X_world - campos), then the pinhole with focal, princpt."""
    R, c = np.array(cam["camrot"][camera]), np.array(cam["campos"][camera])
    xc = linalg.transform(R, world_mm - c)  # written out: the boxes land in the data file
    return xc[:, :2] / xc[:, 2:] * np.array(cam["focal"][camera]) + np.array(cam["princpt"][camera])


def _write_image(path: Path, uv: np.ndarray, valid: np.ndarray, grey: bool, size: tuple[int, int]) -> None:
    w, h = size
    image = np.broadcast_to(np.linspace(50, 150, h, dtype=np.uint8)[:, None], (h, w)).copy()
    draw_two_hands(image, uv, 2, valid)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image if grey else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
