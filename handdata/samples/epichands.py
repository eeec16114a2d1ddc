"""Writes a tiny EpicHands: a VISOR val tree, WildHands' hands_5000.pkl for it, and Hands23 detections.

hands_5000.pkl as formats/arctic_and_wildhands.md §8.5 describes it: {image name: {"right": {"joints": 21 x (x, y)
in 1920x1080 px, AssemblyHands order, "joints_valid": 21 x {0, 1}, "bbox": (x0, y0, x1, y1)}, "left": ...}}.
Every hand is drawn on its frame (skin, bones) and outlined in the VISOR annotation around its joints. The set
holds known cases for the build's filter (a side the pickle leaves out, a hand with 2 valid joints, one with
exactly 3, one the detector misses) and, on hands the filter keeps, one planted error of each kind the audit
checks (`PLANTED`); every other hand is clean. Detections are named as the Hands23 dataset names VISOR frames
(EK_NNNN_<frame name>) for one video and by the frame name for the other.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import linalg
from handdata.converters.epichands import MIN_VISIBLE
from handdata.core.joints import ASSEMBLYHANDS21_NAMES, MANO21_NAMES, SKELETON_EDGES
from handdata.samples.arctic import canonical_hand
from handdata.samples.visor import SIZE, SPARSE, _entity

VIDEOS = ("P01_01", "P04_109")
PLANTED = ("outside_image", "outside_mask", "in_other_mask", "duplicate_joint", "collapsed_hand", "bone_length",
           "finger_order", "too_few_visible")
MANO = {name: i for i, name in enumerate(MANO21_NAMES)}


@dataclass
class EpicHandsSample:
    visor_root: Path
    keypoints: Path
    detections: Path
    planted: dict[tuple[str, str], str] = field(default_factory=dict)  # (frame name, side) -> audit code
    clean: set[tuple[str, str]] = field(default_factory=set)  # hands that pass every audit check
    expected_filter: dict[str, dict[str, int]] = field(default_factory=dict)  # side -> rule -> hands


def _hand_2d(side: str, centre: tuple[float, float], size: float, angle: float) -> np.ndarray:
    """(21, 2) mano21 pixel joints: the canonical hand seen from its palm side, rotated, scaled to `size` px."""
    hand = canonical_hand(side)[:, :2]
    hand = (hand - hand[0]) / np.ptp(hand, axis=0).max()
    c, s = np.cos(angle), np.sin(angle)
    return linalg.matmul(hand, np.array([[c, -s], [s, c]]).T) * size + np.asarray(centre)  # no BLAS: core/linalg.py


def _outline(joints: np.ndarray, margin: int = 24) -> list[list[float]]:
    """A VISOR-style polygon around the joints: their hull grown by `margin` px (drawn in the window that holds the
    grown hull and a pixel more, clipped to the image: the polygon of the whole frame, in a fraction of the time)."""
    hull = cv2.convexHull(np.round(joints).astype(np.int32))
    (x0, y0), (x1, y1) = hull.min(axis=(0, 1)) - margin - 1, hull.max(axis=(0, 1)) + margin + 2
    x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), SIZE[0]), min(int(y1), SIZE[1])
    mask = np.zeros((max(y1 - y0, 1), max(x1 - x0, 1)), np.uint8)
    cv2.fillConvexPoly(mask, hull - np.array([x0, y0], np.int32), 1)
    mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1)))
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, y0))
    contour = max(contours, key=cv2.contourArea)[:, 0]
    return [[float(x), float(y)] for x, y in contour]


def _plant(code: str, joints: np.ndarray, valid: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    joints, valid = joints.copy(), valid.copy()
    if code == "outside_image":
        joints[MANO["index4"]] = [-40.0, joints[MANO["index4"], 1]]
    elif code == "outside_mask":
        joints[MANO["pinky4"]] += [0.0, 160.0]
    elif code == "in_other_mask":  # the joints of this side drawn on the other hand
        joints = other.copy()
    elif code == "duplicate_joint":
        joints[MANO["middle2"]] = joints[MANO["middle3"]]
    elif code == "collapsed_hand":
        joints = joints[0] + np.random.default_rng(1).uniform(-1.5, 1.5, joints.shape)
    elif code == "bone_length":
        tip, dip = MANO["ring4"], MANO["ring3"]
        joints[tip] = joints[dip] + 5 * (joints[tip] - joints[dip])
    elif code == "finger_order":
        a, b = MANO["index2"], MANO["index3"]
        joints[[a, b]] = joints[[b, a]]  # PIP and DIP swapped: the finger doubles back
    elif code == "too_few_visible":
        valid[:] = False
        valid[[0, MANO["index1"], MANO["middle1"]]] = True
    return joints, valid


def _to_source_order(joints: np.ndarray, valid: np.ndarray) -> tuple[list, list]:
    """mano21 -> AssemblyHands' per-hand order, by joint name (as the pickle stores it)."""
    return ([joints[MANO[n]].tolist() for n in ASSEMBLYHANDS21_NAMES], [int(valid[MANO[n]]) for n in ASSEMBLYHANDS21_NAMES])


def write_epichands_sample(root: str | Path, frames_per_video: int = 7, seed: int = 0) -> EpicHandsSample:
    root = Path(root)
    rng = np.random.default_rng(seed)
    sample = EpicHandsSample(root / "visor", root / "epic_hands" / "hands_5000.pkl", root / "hands23" / "result.json")
    cases = iter([("filter", "absent"), ("filter", "two_valid"), ("filter", "undetected")]
                 + [("planted", code) for code in PLANTED])
    keypoints, images = {}, []
    expected = {s: {"annotated": 0, "no_annotation": 0, f"removed_fewer_than_{MIN_VISIBLE}_visible": 0,
                    "removed_no_detection": 0, "remaining": 0} for s in ("right", "left")}
    for v, video in enumerate(VIDEOS):
        records = []
        for f in range(frames_per_video):
            frame = 100 + 37 * f
            name = f"{video}_frame_{frame:010d}.jpg"
            centres = {"right": (1300 + rng.uniform(-80, 80), 600 + rng.uniform(-60, 60)),
                       "left": (600 + rng.uniform(-80, 80), 620 + rng.uniform(-60, 60))}
            clean = {side: _hand_2d(side, centres[side], rng.uniform(170, 230), rng.uniform(-0.4, 0.4))
                     for side in ("right", "left")}
            case = next(cases, None) if f >= 1 else None
            side_of_case = "left" if v == 0 else "right"
            entry, entities, detections = {}, [], []
            for side in ("right", "left"):
                joints, valid = clean[side], np.ones(21, bool)
                detected, annotated = True, True
                if case and side == side_of_case:
                    kind, code = case
                    if kind == "planted":
                        joints, valid = _plant(code, joints, valid, clean["left" if side == "right" else "right"])
                        sample.planted[(name, side)] = code
                    elif code == "absent":
                        annotated = False
                    elif code == "two_valid":
                        valid[:] = False
                        valid[[0, MANO["thumb1"]]] = True
                    elif code == "undetected":
                        detected = False
                elif annotated:
                    sample.clean.add((name, side))
                entities.append(_entity(video, frame, f"{side} hand", [_outline(clean[side])],
                                        in_contact_object="hand-not-in-contact"))
                if not annotated:
                    expected[side]["no_annotation"] += 1
                    continue
                expected[side]["annotated"] += 1
                if valid.sum() < MIN_VISIBLE:
                    expected[side][f"removed_fewer_than_{MIN_VISIBLE}_visible"] += 1
                elif not detected:
                    expected[side]["removed_no_detection"] += 1
                else:
                    expected[side]["remaining"] += 1
                source_joints, source_valid = _to_source_order(joints, valid)
                entry[side] = {"joints": source_joints, "joints_valid": source_valid,
                               "bbox": tuple(float(x) for x in (*clean[side].min(0) - 60, *clean[side].max(0) + 200))}
                if detected:
                    outline = np.array(_outline(clean[side]))
                    box = np.concatenate([outline.min(0), outline.max(0)]) + rng.normal(0, 3, 4)
                    detections.append({"hand_id": len(detections), "hand_bbox": [str(float(x)) for x in box],
                                       "hand_side": f"{side}_hand", "contact_state": "no_contact",
                                       "grasp": "NP-Palm", "grasp_scores": None, "hand_pred_score": "0.98"})
            keypoints[f"/data/epic_hands/images/{name}" if f % 2 else name] = entry
            image_name = f"EK_{v + 10:04d}_{name}" if v == 0 else name
            images.append({"file_name": image_name, "predictions": detections})
            subsequence = f"{video}_seq_00000"
            records.append({"image": {"name": name, "video": video, "subsequence": subsequence,
                                      "image_path": f"{video}/Part_001/{subsequence}/frame_{frame:010d}/{name}"},
                            "annotations": entities})
            _write_frame(sample.visor_root, video, name, clean, entry)
        path = sample.visor_root / SPARSE / "annotations" / "val" / f"{video}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"video_annotations": records}))
    sample.expected_filter = expected
    sample.keypoints.parent.mkdir(parents=True, exist_ok=True)
    sample.keypoints.write_bytes(pickle.dumps(keypoints, protocol=4))
    sample.detections.parent.mkdir(parents=True, exist_ok=True)
    sample.detections.write_text(json.dumps({"save_dir": "result/", "images": images}))
    return sample


def _write_frame(root: Path, video: str, name: str, clean: dict, entry: dict) -> None:
    image = np.full((SIZE[1], SIZE[0], 3), 70, np.uint8)
    image[:, :, 1] = np.linspace(50, 120, SIZE[0], dtype=np.uint8)[None, :]
    for side, joints in clean.items():
        hull = cv2.convexHull(np.round(joints).astype(np.int32))
        cv2.fillConvexPoly(image, hull, (110, 150, 205), cv2.LINE_AA)
        for a, b in SKELETON_EDGES:
            cv2.line(image, tuple(np.round(joints[a]).astype(int)), tuple(np.round(joints[b]).astype(int)),
                     (60, 90, 160), 9, cv2.LINE_AA)
    folder = root / SPARSE / "rgb_frames" / "val" / video.split("_")[0] / video
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / name), image, [cv2.IMWRITE_JPEG_QUALITY, 88])
