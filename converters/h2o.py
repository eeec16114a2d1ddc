"""H2O (Kwon et al., ICCV 2021), the egocentric camera cam4: one row per listed frame, both hands, 3D + 2D.

Reads, under ROOT = the folder holding label_split/ and subjectN/ (or the egocentric archives' subjectN_ego/)
(formats/assemblyhands_egoexo4d_h2o.md §3; taeinkwon/h2odataset README, h2oplayer):
  label_split/pose_{split}.txt                 one frame a line: subjectN/<env>/<take>/cam4/rgb/<frame:06d>.png
  <take>/cam4/rgb/<frame:06d>.png              1280x720 PNG (stored as it is)
  <take>/cam4/hand_pose/<frame:06d>.txt        128 floats, LEFT first: [left_valid, left 21 x (x, y, z),
                                               right_valid, right 21 x (x, y, z)], metres, cam4's frame
  <take>/cam4/hand_pose_MANO|hand_pose_mano/   124 floats: per hand (left first) valid, trans (3), pose (48), betas (10)
  <take>/cam4/cam_pose/<frame:06d>.txt         16 floats, 4x4 camera -> world (m)
  <take>/cam4/cam_intrinsics.txt               fx fy cx cy width height (no distortion)

Joints are in the OpenPose order (wrist, thumb CMC -> tip, index MCP -> tip, ...) and remapped to mano21; a hand
whose flag is 0 is absent. 2D joints are the pinhole projection with cam_intrinsics. H2O's MANO is fitted with
flat_hand_mean=True (h2oplayer), the frame contract's pose is ARCTIC's flat_hand_mean=False: the two differ by
MANO's hands_mean, which only the licensed MANO files hold, so the pose and translation stay in meta
(`mano_flat_hand_mean`), and the betas, the same in both, go to `{side}_mano_shape`. cam_pose is in meta.
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np

from handdata.core import geometry
from handdata.core.converter import Unit, unit_id
from handdata.core.context import Context, listed_lines
from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.paths import read_regular
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import OPENPOSE21_TO_MANO21
from handdata.core.options import SourceOptions, option

DATASET = "h2o"
ROOT_HELP = "The folder holding label_split/ and subjectN/ (or subjectN_ego/)."
ROOT_MARKER = "label_split"  # what ROOT holds (a wrong folder level is located from it)
LICENSE = ("H2O is distributed for non-commercial research under its own terms (https://taeinkwon.com/projects/h2o); "
           "they bind these shards.")
CAMERA = "cam4"  # the head-mounted egocentric camera
LINE = re.compile(r"^(?P<subject>subject\d+)/(?P<env>[a-z]+\d+)/(?P<take>\d+)/cam4/rgb/(?P<frame>\d{6})\.png$")
MANO_FOLDERS = ("hand_pose_MANO", "hand_pose_mano")  # the README's spelling, and the one loaders find on disk


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.val, "Split to convert (pose_{split}.txt).")


@dataclass(frozen=True)
class H2OUnit:
    root: Path
    split: str
    take: str  # subjectN/<env>/<take>, as the list names it
    folder: Path  # where cam4/ is (subjectN/... or subjectN_ego/...)
    frames: tuple[int, ...]
    listing: Path


def explain_empty(root: Path, options: Options) -> str | None:
    """Which splits ROOT lists (label_split/pose_<split>.txt with lines in them)."""
    present = sorted(p.stem[len("pose_"):] for p in (root / "label_split").glob("pose_*.txt") if p.stat().st_size)
    return (f"the splits with frames here: {', '.join(present)} (--split)" if present else
            f"{root / 'label_split'} lists no frames")


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    listing = root / "label_split" / f"pose_{options.split.value}.txt"
    try:
        data = read_regular(listing)
        provenance.note(listing, data)
        lines = data.decode("utf-8").splitlines()
    except FileNotFoundError:
        raise HanddataError(listing, None, "missing (H2O's label_split.zip)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise HanddataError(listing, None, f"unreadable ({exc})") from None
    takes: dict[str, set[int]] = defaultdict(set)
    for _, match in listed_lines(lines, LINE, listing, "subjectN/<env>/<take>/cam4/rgb/NNNNNN.png", ctx):
        takes[f"{match['subject']}/{match['env']}/{match['take']}"].add(int(match["frame"]))
    out = []
    for take in sorted(takes):
        subject, rest = take.split("/", 1)
        folder = next((root / f"{s}/{rest}" for s in (subject, f"{subject}_ego") if (root / s / rest / CAMERA).is_dir()),
                      None)
        if folder is None:
            ctx.error(HanddataError(root / subject / rest / CAMERA, None, f"missing (nor under {subject}_ego/)"),
                      unit=unit_id(*take.split("/")))
            continue
        out.append(Unit(unit_id(*take.split("/")), H2OUnit(root, options.split.value, take, folder,
                                                           tuple(sorted(takes[take])), listing), frames=len(takes[take])))
    return out


def _numbers(path: Path, count: int) -> np.ndarray:
    """A text file of `count` whitespace-separated numbers."""
    try:
        data = read_regular(path)
        text = data.decode("utf-8")
    except FileNotFoundError:
        raise HanddataError(path, None, "missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise HanddataError(path, None, f"unreadable ({exc})") from None
    provenance.note(path, data)
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise HanddataError(path, None, f"expected {count} numbers") from None
    if values.shape != (count,) or not np.isfinite(values).all():
        raise HanddataError(path, None, f"expected {count} finite numbers, found {values.size}")
    return values


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    job: H2OUnit = unit.payload
    cam = job.folder / CAMERA
    intrinsics = _numbers(cam / "cam_intrinsics.txt", 6)  # fx fy cx cy width height
    k = intrinsics[:4]
    size = (int(intrinsics[4]), int(intrinsics[5]))
    if not (k[:2] > 0).all() or min(size) < 1:
        raise HanddataError(cam / "cam_intrinsics.txt", None, f"fx, fy, width, height must be positive: {intrinsics}")
    mano_folder = next((cam / m for m in MANO_FOLDERS if (cam / m).is_dir()), None)
    rows = []
    for frame in job.frames:
        name = f"{frame:06d}"
        try:
            pose = _numbers(cam / "hand_pose" / f"{name}.txt", 128)
            cam_pose = _numbers(cam / "cam_pose" / f"{name}.txt", 16).reshape(4, 4)
            mano = _numbers(mano_folder / f"{name}.txt", 124) if mano_folder else None
        except HanddataError as exc:
            ctx.error(exc)
            continue
        rows.append((frame, pose, cam_pose, mano))
    if not rows:
        return
    n = len(rows)
    hands, metas = {}, [{"cam_pose": cam_pose.tolist(), "take": job.take} for _, _, cam_pose, _ in rows]
    for side, offset, mano_offset in (("left", 0, 0), ("right", 64, 62)):  # the file puts the LEFT hand first
        valid = np.array([pose[offset] == 1 for _, pose, _, _ in rows])
        joints_3d = np.stack([pose[offset + 1 : offset + 64].reshape(21, 3)[OPENPOSE21_TO_MANO21] for _, pose, _, _ in rows])
        joints_3d[~valid] = np.nan  # a hand whose flag is 0: no joints (what the file holds there is unverified)
        joints_2d, in_front = geometry.project_in_front(joints_3d, k)
        shape = np.full((n, 10), np.nan)
        for i, (_, _, _, mano) in enumerate(rows):
            if mano is not None and mano[mano_offset] == 1:
                shape[i] = mano[mano_offset + 52 : mano_offset + 62]
                metas[i][f"{side}_mano_flat_hand_mean"] = {"trans": mano[mano_offset + 1 : mano_offset + 4].tolist(),
                                                           "pose": mano[mano_offset + 4 : mano_offset + 52].tolist()}
        hands[side] = Hand(valid=valid, joints_2d=joints_2d, joints_valid=valid[:, None] & in_front,
                           joints_3d=joints_3d, mano_shape=shape)
    frames = np.array([r[0] for r in rows], np.int64)
    rel = job.folder.relative_to(job.root)
    images = [ImageRef.under(job.root, f"{rel}/{CAMERA}/rgb/{f:06d}.png", job.listing) for f in frames]
    yield Frames(
        dataset=DATASET, split=job.split, sequence=job.take, camera=CAMERA, frame=frames, images=images, hands=hands,
        intrinsics=np.tile(k, (n, 1)), meta=metas, expected_size=np.tile(size, (n, 1)),
        expected_size_note="(cam_intrinsics.txt's width and height)", label_file=cam / "hand_pose")
