"""3D views of a row with trimesh: hands as joint spheres and bone cylinders, and ARCTIC's object posed from its
template, all in the row's camera frame (metres). `scene.export("hand.glb")` writes a GLB any viewer opens.

ARCTIC's object (common/object_tensors.py): the template `meta/object_vtemplates/<name>/mesh.obj` is in mm;
`parts.json` marks each vertex (false: the top part, which articulates; true: the bottom); the top turns by the
articulation angle about z = (0, 0, -1); then X_cam = R(rot_cam) X + trans_cam. The converter stores rot_cam and
trans_cam_m per row in `meta["object"]`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import trimesh

from handdata.io.errors import HanddataError
from handdata.core.joints import SKELETON_EDGES
from handdata.io.jsonfiles import read_json
from handdata.io.paths import inside, regular_file
from handdata.dataset.rows import meta as row_meta

SIDE_COLORS = {"right": (220, 60, 60, 255), "left": (60, 110, 220, 255)}
OBJECT_COLOR = (200, 200, 200, 255)


def hand_meshes(joints_3d: np.ndarray, color=(220, 60, 60, 255), radius: float = 0.006) -> list[trimesh.Trimesh]:
    """A (21, 3) mano21 hand (m) as spheres at the joints and cylinders along the bones (NaN joints left out)."""
    parts = []
    finite = np.isfinite(joints_3d).all(1)
    for j in np.nonzero(finite)[0]:
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        sphere.apply_translation(joints_3d[j])
        parts.append(sphere)
    for a, b in SKELETON_EDGES:
        if finite[a] and finite[b] and np.linalg.norm(joints_3d[b] - joints_3d[a]) > 1e-6:
            parts.append(trimesh.creation.cylinder(radius=radius * 0.55, segment=[joints_3d[a], joints_3d[b]]))
    for part in parts:
        part.visual.face_colors = color
    return parts


def row_scene(row: dict, arctic_root: str | Path | None = None) -> trimesh.Scene:
    """A row's hands (and, for ARCTIC rows with `arctic_root`, its object) as one scene in the camera frame."""
    scene = trimesh.Scene()
    for side, color in SIDE_COLORS.items():
        joints = row.get(f"{side}_joints_3d")
        if row.get(f"{side}_valid") and joints is not None:
            for k, mesh in enumerate(hand_meshes(np.asarray(joints, dtype=np.float64), color)):
                scene.add_geometry(mesh, geom_name=f"{side}_{k}")
    meta = row_meta(row)
    if arctic_root is not None and meta.get("object"):
        scene.add_geometry(arctic_object(arctic_root, meta["object"]), geom_name="object")
    return scene


def pose_arctic_points(points_mm: np.ndarray, is_top: np.ndarray, pose: dict) -> np.ndarray:
    """Template points (N, 3) in mm -> the row's camera frame in metres (module docstring)."""
    points = np.asarray(points_mm, dtype=np.float64) / 1000.0
    arti = cv2.Rodrigues(np.array([0.0, 0.0, -1.0]) * float(pose["articulation_rad"]))[0]
    points = np.where(np.asarray(is_top, bool)[:, None], points @ arti.T, points)
    rotation = cv2.Rodrigues(np.asarray(pose["rot_cam"], dtype=np.float64))[0]
    return points @ rotation.T + np.asarray(pose["trans_cam_m"], dtype=np.float64)


def arctic_object(arctic_root: str | Path, pose: dict) -> trimesh.Trimesh:
    """The object of an ARCTIC row (`meta["object"]`), posed in that row's camera frame."""
    folder = inside(Path(arctic_root) / "meta" / "object_vtemplates", str(pose["name"]), None)
    mesh_path, parts_path = folder / "mesh.obj", folder / "parts.json"
    try:  # regular files inside the ARCTIC root (handdata.io.paths), then read
        mesh_path, parts_path = (regular_file(path, arctic_root) for path in (mesh_path, parts_path))
    except FileNotFoundError as exc:
        raise HanddataError(exc.filename, None, "missing (ARCTIC's meta/object_vtemplates)") from None
    try:
        mesh = trimesh.load(mesh_path, process=False, force="mesh")
        parts = np.array(read_json(parts_path, "object part flags", root=arctic_root), dtype=bool)
    except (ValueError, OSError) as exc:
        raise HanddataError(folder, None, f"unreadable template ({exc})") from None
    if parts.shape != (len(mesh.vertices),):
        raise HanddataError(parts_path, None, f"{parts.shape[0]} flags for {len(mesh.vertices)} vertices")
    posed = trimesh.Trimesh(pose_arctic_points(mesh.vertices, ~parts, pose), mesh.faces, process=False)
    posed.visual.face_colors = OBJECT_COLOR
    return posed
