"""Writes a tiny ARCTIC tree in the release's layout, for tests, benchmarks and the demo.

Layout and array shapes follow the real download (formats/arctic_and_wildhands.md §1-5):
  meta/misc.json, splits_json/protocol_{p1,p2}.json, splits/{p1,p2}_{train,val}.npy (a pickled dict with
  data_dict[seq] = {cam_coord, 2d, bbox, params} at their real keys and shapes, and imgnames),
  optionally processed/<sid>/<seq>.npy, cropped_images/ and images/ <sid>/<seq>/<view>/NNNNN.jpg.
The GT is geometrically consistent: one synthetic two-hand motion in a world frame, seen by a moving ego camera
(view 0) and 8 static allocentric cameras, projected with each camera's K; every image shows the hand skeleton
where its stored 2D joints are. Test sequences (hidden GT in the real release) are listed, never written.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from handdata.core import linalg
from handdata.core.joints import MANO21_NAMES, SKELETON_EDGES

SAMPLE_SPLITS = {
    "train": ["s01/box_grab_01", "s01/laptop_use_02"],
    "val": ["s05/box_use_01"],
    "test": ["s03/mixer_use_01"],
}
SUBJECTS = {"s01": 2, "s03": 1, "s05": 1}  # sid -> ioi_offset (> 0: images lead the mocap by a frame or two)
EGO_SIZE = (2800, 2000)  # (w, h) ARCTIC's egocentric frames
ALLO_SIZE = (1280, 960)  # (w, h) sample allocentric size (the real one is read from misc.json)
NUM_VIEWS = 9  # 0 ego, 1-8 allocentric; point arrays add slot 9 (distorted ego)
EGO_DIST = np.array([-0.28, 0.09, 0.0006, -0.0004, -0.012, 0.0, 0.0, 0.0])  # k1 k2 p1 p2 k3 k4 k5 k6
# imgname prefixes: build_split's, the downloaded files' (UNVERIFIED), and the released p1_val's
IMGNAME_PREFIXES = ("./arctic_data/data/images", "./data/arctic_data/data/images", "./arctic_data/images")


@dataclass
class ArcticSample:
    root: Path
    sequences: dict[str, dict] = field(default_factory=dict)  # "s01/box_grab_01" -> the processed dict
    misc: dict = field(default_factory=dict)
    splits: dict[str, list[str]] = field(default_factory=dict)


def canonical_hand(side: str) -> np.ndarray:
    """A plausible (21, 3) hand in mano21 order, metres, in a hand frame (fingers along -y); left = mirrored."""
    bases = {"index": (0.025, -0.085, 0.0), "middle": (0.005, -0.09, 0.0), "ring": (-0.015, -0.085, 0.0),
             "pinky": (-0.032, -0.075, 0.0), "thumb": (0.03, -0.025, 0.012)}
    lengths = {"thumb": (0.035, 0.03, 0.025)}
    joints = np.zeros((21, 3))
    for finger, base in bases.items():
        base = np.array(base)
        direction = base / linalg.norm(base)
        curl = np.array([0.0, 0.0, 0.35])
        points = [base]
        for segment in lengths.get(finger, (0.04, 0.025, 0.02)):
            direction = direction + curl
            direction /= linalg.norm(direction)
            points.append(points[-1] + segment * direction)
        for k, point in enumerate(points, start=1):
            joints[MANO21_NAMES.index(f"{finger}{k}")] = point
    if side == "left":
        joints[:, 0] *= -1
    return joints


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis_angle, dtype=np.float64))[0]


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """4x4 world -> camera (OpenCV axes) for a camera at `eye` looking at `target`."""
    z = (target - eye) / linalg.norm(target - eye)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -linalg.matmul(R, eye)
    return T


def _camera_matrix(f: float, size: tuple[int, int], offset=(0.0, 0.0)) -> np.ndarray:
    return np.array([[f, 0, size[0] / 2 + offset[0]], [0, f, size[1] / 2 + offset[1]], [0, 0, 1]])


def make_misc(rng: np.random.Generator) -> dict:
    centre = np.array([0.0, 0.0, 0.5])
    misc = {}
    for sid, ioi in SUBJECTS.items():
        world2cam, intris = [], []
        for i in range(8):
            angle = 2 * np.pi * i / 8 + 0.1 * rng.standard_normal()
            eye = centre + np.array([1.1 * np.cos(angle), -0.4 - 0.1 * rng.random(), 1.1 * np.sin(angle)])
            world2cam.append(_look_at(eye, centre).tolist())
            intris.append(_camera_matrix(900 + 50 * rng.random(), ALLO_SIZE, rng.normal(0, 8, 2)).tolist())
        misc[sid] = {"gender": "female" if sid != "s03" else "male", "ioi_offset": ioi,
                     "world2cam": world2cam, "intris_mat": intris,
                     "image_size": [list(EGO_SIZE)] + [list(ALLO_SIZE)] * 8}
    return misc


def make_sequence(misc_subject: dict, num_frames: int, rng: np.random.Generator, tiled_shape: bool = True,
                  object_name: str = "box", object_rng: np.random.Generator | None = None) -> dict:
    """A processed sequence dict (processing.py::process_seq output minus world_coord) with real keys and shapes.
    The object moves too (its own generator, so the hands' draws stay as they were): params obj_arti, obj_rot,
    obj_trans (mm), cam_coord.obj_rot_cam and bbox3d are consistent with the template of `object_name`."""
    T = num_frames
    t = np.linspace(0, 1, T)[:, None]
    K_ego = _camera_matrix(1450 + 30 * rng.random(), EGO_SIZE, rng.normal(0, 10, 2))
    world = {}
    for side, base in (("right", np.array([0.08, 0.05, 0.45])), ("left", np.array([-0.09, 0.06, 0.5]))):
        hand = canonical_hand(side)
        spin = rng.normal(0, 0.4, 3)
        world[side] = np.stack([linalg.transform(_rotation(spin * ti), hand) + base + 0.03 * np.sin(6 * ti + np.arange(3))
                                for ti in t[:, 0]])
    world2ego = np.repeat(np.eye(4)[None], T, axis=0)
    world2ego[:, :3, 3] = 0.01 * np.sin(3 * t + np.array([0.0, 1.0, 2.0]))
    cams = [world2ego] + [np.repeat(np.asarray(m)[None], T, axis=0) for m in misc_subject["world2cam"]]
    Ks = [np.repeat(K_ego[None], T, 0)] + [np.repeat(np.asarray(k)[None], T, 0) for k in misc_subject["intris_mat"]]

    def to_cam(points: np.ndarray, view: int) -> np.ndarray:  # (T, J, 3) world -> camera of `view`
        return linalg.transform(cams[view], points)

    def to_px(points_cam: np.ndarray, view: int) -> np.ndarray:
        uvw = linalg.transform(Ks[view], points_cam)
        return uvw[..., :2] / uvw[..., 2:]

    def distorted_px(points_cam: np.ndarray) -> np.ndarray:
        out = np.empty(points_cam.shape[:-1] + (2,))
        for i in range(T):
            out[i] = cv2.projectPoints(points_cam[i], np.zeros(3), np.zeros(3), K_ego, EGO_DIST)[0][:, 0]
        return out

    cam_coord, two_d = {}, {}
    for side in ("right", "left"):
        per_view = [to_cam(world[side], v) for v in range(NUM_VIEWS)]
        cam_coord[f"joints.{side}"] = np.stack(per_view + [per_view[0]], axis=1).astype(np.float32)
        px = [to_px(per_view[v], v) for v in range(NUM_VIEWS)] + [distorted_px(per_view[0])]
        two_d[f"joints.{side}"] = np.stack(px, axis=1).astype(np.float32)
    for key, count in (("bbox3d", 16), ("kp3d", 32), ("joints.smplx", 127)):
        cam_coord[key] = rng.normal(0, 0.1, (T, 10, count, 3)).astype(np.float32)
        two_d[key] = rng.normal(500, 100, (T, 10, count, 2)).astype(np.float32)
    for key in ("rot_r_cam", "rot_l_cam", "obj_rot_cam"):  # obj_rot_cam (and bbox3d, obj_*) are replaced by
        cam_coord[key] = rng.normal(0, 1, (T, NUM_VIEWS, 3)).astype(np.float32)  # _move_object: drawn to keep the draws
    for key in ("is_valid", "right_valid", "left_valid"):
        flags = np.ones((T, NUM_VIEWS), dtype=np.int64)
        flags[rng.random((T, NUM_VIEWS)) < (0.08 if key == "is_valid" else 0.15)] = 0
        cam_coord[key] = flags
    # Deterministic gaps on top of the random ones: rows 10-12 are inside the split's frames for ioi <= 3.
    cam_coord["right_valid"][10, :] = 0
    cam_coord["left_valid"][11, :] = 0
    cam_coord["is_valid"][12, :] = 0
    # bbox: view 0 fixed on the whole ego frame; views 1-8 a >= 600 px square on the projected hands' centre.
    bbox = np.zeros((T, NUM_VIEWS, 3), dtype=np.float32)
    bbox[:, 0] = (EGO_SIZE[0] / 2, EGO_SIZE[1] / 2, EGO_SIZE[0] / 200)
    for v in range(1, NUM_VIEWS):
        centre = (two_d["joints.right"][:, v].mean(1) + two_d["joints.left"][:, v].mean(1)) / 2
        bbox[:, v, :2] = centre
        bbox[:, v, 2] = 3.0 + 0.2 * rng.random(T)
    shape_r, shape_l = rng.normal(0, 1, 10), rng.normal(0, 1, 10)
    params = {
        "rot_r": rng.normal(0, 1, (T, 3)), "trans_r": rng.normal(0, 0.1, (T, 3)),
        "rot_l": rng.normal(0, 1, (T, 3)), "trans_l": rng.normal(0, 0.1, (T, 3)),
        "pose_r": rng.normal(0, 0.3, (T, 45)), "pose_l": rng.normal(0, 0.3, (T, 45)),
        "shape_r": np.tile(shape_r, (T, 1)) if tiled_shape else shape_r,
        "shape_l": np.tile(shape_l, (T, 1)) if tiled_shape else shape_l,
        "fitting_err_r": rng.random(T), "fitting_err_l": rng.random(T),
        "smplx_transl": rng.normal(0, 1, (T, 3)), "smplx_global_orient": rng.normal(0, 1, (T, 3)),
        "smplx_body_pose": rng.normal(0, 1, (T, 63)), "smplx_jaw_pose": np.zeros((T, 3)),
        "smplx_leye_pose": np.zeros((T, 3)), "smplx_reye_pose": np.zeros((T, 3)),
        "smplx_left_hand_pose": rng.normal(0, 1, (T, 45)), "smplx_right_hand_pose": rng.normal(0, 1, (T, 45)),
        "obj_arti": rng.random(T), "obj_rot": rng.normal(0, 1, (T, 3)), "obj_trans": rng.normal(0, 100, (T, 3)),
        "world2ego": world2ego, "dist": np.tile(EGO_DIST, (T, 1)), "K_ego": np.repeat(K_ego[None], T, axis=0),
    }
    params = {k: np.asarray(v, dtype=np.float32) for k, v in params.items()}
    _move_object(object_template(object_name), t[:, 0], cams, to_px, distorted_px, cam_coord, two_d, params,
                 object_rng or np.random.default_rng(0))
    return {"cam_coord": cam_coord, "2d": two_d, "bbox": bbox, "params": params}


def object_template(name: str) -> dict:
    """A two-part articulated template in ARCTIC's layout (mm): a base and a lid, the lid turning about z.
    parts: True for a base vertex, False for a lid vertex (common/object_tensors.py: parts + 1 == 1 is the top)."""
    size = {"box": (120, 80, 50), "laptop": (300, 200, 15), "mixer": (90, 90, 160)}.get(name, (100, 100, 60))
    w, d, h = (x / 2 for x in size)

    def cuboid(z0, z1, x0=-w, x1=w):
        corners = np.array([[x, y, z] for z in (z0, z1) for y in (-d, d) for x in (x0, x1)], float)
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        faces = [f for a, b, c, e in quads for f in ((a, b, c), (a, c, e))]
        return corners, np.array(faces)

    bottom, faces = cuboid(-2 * h, 0.0)
    top, _ = cuboid(0.0, 0.25 * h, x0=-w, x1=w * 0.9)
    vertices = np.concatenate([top, bottom])
    return {"name": name, "vertices": vertices, "faces": np.concatenate([faces, faces + 8]),
            "parts": [False] * 8 + [True] * 8, "bbox_top": top, "bbox_bottom": bottom}


def _arti_rotation(angle: float) -> np.ndarray:
    return _rotation(np.array([0.0, 0.0, -1.0]) * angle)  # about z = (0, 0, -1) (object_tensors.py z_axis)


def _move_object(template: dict, t: np.ndarray, cams: list, to_px, distorted_px, cam_coord: dict, two_d: dict,
                 params: dict, rng: np.random.Generator) -> None:
    """Object motion in the world, then what ARCTIC's processing makes of it per view (formats §3.3, §4.1).
    Products through core/linalg.py, as everywhere in the samples: what they write must not depend on the CPU."""
    T = len(t)
    arti = 0.3 + 0.5 * (0.5 + 0.5 * np.sin(2 * np.pi * t + rng.uniform(0, 6)))
    rot = rng.normal(0, 0.4, 3)[None] + np.outer(t, rng.normal(0, 0.5, 3))
    trans_mm = np.array([0.0, 80.0, 520.0])[None] + 30 * np.sin(4 * t[:, None] + np.arange(3))
    corners = np.zeros((T, 16, 3))
    rot_cam = np.zeros((T, NUM_VIEWS, 3))
    for i in range(T):
        R = _rotation(rot[i])
        lid = linalg.transform(_arti_rotation(arti[i]), template["bbox_top"])
        corners[i] = (linalg.transform(R, np.concatenate([lid, template["bbox_bottom"]])) + trans_mm[i]) / 1000  # world, m
        for v in range(NUM_VIEWS):
            rot_cam[i, v] = cv2.Rodrigues(linalg.matmul(cams[v][i, :3, :3], R))[0][:, 0]
    per_view = [linalg.transform(cams[v], corners) for v in range(NUM_VIEWS)]
    cam_coord["bbox3d"] = np.stack(per_view + [per_view[0]], axis=1).astype(np.float32)
    two_d["bbox3d"] = np.stack([to_px(per_view[v], v) for v in range(NUM_VIEWS)] + [distorted_px(per_view[0])],
                               axis=1).astype(np.float32)
    cam_coord["obj_rot_cam"] = rot_cam.astype(np.float32)
    params.update(obj_arti=arti.astype(np.float32), obj_rot=rot.astype(np.float32),
                  obj_trans=trans_mm.astype(np.float32))


def write_object_templates(root: Path, names: set[str]) -> None:
    """meta/object_vtemplates/<name>/{mesh.obj, parts.json, object_params.json} and meta/object_meta.json."""
    meta = {}
    for name in sorted(names):
        template = object_template(name)
        folder = root / "meta" / "object_vtemplates" / name
        folder.mkdir(parents=True, exist_ok=True)
        lines = [f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in template["vertices"]]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in template["faces"]]
        (folder / "mesh.obj").write_text("\n".join(lines) + "\n")
        (folder / "parts.json").write_text(json.dumps(template["parts"]))
        (folder / "object_params.json").write_text(json.dumps({
            "bbox_top": template["bbox_top"].tolist(), "bbox_bottom": template["bbox_bottom"].tolist(),
            "keypoints_top": template["bbox_top"].tolist(), "keypoints_bottom": template["bbox_bottom"].tolist(),
            "mocap_top": template["bbox_top"][:4].tolist(), "mocap_bottom": template["bbox_bottom"][:4].tolist()}))
        meta[name] = {"diameter": float(linalg.norm(np.ptp(template["vertices"], axis=0)) / 1000)}
    (root / "meta" / "object_meta.json").write_text(json.dumps(meta))


@functools.cache
def _noise_field(w: int, h: int) -> np.ndarray:
    rng = np.random.default_rng(w * 7919 + h)
    fine = rng.normal(0, 10, (h + 64, w + 64, 3))
    coarse = cv2.GaussianBlur(rng.normal(0, 60, (h + 64, w + 64, 3)), (0, 0), 6)
    return (fine + coarse).astype(np.float32)


def draw_hands(size: tuple[int, int], joints_2d: dict[str, np.ndarray], rng: np.random.Generator,
               texture: bool) -> np.ndarray:
    """A BGR image of `size` (w, h) with each hand's skeleton drawn at its (21, 2) pixel joints."""
    w, h = size
    ramp = np.linspace(60, 180, w, dtype=np.float32)[None, :, None]
    image = np.broadcast_to(ramp, (h, w, 3)).copy()
    if texture:  # camera-like noise, so that JPEG sizes resemble real frames (a shifted window of one field)
        field = _noise_field(w, h)
        dx, dy = rng.integers(0, 64, 2)
        image += field[dy : dy + h, dx : dx + w]
    image = np.clip(image, 0, 255).astype(np.uint8)
    thickness = max(1, w // 300)
    for side, color in (("right", (40, 40, 230)), ("left", (230, 120, 40))):
        uv = joints_2d[side]
        if not np.isfinite(uv).all():
            continue
        for a, b in SKELETON_EDGES:
            cv2.line(image, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)), color,
                     thickness, cv2.LINE_AA)
        for point in uv:
            cv2.circle(image, tuple(np.round(point).astype(int)), thickness + 1, (255, 255, 255), -1)
    return image


def stored_joints_2d(seq: dict, vidx: int, view: int, image_set: str) -> tuple[dict, tuple[int, int]]:
    """The 2D joints as they appear in the stored image (ARCTIC's crop_images.py transform) and its size."""
    joints = {s: seq["2d"][f"joints.{s}"][vidx, view].astype(np.float64) for s in ("right", "left")}
    if image_set == "full":
        return joints, (EGO_SIZE if view == 0 else ALLO_SIZE)
    if view == 0:
        return {s: j * 0.3 for s, j in joints.items()}, (int(EGO_SIZE[0] * 0.3), int(EGO_SIZE[1] * 0.3))
    cx, cy, scale = seq["bbox"][vidx, view].astype(np.float64)
    side = 1.5 * 200 * scale
    return {s: (j - (cx - side / 2, cy - side / 2)) * 1000 / side for s, j in joints.items()}, (1000, 1000)


def write_arctic_sample(root: str | Path, *, num_frames: int = 36, splits: dict[str, list[str]] | None = None,
                        protocols: tuple[str, ...] = ("p1", "p2"), image_sets: tuple[str, ...] = ("cropped", "full"),
                        processed: bool = False, texture: bool = False, jpeg_quality: int = 90,
                        seed: int = 0) -> ArcticSample:
    """Write the tree under `root` (ARCTIC's arctic_data/data) and return what was written."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    splits = splits or SAMPLE_SPLITS
    sample = ArcticSample(root, misc=make_misc(rng), splits=splits)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "misc.json").write_text(json.dumps(sample.misc))
    (root / "splits_json").mkdir(exist_ok=True)
    for protocol in ("p1", "p2"):
        (root / "splits_json" / f"protocol_{protocol}.json").write_text(json.dumps(splits))
    sequences = sorted({s for seqs in splits.values() for s in seqs})
    for i, seq in enumerate(sequences):
        sid, name = seq.split("/")
        # shape_r/shape_l (T, 10), as processing.py tiles them (the official loaders index them by frame)
        sample.sequences[seq] = make_sequence(sample.misc[sid], num_frames, rng,
                                              object_name=name.split("_")[0],
                                              object_rng=np.random.default_rng([seed, i]))
    write_object_templates(root, {seq.split("/")[1].split("_")[0] for seq in sequences})
    if processed:
        for seq, data in sample.sequences.items():
            path = root / "processed" / f"{seq}.npy"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, data)
    quality = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
    written: set[str] = set()
    for protocol in protocols:
        written_sequences = 0
        views = [0] if protocol == "p2" else list(range(1, 9))
        for split, seqs in splits.items():
            if split == "test":  # the test GT is hidden in the real release
                continue
            imgnames = []
            for k, seq in enumerate(seqs):
                sid = seq.split("/")[0]
                T = sample.sequences[seq]["params"]["pose_r"].shape[0]
                prefix = IMGNAME_PREFIXES[written_sequences % len(IMGNAME_PREFIXES)]  # each form in turn
                written_sequences += 1
                for number in range(10, T - 10):  # split.py::glob_fnames
                    for view in views:
                        imgnames.append(f"{prefix}/{seq}/{view}/{number:05d}.jpg")
                        vidx = number - sample.misc[sid]["ioi_offset"]
                        for image_set in image_sets:
                            rel = f"{'cropped_images' if image_set == 'cropped' else 'images'}/{seq}/{view}/{number:05d}.jpg"
                            if rel in written:
                                continue
                            joints, size = stored_joints_2d(sample.sequences[seq], vidx, view, image_set)
                            path = root / rel
                            path.parent.mkdir(parents=True, exist_ok=True)
                            cv2.imwrite(str(path), draw_hands(size, joints, rng, texture), quality)
                            written.add(rel)
            data_dict = {seq: sample.sequences[seq] for seq in seqs}
            (root / "splits").mkdir(exist_ok=True)
            np.save(root / "splits" / f"{protocol}_{split}.npy", {"data_dict": data_dict, "imgnames": imgnames})
    return sample


def zip_images(root: str | Path, image_set: str = "cropped", keep: bool = False) -> list[Path]:
    """Pack the written images as the release ships them: `<set>_zips/<sid>/<seq>.zip` holding `<view>/<n>.jpg`
    (arctic@49f3eb4 scripts_data/unzip_download.py:60-82 extracts each into `<set>/<sid>/<seq>/`), stored
    uncompressed (JPEGs); the extracted folders are removed unless `keep`."""
    import shutil
    import zipfile

    root = Path(root)
    folder = "cropped_images" if image_set == "cropped" else "images"
    written = []
    for seq_dir in sorted(p for p in (root / folder).glob("*/*") if p.is_dir()):
        target = root / f"{folder}_zips" / seq_dir.parent.name / f"{seq_dir.name}.zip"
        target.parent.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(target, "w", zipfile.ZIP_STORED) as archive:
            for image in sorted(seq_dir.rglob("*.jpg")):
                archive.write(image, image.relative_to(seq_dir).as_posix())
        written.append(target)
        if not keep:
            shutil.rmtree(seq_dir)
    return written
