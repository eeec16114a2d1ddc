"""HOT3D-Clips (Aria and Quest 3, fisheye cameras): one row per (clip, stream, frame), UmeTrack joints.

Banerjee et al., 2024; the clips of BOP and of the Multiview Egocentric Hand Tracking Challenge.

Reads, under ROOT = the HOT3D-Clips download (`train_aria/`, `train_quest3/`, `test_aria/`, `test_quest3/`,
`clip_splits.json`) (formats/hot3d_hint.md §1.3; facebookresearch/hot3d hot3d/clips/README.md:46-120;
facebookresearch/hand_tracking_toolkit@ffb20d0 dataset.py:88-315), each `clip-<6 digits>.tar` as it is, never
extracted (members grouped by frame key, `__hand_shapes.json__` read apart, as the toolkit does):
  <frame>.image_<stream>.jpg   Aria 214-1 (RGB), 1201-1, 1201-2 (mono); Quest 3 1201-1, 1201-2 (stored as they are)
  <frame>.cameras.json         per stream: calibration {label, image_width/height, projection_model_type
                               FISHEYE624, projection_params (15: f, cx, cy, ...; 16: fx, fy, cx, cy, ...),
                               T_device_from_camera}, T_world_from_camera {quaternion_wxyz, translation_xyz} (m)
  <frame>.hands.json           left/right (missing or null: not annotated): umetrack_pose {joint_angles [20 or 22],
                               T_world_from_wrist {quaternion_wxyz, translation_xyz} (the toolkit's key) or
                               wrist_xform 4x4 (the clips README's)}, mano_pose {thetas [15] PCA, wrist_xform [6]}
                               (may be missing), boxes_amodal {stream: [x0, y0, x1, y1]}, visibilities_modeled
                               {stream: 0..1}; absent in test clips
  <frame>.hand_crops.json      side -> stream -> {T_world_from_crop_camera, crop_camera_fov (radians, as the
                               toolkit reads it)}: only where the hand's visibility > 0.1
  <frame>.info.json            image_timestamps_ns per stream
  __hand_shapes.json__         {"mano": 10 betas, "umetrack": the clip's UmeTrack hand model (mm)}; absent in
                               test_ht_shape clips
  clip_splits.json             {split: {"Aria"|"Quest3": [clip ids]}} (train, test_ht_pose, test_ht_shape, test_bop):
                               the splits of each clip, kept in meta `clip_splits` (which test track a clip is for)
Joints: the 21 UmeTrack landmarks by forward kinematics (handdata.core.umetrack, equal to the toolkit's) of the
hand's joint angles and wrist transform with the clip's hand model (a left hand; right hands mirror it), world
metres, moved to each stream's camera frame with inv(T_world_from_camera), remapped to mano21 by name. HOT3D has
no thumb CMC landmark (its thumb starts at the MCP, "thumb intermediate"; the palm centre has no mano21 joint), so
mano21's `thumb1` is always invalid. 2D joints are the Fisheye624 projection (`camera_model` fisheye624,
`camera_params` the calibration's own numbers; `intrinsics` is null: no pinhole describes these images). A hand
is `{side}_valid` in a stream's row when it has an UmeTrack pose, the clip has its hand model and its modelled
visibility in that stream is above 0 (a hand with a pose that a stream does not see keeps its joints there, with
`{side}_valid` false: the challenge's ground truth has it all the same); a joint is valid where it is in front of
the camera. `{side}_bbox` is the
amodal box HOT3D gives for the stream. Meta keeps the MANO PCA `thetas`, `wrist_xform` and the clip's betas (no
MANO files needed to store them), the visibility, the crop camera and T_world_from_camera; one row per frame
(the first converted stream of 214-1, 1201-1, 1201-2) lists in `hot3d_entry` the hands the challenge's ground
truth has an entry for (those with a crop camera; write_annotations_files.py:94-138).
"""

from __future__ import annotations

import re
import tarfile
from collections import defaultdict
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Iterator

import numpy as np

from handdata.core import fisheye, linalg, umetrack
from handdata.core.context import Context
from handdata.core.converter import Unit, unit_id
from handdata.core.frames import Frames, Hand, ImageRef
from handdata.core.options import SourceOptions, option
from handdata.core.schema import SIDES
from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import parse, read_json
from handdata.io.paths import open_regular
from handdata.io.fields import Array, MapOf, Num, Optional, Record, Str, check

DATASET = "hot3d"
ROOT_HELP = "The HOT3D-Clips download (the folder holding train_aria/, train_quest3/, test_aria/, test_quest3/)."
LICENSE = ("HOT3D is distributed by Meta under the HOT3D license (non-commercial research; "
           "https://www.projectaria.com/datasets/hot3d/license/); it binds these shards.")
STREAM_ORDER = ("214-1", "1201-1", "1201-2")  # the first converted one carries the frame's challenge entry
RGB, MONO = ("214-1",), ("1201-1", "1201-2")
MEMBER = re.compile(r"^(?P<frame>\d{6})\.(?P<kind>image_(?P<stream>\d+-\d+)\.jpg|cameras\.json|hands\.json|"
                    r"hand_crops\.json|objects\.json|info\.json)$")
SHAPES = "__hand_shapes.json__"
MAX_MEMBER = 256 << 20  # bytes: no clip member is this large
FRAMES_PER_BATCH = 16  # frames whose images are held at once
POSE = Record(quaternion_wxyz=Array(((4,),), min=-1.01, max=1.01, norm=(0.99, 1.01)),  # a rotation: unit norm
              translation_xyz=Array(((3,),), min=-1e4, max=1e4))
CAMERA = Record(calibration=Record(label=Str(), image_width=Num(above=0, max=100_000),
                                   image_height=Num(above=0, max=100_000), projection_model_type=Str(),
                                   projection_params=Array(((15,), (16,)), min=-1e6, max=1e6)),
                T_world_from_camera=POSE)
UMETRACK = Record(joint_angles=Array(((20,), (22,)), min=-10, max=10), T_world_from_wrist=Optional(POSE),
                  wrist_xform=Optional(Array(((4, 4),), min=-1e4, max=1e4)))
HAND = Record(umetrack_pose=Optional(UMETRACK),
              mano_pose=Optional(Record(thetas=Array(((15,),), min=-100, max=100),
                                        wrist_xform=Array(((6,),), min=-1e4, max=1e4))),
              boxes_amodal=Optional(MapOf(Str(), Array(((4,),), min=-1e6, max=1e6))),
              visibilities_modeled=Optional(MapOf(Str(), Num(min=0, max=1))))
CROP = Record(T_world_from_crop_camera=POSE, crop_camera_fov=Num(above=0, max=2 * np.pi))
BETAS = Optional(Array(((10,),), min=-100, max=100))


class Split(str, Enum):
    train = "train"
    test = "test"


class Device(str, Enum):
    aria = "aria"
    quest3 = "quest3"
    all = "all"


class Streams(str, Enum):
    rgb = "rgb"
    slam = "slam"
    all = "all"


@dataclass(frozen=True)
class Options(SourceOptions):
    split: Split = option(Split.train, "Split to convert (the {split}_{device}/ folders).")
    device: Device = option(Device.all, "Aria, Quest 3 or both.")
    streams: Streams = option(Streams.all, "rgb (Aria 214-1), slam (the mono 1201-1, 1201-2) or all.")


@dataclass(frozen=True)
class ClipUnit:
    root: Path
    split: str
    device: str
    tar: Path
    streams: tuple[str, ...]
    tracks: tuple[str, ...] = ()  # the clip_splits.json splits that list the clip (train, test_ht_pose, ...)


def clip_tracks(root: Path) -> dict[tuple[str, int], tuple[str, ...]]:
    """(device, clip id) -> the splits of clip_splits.json that list it ({split: {"Aria"|"Quest3": [ids]}},
    scripts/write_annotations_files.py:55-65); {} when ROOT has no clip_splits.json."""
    path = root / "clip_splits.json"
    if not path.is_file():
        return {}
    value = read_json(path, "clip splits")
    if not isinstance(value, dict):
        raise HanddataError(path, None, "expected {split: {\"Aria\": [clip ids], \"Quest3\": [...]}}")
    out: dict[tuple[str, int], list[str]] = {}
    for split, devices in value.items():
        if not isinstance(devices, dict):
            raise HanddataError(path, split, "expected {\"Aria\": [clip ids], \"Quest3\": [...]}")
        for device, ids in devices.items():
            if not isinstance(ids, list) or not all(isinstance(i, int) for i in ids):
                raise HanddataError(path, f"{split}.{device}", "expected a list of integer clip ids")
            for i in ids:
                out.setdefault((str(device).lower(), i), []).append(str(split))
    return {k: tuple(sorted(v)) for k, v in out.items()}


def explain_empty(root: Path, options: Options) -> str | None:
    present = sorted(p.name for p in root.glob("*_*") if p.is_dir() and any(p.glob("clip-*.tar")))
    return f"the clip folders here: {', '.join(present)} (--split, --device)" if present else \
        f"{root} holds no clip-*.tar in train_aria/, train_quest3/, test_aria/ or test_quest3/"


def units(root: Path, options: Options, ctx: Context) -> list[Unit]:
    streams = {"rgb": RGB, "slam": MONO, "all": RGB + MONO}[options.streams.value]
    tracks = clip_tracks(root)
    out = []
    seen: dict[str, Path] = {}  # clip name -> its tar: one clip id is one recording (its sample ids are the clip's)
    for device in ("aria", "quest3") if options.device is Device.all else (options.device.value,):
        folder = root / f"{options.split.value}_{device}"
        wanted = tuple(s for s in STREAM_ORDER if s in streams and (device == "aria" or s in MONO))
        if not folder.is_dir() or not wanted:
            continue
        for tar in sorted(folder.glob("clip-*.tar")):
            if tar.is_symlink() or not tar.is_file():
                ctx.error(HanddataError(tar, None, "not a regular file (a link or a folder): refused"))
                continue
            if tar.stem in seen:
                ctx.error(HanddataError(tar, None, f"the clip id of {seen[tar.stem].relative_to(root)} too: one id is "
                                        "one recording (its sample ids would repeat); this one is not converted"))
                continue
            seen[tar.stem] = tar
            number = int(tar.stem.split("-")[-1]) if tar.stem.split("-")[-1].isdigit() else -1
            out.append(Unit(unit_id(device, tar.stem), ClipUnit(root, options.split.value, device, tar, wanted,
                                                                tracks.get((device, number), ()))))
    return out


def convert(unit: Unit, ctx: Context) -> Iterator[Frames]:
    job: ClipUnit = unit.payload
    try:
        file = open_regular(job.tar)
    except OSError as exc:
        raise HanddataError(job.tar, None, f"not a readable tar ({exc})") from None
    try:
        archive = tarfile.open(fileobj=file, mode="r:")  # random access: headers read, data only when asked
        provenance.note(job.tar)  # its members are read: size and mtime
    except (tarfile.TarError, OSError) as exc:
        file.close()
        raise HanddataError(job.tar, None, f"not a readable tar ({exc})") from None
    with file, archive:
        members = _members(archive, job.tar, ctx)
        model, betas = _shapes(archive, members.pop(SHAPES, None), job.tar)
        frames = sorted(k for k in members if k != SHAPES)
        for start in range(0, len(frames), FRAMES_PER_BATCH):
            rows = []
            for key in frames[start : start + FRAMES_PER_BATCH]:
                try:
                    rows += _frame_rows(archive, key, members[key], job, model, betas, ctx)
                except HanddataError as exc:
                    ctx.error(exc)
            if rows:
                yield _frames(rows, job)


def _members(archive: tarfile.TarFile, tar: Path, ctx: Context) -> dict:
    """frame key -> {kind: TarInfo}, and SHAPES -> TarInfo. Only regular files of the clip's own names are read."""
    out: dict = defaultdict(dict)
    try:
        infos = archive.getmembers()
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise HanddataError(tar, None, f"damaged tar ({exc})") from None
    for info in infos:
        if info.name == SHAPES and info.isfile():
            out[SHAPES] = info
            continue
        match = MEMBER.match(info.name)
        if match is None or not info.isfile():
            ctx.observe("tar_members_ignored")  # a link, a folder, or a name the clips never hold
            continue
        if info.size > MAX_MEMBER:
            raise HanddataError(tar, info.name, f"{info.size} bytes: larger than any clip member")
        out[match["frame"]][match["kind"]] = info
    return dict(out)


def _read(archive: tarfile.TarFile, info: tarfile.TarInfo, tar: Path) -> bytes:
    try:
        return archive.extractfile(info).read()
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise HanddataError(tar, info.name, f"unreadable ({exc})") from None


def _json(archive, info, tar: Path):
    return parse(_read(archive, info, tar), tar, info.name)


def _shapes(archive, info, tar: Path) -> tuple[umetrack.HandModel | None, list | None]:
    if info is None:
        return None, None  # a test_ht_shape clip: no hand model, so no joints
    data = _json(archive, info, tar)
    if not isinstance(data, dict):
        raise HanddataError(tar, SHAPES, "expected {\"mano\": betas, \"umetrack\": hand model}")
    betas = check(BETAS, data.get("mano"), tar, f"{SHAPES}: mano")
    model = umetrack.HandModel.from_json(data["umetrack"], f"{tar}: {SHAPES}") if data.get("umetrack") else None
    return model, None if betas is None else betas.tolist()


def _object(value, tar: Path, item: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise HanddataError(tar, item, "expected {stream: crop camera}")
    return value


def _matrix(pose: dict) -> np.ndarray:
    """4 x 4 from {quaternion_wxyz, translation_xyz}."""
    w, x, y, z = pose["quaternion_wxyz"] / linalg.norm(pose["quaternion_wxyz"])  # not np.linalg: a BLAS dot
    out = np.eye(4)
    out[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    out[:3, 3] = pose["translation_xyz"]
    return out


def _frame_rows(archive, key: str, parts: dict, job: ClipUnit, model, betas, ctx: Context) -> list[dict]:
    for needed in ("cameras.json", "hand_crops.json"):
        if needed not in parts:
            raise HanddataError(job.tar, f"{key}.{needed}", "missing (every clip frame has it)")
    cameras = _json(archive, parts["cameras.json"], job.tar)
    if not isinstance(cameras, dict):
        raise HanddataError(job.tar, f"{key}.cameras.json", "expected {stream: camera}")
    hands_json = _json(archive, parts["hands.json"], job.tar) if "hands.json" in parts else {}
    crops_json = _json(archive, parts["hand_crops.json"], job.tar)
    info = _json(archive, parts["info.json"], job.tar) if "info.json" in parts else {}
    for name, value in (("hands.json", hands_json), ("hand_crops.json", crops_json), ("info.json", info)):
        if not isinstance(value, dict):
            raise HanddataError(job.tar, f"{key}.{name}", "expected a JSON object")
    stamps = info.get("image_timestamps_ns") or {}
    if not isinstance(stamps, dict):
        raise HanddataError(job.tar, f"{key}.info.json", "image_timestamps_ns: expected {stream: nanoseconds}")
    where = f"{key}.hands.json"
    hands = {}
    for side in SIDES:
        raw = hands_json.get(side)
        hands[side] = check(HAND, raw, job.tar, f"{where}: {side}") if raw is not None else None
    crops = {side: {s: check(CROP, c, job.tar, f"{key}.hand_crops.json: {side}.{s}")
                    for s, c in _object(crops_json.get(side), job.tar, f"{key}.hand_crops.json: {side}").items()}
             for side in SIDES}
    world = {}
    for side, hand in hands.items():
        pose = hand and hand["umetrack_pose"]
        if pose is None or model is None:
            continue
        wrist = _matrix(pose["T_world_from_wrist"]) if pose["T_world_from_wrist"] is not None else pose["wrist_xform"]
        if wrist is None:
            raise HanddataError(job.tar, f"{where}: {side}.umetrack_pose", "neither T_world_from_wrist nor wrist_xform")
        world[side] = umetrack.landmarks(model, pose["joint_angles"][None], wrist[None], np.array([side == "right"]))[0]
    entry = [s for s in SIDES if crops[s] and s in world]
    rows = []
    streams = [s for s in job.streams if s in cameras]
    for stream in streams:
        image = parts.get(f"image_{stream}.jpg")
        if image is None:
            ctx.error(HanddataError(job.tar, f"{key}.image_{stream}.jpg", "missing (cameras.json names the stream)"))
            continue
        camera = check(CAMERA, cameras[stream], job.tar, f"{key}.cameras.json: {stream}")
        calibration = camera["calibration"]
        if "FISHEYE624" not in calibration["projection_model_type"].upper():
            raise HanddataError(job.tar, f"{key}.cameras.json: {stream}",
                                f"projection model {calibration['projection_model_type']!r}: only FISHEYE624 is known")
        world_from_camera = _matrix(camera["T_world_from_camera"])
        camera_from_world = linalg.rigid_inverse(world_from_camera)  # the toolkit's SE3 inverse, without LAPACK
        params = calibration["projection_params"]
        row = {"frame": int(key), "stream": stream, "image": _read(archive, image, job.tar),
               "size": (int(calibration["image_width"]), int(calibration["image_height"])), "params": params,
               "hands": {}, "meta": {"device": job.device, "clip_splits": list(job.tracks),
                                     "T_world_from_camera": world_from_camera.tolist(),
                                     "timestamp_ns": stamps.get(stream) if isinstance(stamps.get(stream), int) else None,
                                     "mano_betas": betas}}
        if stream == streams[0]:
            row["meta"]["hot3d_entry"] = entry
        ctx.observe(f"{stream}_frames")
        for side in SIDES:
            hand = hands[side]
            if hand is None:
                continue
            visibility = (hand["visibilities_modeled"] or {}).get(stream, 0.0)
            crop = crops[side].get(stream)
            row["meta"][side] = {
                "visibility": visibility,
                "mano_thetas": hand["mano_pose"]["thetas"].tolist() if hand["mano_pose"] else None,
                "mano_wrist_xform": hand["mano_pose"]["wrist_xform"].tolist() if hand["mano_pose"] else None,
                "crop_camera": None if crop is None else {
                    "T_world_from_crop_camera": _matrix(crop["T_world_from_crop_camera"]).tolist(),
                    "fov_rad": crop["crop_camera_fov"]}}
            if side in world:  # an annotated hand this stream has no crop camera for (visibility <= 0.1)
                ctx.observe(f"{stream}_hands_without_crop_camera", int(crop is None))
            if side not in world:
                continue
            # the pose is the source's in every stream; a stream that does not see the hand keeps it with
            # {side}_valid false (the challenge's entry has a ground truth whatever the visibility)
            points = linalg.transform(camera_from_world, world[side])  # world -> camera, m (core/linalg.py: no BLAS)
            joints, known = umetrack.to_mano21(points)
            uv = fisheye.project(joints, params)
            box = (hand["boxes_amodal"] or {}).get(stream)
            row["hands"][side] = {"joints_3d": np.where(known[:, None], joints, np.nan), "joints_2d": uv,
                                  "valid": known & np.isfinite(uv).all(1), "seen": visibility > 0,
                                  "bbox": box if box is not None else np.full(4, np.nan)}
            if visibility > 0:
                ctx.observe(f"{stream}_hands_umetrack")
                ctx.observe(f"{stream}_hands_mano", int(hand["mano_pose"] is not None))
        rows.append(row)
    return rows


def _frames(rows: list[dict], job: ClipUnit) -> Frames:
    n = len(rows)
    hands = {}
    for side in SIDES:
        def get(key, default, side=side):
            return [r["hands"][side][key] if side in r["hands"] else default for r in rows]

        hands[side] = Hand(valid=np.array([side in r["hands"] and r["hands"][side]["seen"] for r in rows]),
                           joints_3d=np.stack(get("joints_3d", np.full((21, 3), np.nan))),
                           joints_2d=np.stack(get("joints_2d", np.full((21, 2), np.nan))),
                           joints_valid=np.stack(get("valid", np.zeros(21, bool))),
                           bbox=np.stack(get("bbox", np.full(4, np.nan))))
    rel = job.tar.relative_to(job.root)
    return Frames(dataset=DATASET, split=job.split, sequence=job.tar.stem, camera=[r["stream"] for r in rows],
                  frame=np.array([r["frame"] for r in rows], np.int64),
                  images=[ImageRef(f"{rel}#{r['frame']:06d}.image_{r['stream']}.jpg", data=r["image"]) for r in rows],
                  hands=hands, intrinsics=np.full((n, 4), np.nan), camera_model="fisheye624",
                  camera_params=[r["params"].tolist() for r in rows], meta=[r["meta"] for r in rows],
                  expected_size=np.array([r["size"] for r in rows]), expected_size_note="(cameras.json's image size)",
                  label_file=job.tar)
