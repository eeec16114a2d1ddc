"""DexYCB (Chao et al., CVPR 2021): one row per (sequence, camera, frame) of a setup's split, one hand, 3D + 2D.

Reads, under ROOT = $DEX_YCB_DIR (formats/next_datasets.md §2; NVlabs/dex-ycb-toolkit@64551b0
dex_ycb_toolkit/dex_ycb.py:100-259, README.md:80-161):
  <subject>/                                     10 subjects, each exactly 100 sequence folders (dex_ycb.py:210)
  <subject>/<YYYYMMDD_HHMMSS>/meta.yml           num_frames, serials, ycb_ids, ycb_grasp_ind, mano_sides,
                                                 mano_calib
  <subject>/<sequence>/<serial>/color_%06d.jpg   640x480 (stored as it is)
  <subject>/<sequence>/<serial>/labels_%06d.npz  seg [480, 640] uint8 (255 = hand), pose_m [1, 51] (PCA pose
                                                 48 + trans 3), joint_3d [1, 21, 3] camera frame (OpenCV axes),
                                                 metres, joint_2d [1, 21, 2] pixels; no hand: joint_3d all -1
  calibration/intrinsics/<serial>_640x480.yml    color: {fx, fy, ppx, ppy} (per camera, no distortion)
  calibration/mano_<mano_calib>/mano.yml         betas (10): the subject's MANO shape

Splits are computed as the toolkit computes them (dex_ycb.py:127-186): a setup (s0 seen, s1 unseen subjects, s2
unseen cameras, s3 unseen objects) and a split pick subject indices, camera indices and positions 0-99 in the
sorted listing of each subject folder. The toolkit's sample index (sequence, then camera, then frame;
dex_ycb.py:217-224), the number its HPE result files name samples by, is in meta as `dexycb_index`.

- One hand per sequence, its side meta.yml's `mano_sides[0]` (dex_ycb.py:227); the other side is absent. A frame
  whose joint_3d is all -1 has no hand (the HPE evaluator's rule, hpe_eval.py:72): absent, NaN, not -1.
- Joints in the toolkit's order (wrist, thumb_mcp..thumb_tip, index_mcp.., little_tip: dex_ycb.py:59-81, named as
  manopth's joints) remapped to mano21 by name. joint_2d is the release's own (not re-projected). There is no
  per-joint flag: a labelled hand's joints are valid where they lie in front of the camera.
- The hand mask is seg == 255. The MANO pose is 45 PCA coefficients with flat_hand_mean=False (manopth): turning
  it into axis-angle needs MANO's licensed hands_components, so pose_m stays in meta (`mano_pca_pose`, 51 floats
  as stored) and the subject's betas go to `{side}_mano_shape`. Fingertips: manopth's vertices, inferred
  (dex-ycb-toolkit#45), not verified; meta `tips`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np

from handdata.core import masks
from handdata.core.context import Context
from handdata.core.converter import Unit, unit_id
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.joints import DEXYCB21_NAMES, DEXYCB21_TO_MANO21, DEXYCB_TOOLKIT_JOINTS
from handdata.core.options import SourceOptions, option
from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.fields import Array, Choice, Int, ListOf, Num, Record, Str, check
from handdata.io.safepickle import SafeNpz
from handdata.io.yamlfiles import read_yaml

DATASET = "dexycb"
ROOT_HELP = "$DEX_YCB_DIR: the folder holding the 10 <date>-subject-NN/ folders and calibration/."
ROOT_MARKER = "calibration"
LICENSE = ("DexYCB is distributed for non-commercial research under CC BY-NC 4.0 (https://dex-ycb.github.io); "
           "it binds these shards.")
SUBJECTS = ("20200709-subject-01", "20200813-subject-02", "20200820-subject-03", "20200903-subject-04",
            "20200908-subject-05", "20200918-subject-06", "20200928-subject-07", "20201002-subject-08",
            "20201015-subject-09", "20201022-subject-10")  # dex_ycb.py:11-22
SERIALS = ("836212060125", "839512060362", "840412060917", "841412060263", "932122060857", "932122060861",
           "932122061900", "932122062010")  # dex_ycb.py:24-33
YCB_CLASSES = {1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
               5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
               9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
               13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
               18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp",
               21: "061_foam_brick"}  # dex_ycb.py:35-57: the YCB models' names (HO-3D's objName spells them alike)
SEQUENCES_PER_SUBJECT = 100  # dex_ycb.py:210 asserts it
SIZE = (640, 480)  # dex_ycb.py:118-119
# dex_ycb.py:59-81 (_MANO_JOINTS), each named by its mano21 name (handdata.core.joints: the order and its maps)
TOOLKIT_JOINTS, DEXYCB21_ORDER, DEXYCB_TO_MANO21 = DEXYCB_TOOLKIT_JOINTS, DEXYCB21_NAMES, DEXYCB21_TO_MANO21
HAND_LABEL = 255  # seg: 0 background, 1-21 YCB objects, 255 hand (README.md:155)
NO_HAND = -1.0  # joint_3d / joint_2d of a frame without a hand label (README.md:159-161)
MAX_FRAMES = 100_000

INTRINSICS = Record(color=Record(fx=Num(above=0, max=1e5), fy=Num(above=0, max=1e5), ppx=Num(-1e5, 1e5),
                                 ppy=Num(-1e5, 1e5)))
META = Record(num_frames=Int(0, MAX_FRAMES), ycb_ids=ListOf(Int(1, 21), max_len=64), ycb_grasp_ind=Int(0, 63),
              mano_sides=ListOf(Choice(("right", "left")), max_len=4),
              mano_calib=ListOf(Str(r"[A-Za-z0-9][A-Za-z0-9_.-]*"), max_len=4))
MANO_CALIB = Record(betas=Array(((10,),), min=-1e3, max=1e3))
JOINTS_3D = Array(((1, 21, 3), (21, 3)), min=-1e4, max=1e4)
JOINTS_2D = Array(((1, 21, 2), (21, 2)), min=-1e7, max=1e7)
POSE_M = Array(((1, 51), (51,)), min=-1e4, max=1e4)


class Setup(str, Enum):
    s0 = "s0"  # seen subjects, cameras and objects
    s1 = "s1"  # unseen subjects
    s2 = "s2"  # unseen cameras
    s3 = "s3"  # unseen objects


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


def selection(setup: str, split: str) -> tuple[list[int], list[int], list[int]]:
    """(subject indices, camera indices, sequence positions) of a setup's split, as dex_ycb.py:127-186 lists them."""
    every, all_seq = list(range(10)), list(range(SEQUENCES_PER_SUBJECT))
    cameras = list(range(8))
    table = {
        ("s0", "train"): (every, cameras, [i for i in all_seq if i % 5 != 4]),
        ("s0", "val"): ([0, 1], cameras, [i for i in all_seq if i % 5 == 4]),
        ("s0", "test"): ([2, 3, 4, 5, 6, 7, 8, 9], cameras, [i for i in all_seq if i % 5 == 4]),
        ("s1", "train"): ([0, 1, 2, 3, 4, 5, 9], cameras, all_seq),
        ("s1", "val"): ([6], cameras, all_seq),
        ("s1", "test"): ([7, 8], cameras, all_seq),
        ("s2", "train"): (every, [0, 1, 2, 3, 4, 5], all_seq),
        ("s2", "val"): (every, [6], all_seq),
        ("s2", "test"): (every, [7], all_seq),
        ("s3", "train"): (every, cameras, [i for i in all_seq if i // 5 not in (3, 7, 11, 15, 19)]),
        ("s3", "val"): (every, cameras, [i for i in all_seq if i // 5 in (3, 19)]),
        ("s3", "test"): (every, cameras, [i for i in all_seq if i // 5 in (7, 11, 15)]),
    }
    return table[(setup, split)]


@dataclass(frozen=True)
class Options(SourceOptions):
    setup: Setup = option(Setup.s0, "The toolkit's setup: s0 (seen), s1 (unseen subjects), s2 (unseen cameras), s3 "
                                    "(unseen objects).")
    split: Split = option(Split.train, "Split of the setup to convert.")
    cameras: tuple[str, ...] = option((), "Convert only these camera serials of the split (default: all of its "
                                          "cameras); rows keep the toolkit's sample index.")


@dataclass(frozen=True)
class DexYCBUnit:
    """One sequence of the split (its cameras in the split), with what the toolkit's loader knows of it."""

    root: Path
    setup: str
    split: str
    subject: str
    sequence: str  # the YYYYMMDD_HHMMSS folder
    serials: tuple[str, ...]  # the split's cameras, in the toolkit's order
    num_frames: int
    first_index: int  # the toolkit's sample index of (first camera, frame 0); then camera by camera, frame by frame
    intrinsics: tuple[tuple[float, float, float, float], ...]  # per camera: fx, fy, ppx, ppy
    side: str
    betas: tuple[float, ...]
    ycb_ids: tuple[int, ...]
    ycb_grasp_ind: int
    meta_file: Path
    cameras: tuple[str, ...] = ()  # --cameras: the serials converted (empty: all)


def explain_empty(root: Path, options: Options) -> str | None:
    return f"setup {options.setup.value} {options.split.value}: its sequences have no frames (meta.yml num_frames)"


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    """The split's sequences (one unit each) in the toolkit's sample order, from the calibration files and the
    meta.yml of each selected sequence (the toolkit's constructor reads the same, dex_ycb.py:188-235)."""
    setup, split = options.setup.value, options.split.value
    subject_ind, camera_ind, positions = selection(setup, split)
    serials = [SERIALS[i] for i in camera_ind]
    unknown = [c for c in options.cameras if c not in serials]
    if unknown:
        raise HanddataError(None, None, f"--cameras: {unknown[0]} is not a camera of setup {setup} {split} "
                            f"({', '.join(serials)})")
    intrinsics = {s: _intrinsics(root / "calibration" / "intrinsics" / f"{s}_{SIZE[0]}x{SIZE[1]}.yml") for s in serials}
    out, index, shapes = [], 0, {}
    for subject in (SUBJECTS[i] for i in subject_ind):
        listing = _sequences(root / subject)
        for sequence in (listing[i] for i in positions):
            meta_file = root / subject / sequence / "meta.yml"
            meta = check(META, read_yaml(meta_file, "meta.yml"), meta_file)
            if not meta["mano_sides"] or not meta["mano_calib"]:
                raise HanddataError(meta_file, None, "mano_sides and mano_calib must name the sequence's hand")
            if meta["ycb_grasp_ind"] >= len(meta["ycb_ids"]):
                raise HanddataError(meta_file, None, f"ycb_grasp_ind {meta['ycb_grasp_ind']} is past ycb_ids")
            mano_file = root / "calibration" / f"mano_{meta['mano_calib'][0]}" / "mano.yml"
            if mano_file not in shapes:  # one per subject, shared by its sequences
                shapes[mano_file] = check(MANO_CALIB, read_yaml(mano_file, "MANO calibration"), mano_file)["betas"]
            betas = shapes[mano_file]
            frames = meta["num_frames"]
            payload = DexYCBUnit(root, setup, split, subject, sequence, tuple(serials), frames, index,
                                 tuple(intrinsics[s] for s in serials), meta["mano_sides"][0], tuple(betas.tolist()),
                                 tuple(meta["ycb_ids"]), meta["ycb_grasp_ind"], meta_file, tuple(options.cameras))
            out.append(Unit(unit_id(subject, sequence), payload,
                            frames=frames * len(options.cameras or serials)))
            index += frames * len(serials)  # the toolkit's order: sequence, camera, frame (dex_ycb.py:217-224)
    return out


def _intrinsics(path: Path) -> tuple[float, float, float, float]:
    color = check(INTRINSICS, read_yaml(path, "camera intrinsics"), path)["color"]
    return color["fx"], color["fy"], color["ppx"], color["ppy"]


def _sequences(folder: Path) -> list[str]:
    """sorted(os.listdir(subject)), which must hold 100 entries (dex_ycb.py:208-210); a link is not followed."""
    try:
        listing = sorted(os.listdir(folder))
    except FileNotFoundError:
        raise HanddataError(folder, None, "missing: this setup's split reads this subject") from None
    except OSError as exc:
        raise HanddataError(folder, None, f"cannot list ({exc.strerror})") from None
    if len(listing) != SEQUENCES_PER_SUBJECT:
        raise HanddataError(folder, None, f"holds {len(listing)} entries; the toolkit's split is made from exactly "
                            f"{SEQUENCES_PER_SUBJECT} sequence folders per subject (dex_ycb.py:210)")
    for name in listing:
        if (folder / name).is_symlink():
            raise HanddataError(folder / name, None, "a symbolic link: not followed")
    return listing


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    """The sequence's rows camera by camera, frame by frame (the toolkit's order), as one Frames."""
    job: DexYCBUnit = unit.payload
    rows = []  # (camera index, frame, labels)
    for c, serial in enumerate(job.serials):
        if job.cameras and serial not in job.cameras:
            continue
        folder = job.root / job.subject / job.sequence / serial
        for f in range(job.num_frames):
            try:
                rows.append((c, f, _labels(folder / f"labels_{f:06d}.npz")))
            except HanddataError as exc:
                ctx.error(exc)
    if not rows:
        return
    n = len(rows)
    labelled = np.array([labels[0] is not None for _, _, labels in rows])
    joints_3d = np.full((n, 21, 3), np.nan)
    joints_2d = np.full((n, 21, 2), np.nan)
    for i, (_, _, (j3, j2, _, _)) in enumerate(rows):
        if j3 is not None:  # the toolkit's order -> mano21, by joint name
            joints_3d[i], joints_2d[i] = j3[DEXYCB_TO_MANO21], j2[DEXYCB_TO_MANO21]
    in_front = joints_3d[..., 2] > 0  # OpenCV camera axes: z forward
    ctx.observe("joints_behind_camera", int((labelled[:, None] & ~in_front).sum()))
    ctx.observe("no_hand_label", int((~labelled).sum()))
    hand = Hand(valid=labelled, joints_2d=joints_2d, joints_valid=labelled[:, None] & in_front, joints_3d=joints_3d,
                mask=[labels[3] for _, _, labels in rows],
                mano_shape=np.where(labelled[:, None], np.array(job.betas)[None], np.nan))
    grasped = job.ycb_ids[job.ycb_grasp_ind]
    meta = [{"dexycb_index": job.first_index + c * job.num_frames + f, "setup": job.setup,
             "ycb_ids": list(job.ycb_ids), "ycb_grasp_id": grasped, "object": YCB_CLASSES[grasped], "tips": "manopth (inferred, dex-ycb-toolkit#45)",
             **({"mano_pca_pose": labels[2].tolist()} if labels[2] is not None else {})}
            for c, f, labels in rows]
    cameras = [job.serials[c] for c, _, _ in rows]
    yield Frames(
        dataset=DATASET, split=job.split, sequence=f"{job.subject}/{job.sequence}", camera=cameras,
        frame=np.array([f for _, f, _ in rows], np.int64),
        images=[ImageRef.under(job.root, f"{job.subject}/{job.sequence}/{serial}/color_{f:06d}.jpg", job.meta_file)
                for serial, (_, f, _) in zip(cameras, rows)],
        hands={job.side: hand}, intrinsics=np.array([job.intrinsics[c] for c, _, _ in rows]), meta=meta,
        expected_size=np.tile(SIZE, (n, 1)), expected_size_note="(the toolkit's 640x480 intrinsics)",
        label_file=job.root / job.subject / job.sequence)


def _labels(path: Path) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None, dict | None]:
    """(joint_3d (21, 3) m, joint_2d (21, 2) px, pose_m (51,), hand mask RLE), in the toolkit's joint order;
    (None, None, None, mask) for a frame whose joint_3d is all -1 (no hand label)."""
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise HanddataError(path, None, "not a regular file: not read")
    npz = SafeNpz(path)
    try:
        provenance.note(path)
        missing = [k for k in ("seg", "pose_m", "joint_3d", "joint_2d") if k not in npz]
        if missing:
            raise HanddataError(path, None, f"missing {', '.join(missing)} (a DexYCB labels file has seg, pose_y, "
                                "pose_m, joint_3d, joint_2d)")
        seg = npz["seg"]
        if seg.shape != (SIZE[1], SIZE[0]) or seg.dtype != np.uint8:
            raise HanddataError(path, "seg", f"expected uint8 of shape {(SIZE[1], SIZE[0])}, got {seg.dtype} {seg.shape}")
        hand_pixels = seg == HAND_LABEL
        mask = masks.encode(hand_pixels) if hand_pixels.any() else None
        j3 = check(JOINTS_3D, npz["joint_3d"], path, "joint_3d").reshape(21, 3)
        if (j3 == NO_HAND).all():
            return None, None, None, mask
        j2 = check(JOINTS_2D, npz["joint_2d"], path, "joint_2d").reshape(21, 2)
        if (j2 == NO_HAND).all():
            raise HanddataError(path, "joint_2d", "all -1 (no hand) while joint_3d labels one")
        pose = check(POSE_M, npz["pose_m"], path, "pose_m").reshape(51)
        return j3, j2, pose, mask
    finally:
        npz.close()
