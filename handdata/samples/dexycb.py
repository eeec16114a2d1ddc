"""Writes a small DexYCB tree in the release's layout (formats/next_datasets.md §2, §12), for tests and the demo.

Subjects hold 100 sequence folders `YYYYMMDD_HHMMSS` each with its meta.yml (the toolkit's split needs all 100);
the sequences of the splits in `populate` (by default s0 val: positions i % 5 == 4 of subjects 01 and 02) get
the camera folders (`cameras`, default all 8) with `color_%06d.jpg` (640x480) and `labels_%06d.npz` {seg, pose_y, pose_m, joint_3d,
joint_2d}; calibration/ holds intrinsics/<serial>_640x480.yml for the 8 cameras, extrinsics_<date>/extrinsics.yml
and mano_<subject calib>/mano.yml. Planted: a left-hand sequence, a frame with no hand label (joint_3d and
joint_2d all -1, pose_m all 0), a sequence of 2 frames. Depth images are not written (nothing here reads them).
joint_2d is the projection of joint_3d with the camera's intrinsics, stored float32 like every array.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from handdata.converters.dexycb import DEXYCB21_ORDER, SERIALS, SIZE, SUBJECTS, selection
from handdata.core.joints import MANO21_NAMES, SKELETON_EDGES
from handdata.samples.arctic import canonical_hand

TO_TOOLKIT = np.array([MANO21_NAMES.index(name) for name in DEXYCB21_ORDER])  # toolkit[k] = mano21[TO_TOOLKIT[k]]
LEFT = ("20200709-subject-01", 9)  # (subject, position): a left-hand sequence (s0 val)
NO_HAND = ("20200813-subject-02", 14, SERIALS[3], 0)  # (subject, position, serial, frame) with joint_3d all -1
TWO_FRAMES = ("20200709-subject-01", 4)  # a sequence with 2 frames


@dataclass
class DexYCBSample:
    root: Path
    intrinsics: dict[str, tuple[float, float, float, float]] = field(default_factory=dict)
    sequences: dict[str, list[str]] = field(default_factory=dict)  # subject -> its 100 sequence names, sorted
    frames: dict[str, np.ndarray | None] = field(default_factory=dict)  # image rel path -> toolkit-order joints


def _intrinsics(k: int) -> tuple[float, float, float, float]:
    """Values like the README's (README.md:119-124), one set per camera, exactly representable in float32."""
    return (float(np.float32(613.0762329101562 + 3.25 * k)), float(np.float32(611.9989624023438 - 1.5 * k)),
            float(np.float32(313.0279846191406 + 2.0 * k)), float(np.float32(245.00865173339844 - 1.25 * k)))


def _yaml_numbers(values) -> str:
    return "".join(f"- {float(v)!r}\n" for v in values)


def write_dexycb_sample(root: str | Path, subjects: tuple[str, ...] = SUBJECTS[:2],
                        populate: tuple[tuple[str, str], ...] = (("s0", "val"),), cameras: tuple[str, ...] = SERIALS,
                        seed: int = 0) -> DexYCBSample:
    root = Path(root)
    rng = np.random.default_rng(seed)
    sample = DexYCBSample(root)
    calib = root / "calibration"
    (calib / "intrinsics").mkdir(parents=True, exist_ok=True)
    for k, serial in enumerate(SERIALS):
        fx, fy, ppx, ppy = sample.intrinsics[serial] = _intrinsics(k)
        (calib / "intrinsics" / f"{serial}_{SIZE[0]}x{SIZE[1]}.yml").write_text(
            f"color:\n  fx: {fx!r}\n  fy: {fy!r}\n  ppx: {ppx!r}\n  ppy: {ppy!r}\n"
            f"depth:\n  fx: {fx - 5:.6f}\n  fy: {fy - 5:.6f}\n  ppx: {ppx + 1:.6f}\n  ppy: {ppy + 1:.6f}\n")
    populated = set()
    for setup, split in populate:
        subject_ind, _, positions = selection(setup, split)
        populated |= {(SUBJECTS[s], p) for s in subject_ind for p in positions}
    for number, subject in enumerate(subjects):
        date = subject.split("-")[0]
        calib_name = f"{date}_subject_{subject[-2:]}"
        (calib / f"mano_{calib_name}").mkdir(parents=True, exist_ok=True)
        (calib / f"mano_{calib_name}" / "mano.yml").write_text("betas:\n" + _yaml_numbers(
            rng.normal(0, 0.5, 10).astype(np.float32)))
        extrinsics = calib / f"extrinsics_{date}_151821"
        extrinsics.mkdir(parents=True, exist_ok=True)
        poses = "".join(f"  '{s}':\n" + "".join(f"  - {v!r}\n" for v in
                                                  (1.0, 0.0, 0.0, 0.1 * k, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0))
                        for k, s in enumerate(SERIALS))
        (extrinsics / "extrinsics.yml").write_text(f"extrinsics:\n{poses}master: '{SERIALS[0]}'\n")
        names = [f"{date}_{14 + i // 30:02d}{(7 * i) % 60:02d}{(13 * i) % 60:02d}" for i in range(100)]
        names = sorted(set(names))
        assert len(names) == 100
        sample.sequences[subject] = names
        for position, name in enumerate(names):
            folder = root / subject / name
            folder.mkdir(parents=True, exist_ok=True)
            filled = (subject, position) in populated
            frames = (2 if (subject, position) == TWO_FRAMES else 1) if filled else 40 + (position * 7) % 50
            side = "left" if (subject, position) == LEFT else "right"
            objects = [int(v) for v in rng.choice(np.arange(1, 22), 4, replace=False)]
            (folder / "meta.yml").write_text(
                f"extrinsics: '{date}_151821'\nmano_calib:\n- '{calib_name}'\nmano_sides:\n- {side}\n"
                f"num_frames: {frames}\npcd_ids: null\nserials:\n" + "".join(f"- '{s}'\n" for s in SERIALS)
                + f"ycb_grasp_ind: {position % 4}\nycb_ids:\n" + "".join(f"- {v}\n" for v in objects))
            if filled:
                for serial in cameras:
                    for f in range(frames):
                        _write_frame(sample, folder / serial, f, side, len(objects),
                                     (subject, position, serial, f) == NO_HAND, rng)
    return sample


def _write_frame(sample: DexYCBSample, folder: Path, frame: int, side: str, objects: int, no_hand: bool,
                 rng: np.random.Generator) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    fx, fy, cx, cy = sample.intrinsics[folder.name]
    mano21 = _hand(side) + np.array([rng.normal(0, 0.05), rng.normal(0, 0.04), 0.55 + rng.normal(0, 0.05)])
    joint_3d = mano21[TO_TOOLKIT].astype(np.float32)  # camera frame, metres, the toolkit's order
    x, y, z = (joint_3d[:, i].astype(np.float64) for i in range(3))
    joint_2d = np.stack([fx * x / z + cx, fy * y / z + cy], -1).astype(np.float32)
    seg, image = (a.copy() for a in _background())
    if no_hand:
        joint_3d = np.full((21, 3), -1, np.float32)
        joint_2d = np.full((21, 2), -1, np.float32)
        pose_m = np.zeros((1, 51), np.float32)
    else:
        hull = cv2.convexHull(np.round(joint_2d).astype(np.int32))
        cv2.fillConvexPoly(seg, hull, 255)
        uv = joint_2d[np.argsort(TO_TOOLKIT)]  # mano21, for drawing bones
        for a, b in SKELETON_EDGES:
            cv2.line(image, tuple(int(v) for v in np.round(uv[a])), tuple(int(v) for v in np.round(uv[b])),
                     (200, 220, 240), 3)
        pose_m = rng.normal(0, 0.5, (1, 51)).astype(np.float32)
    pose_y = np.tile(np.eye(3, 4, dtype=np.float32), (objects, 1, 1))
    pose_y[:, :, 3] = rng.normal(0, 0.2, (objects, 3))
    _savez(folder / f"labels_{frame:06d}.npz", seg=seg, pose_y=pose_y, pose_m=pose_m, joint_3d=joint_3d[None],
           joint_2d=joint_2d[None])
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    (folder / f"color_{frame:06d}.jpg").write_bytes(data.tobytes())
    rel = str((folder / f"color_{frame:06d}.jpg").relative_to(sample.root))
    sample.frames[rel] = None if no_hand else joint_3d


@lru_cache(maxsize=2)
def _hand(side: str) -> np.ndarray:
    hand = canonical_hand(side)
    hand.setflags(write=False)
    return hand


@lru_cache(maxsize=1)
def _background() -> tuple[np.ndarray, np.ndarray]:
    """(seg, image) without the hand: an object of YCB class 3 on a grey background."""
    seg = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    cv2.rectangle(seg, (40, 300), (140, 420), 3, -1)
    image = np.full((SIZE[1], SIZE[0], 3), 70, np.uint8)
    image[seg == 3] = (40, 90, 160)
    return seg, image


def _savez(path: Path, **arrays: np.ndarray) -> None:
    """np.savez_compressed's layout (one .npy member per array, deflated), at zlib level 1 (the sample is written
    for every test session: the default level costs 10x the time on the segmentation maps)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asanyarray(array), allow_pickle=False)
            archive.writestr(f"{name}.npy", buffer.getvalue())
