"""handdata.tools.scene: ARCTIC's object posed per row against the split file's own bbox3d, hands as trimesh scenes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

import handdata
from handdata.converters import arctic
from handdata.io.errors import HanddataError
from handdata.converters import convert
from handdata.tools.scene import arctic_object, hand_meshes, pose_arctic_points, row_scene


def _meta(row) -> dict:
    return row["meta"] if isinstance(row["meta"], dict) else json.loads(row["meta"])


@pytest.fixture(scope="module")
def arctic_rows(arctic_sample, tmp_path_factory):
    out = {}
    for protocol in ("p2", "p1"):
        path = tmp_path_factory.mktemp(f"scene_{protocol}") / "out"
        convert("arctic", arctic_sample.root, path, arctic.Options(protocol=protocol), workers=1)
        out[protocol] = handdata.open(path, decode=False)
    return out


@pytest.mark.parametrize("protocol", ["p2", "p1"])
def test_posed_template_corners_equal_the_split_files_bbox3d(arctic_sample, arctic_rows, protocol):
    """bbox3d (cam_coord, 8 top then 8 bottom corners, metres) is what ARCTIC's processing made of the pose; the
    row's meta["object"] applied to object_params.json's corners must land on it, in every view."""
    split = np.load(arctic_sample.root / "splits" / f"{protocol}_train.npy", allow_pickle=True).item()  # our own file
    checked = 0
    for row in arctic_rows[protocol]:
        meta = _meta(row)
        if row["sequence"] not in split["data_dict"]:
            continue
        pose = meta["object"]
        assert pose["name"] == row["sequence"].split("/")[1].split("_")[0]
        params = json.loads((arctic_sample.root / "meta" / "object_vtemplates" / pose["name"] /
                             "object_params.json").read_text())
        corners = np.concatenate([params["bbox_top"], params["bbox_bottom"]])
        is_top = np.arange(16) < 8
        expected = split["data_dict"][row["sequence"]]["cam_coord"]["bbox3d"][meta["vidx"], int(row["camera"])]
        np.testing.assert_allclose(pose_arctic_points(corners, is_top, pose), expected, atol=2e-5)
        checked += 1
    assert checked > 10


def test_the_object_mesh_and_a_glb(arctic_sample, arctic_rows, tmp_path):
    row = next(iter(arctic_rows["p2"]))
    meta = _meta(row)
    mesh = arctic_object(arctic_sample.root, meta["object"])
    template = trimesh.load(arctic_sample.root / "meta/object_vtemplates" / meta["object"]["name"] / "mesh.obj",
                            process=False, force="mesh")
    assert mesh.vertices.shape == template.vertices.shape and (mesh.faces == template.faces).all()
    bottom = np.array(json.loads((arctic_sample.root / "meta/object_vtemplates" / meta["object"]["name"] /
                                  "parts.json").read_text()), bool)
    distances = np.linalg.norm(mesh.vertices[bottom][:, None] - mesh.vertices[bottom][None], axis=-1)
    np.testing.assert_allclose(distances, np.linalg.norm(template.vertices[bottom][:, None] -
                                                         template.vertices[bottom][None], axis=-1) / 1000, atol=1e-9)
    scene = row_scene(row, arctic_sample.root)
    assert "object" in scene.geometry and len(scene.geometry) == 1 + 41 * (row["right_valid"] + row["left_valid"])
    scene.export(tmp_path / "row.glb")
    loaded = trimesh.load(tmp_path / "row.glb")
    assert len(loaded.geometry) == len(scene.geometry)
    np.testing.assert_allclose(loaded.bounds, scene.bounds, atol=1e-5)


def test_hand_meshes_follow_the_skeleton():
    joints = np.cumsum(np.full((21, 3), 0.01), axis=0)
    parts = hand_meshes(joints)
    assert len(parts) == 21 + 20  # a sphere a joint, a cylinder a bone
    np.testing.assert_allclose(parts[5].centroid, joints[5], atol=1e-4)
    joints[3] = np.nan
    assert len(hand_meshes(joints)) == 20 + 20 - 2  # the joint and its two bones left out


def test_bad_templates_are_named(arctic_sample, tmp_path):
    pose = {"name": "box", "articulation_rad": 0.1, "rot_cam": [0, 0, 0], "trans_cam_m": [0, 0, 0.5]}
    with pytest.raises(HanddataError, match="mesh.obj: missing"):
        arctic_object(tmp_path, pose)
    with pytest.raises(HanddataError, match="leaves the dataset root"):
        arctic_object(arctic_sample.root, dict(pose, name="../../etc"))
