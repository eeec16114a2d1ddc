"""HO-3D / H2O-3D converter: rows against shreyashampali/ho3d's own reading of the same trees, the OpenGL -> OpenCV
flip, the evaluation split's root joint and box, the unannotated frame, png before jpg, bad pickles named.

The literals come from shreyashampali/ho3d@2fd6ee1 utils/vis_utils.py (read_RGB_img, read_annotation,
project_3D_points with is_OpenGL_coords=True), driven as vis_HO3D.py and vis_H2O3D.py drive them, run out of tree
on the trees handdata.samples.ho3d writes (seed 0). Stand-in: the visualisers' forwardKinematics (MANO's licensed
model) was replaced by the pickle's own {,right,left}HandJoints3D, the joints every loader trains on.
"""

from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pytest

import handdata
from handdata.converters import ho3d
from handdata.core.joints import HO3D21_NAMES, MANO21_NAMES
from handdata.converters import convert
from handdata.io.errors import HanddataError
from handdata.samples.ho3d import write_ho3d_sample

OFFICIAL = {  # (release, split, line): (image the reader picks, annotated, camMat fx fy cx cy, {side: (wrist OpenGL m, uv of joints 0, 4, 20 (eval: 0), box)})
    ('ho3d', 'train', 'ABF10/0002'): ('train/ABF10/rgb/0002.jpg', True, [614.627, 614.101, 320.262, 238.469],
        {'right': ([0.06, 0.0038884, -0.5235193], [[390.7038, 233.9078], [396.5739, 128.3356], [320.3493, 82.0051]], None)}),
    ('ho3d', 'train', 'ABF10/0006'): ('train/ABF10/rgb/0006.jpg', False, [615.627, 615.101, 319.262, 239.469],
        {}),
    ('ho3d', 'train', 'ABF10/0010'): ('train/ABF10/rgb/0010.jpg', True, [616.627, 616.101, 318.262, 240.469],
        {'right': ([0.06, 0.0153187, -0.499654], [[392.3085, 221.5802], [398.479, 110.6052], [318.3535, 63.6124]], None)}),
    ('ho3d', 'train', 'MC1/0002'): ('train/MC1/rgb/0002.png', True, [615.627, 615.101, 319.262, 239.469],
        {'right': ([0.06, 0.0146691, -0.55282], [[386.0787, 223.1473], [391.6468, 123.0079], [319.3452, 79.3274]], None)}),
    ('ho3d', 'train', 'MC1/0006'): ('train/MC1/rgb/0006.png', True, [616.627, 616.101, 318.262, 240.469],
        {'right': ([0.06, 0.006898, -0.5107582], [[390.6987, 232.1483], [396.735, 123.586], [318.3516, 76.529]], None)}),
    ('ho3d', 'evaluation', 'MPM10/0002'): ('evaluation/MPM10/rgb/0002.jpg', True, [614.627, 614.101, 320.262, 238.469],
        {'right': ([0.06, 0.0089757, -0.5632486], [[385.7351, 228.6829]], [308.3436, 54.2393, 465.1177, 240.6829])}),
    ('ho3d', 'evaluation', 'MPM10/0006'): ('evaluation/MPM10/rgb/0006.jpg', True, [615.627, 615.101, 319.262, 239.469],
        {'right': ([0.06, -0.0082133, -0.509019], [[391.8283, 249.394]], [307.3517, 57.1653, 476.6913, 261.394])}),
    ('ho3d', 'evaluation', 'MPM10/0010'): ('evaluation/MPM10/rgb/0010.jpg', True, [616.627, 616.101, 318.262, 240.469],
        {'right': ([0.06, -0.0421047, -0.4340862], [[403.493, 300.2285]], [306.366, 74.8655, 497.3698, 312.2285])}),
    ('ho3d', 'evaluation', 'MPM10/0014'): ('evaluation/MPM10/rgb/0014.jpg', True, [617.627, 617.101, 317.262, 241.469],
        {'right': ([0.06, -0.0538602, -0.5439668], [[385.3868, 302.5704]], [305.3467, 116.7809, 466.9254, 314.5705])}),
    ('ho3d', 'evaluation', 'SM1/0002'): ('evaluation/SM1/rgb/0002.jpg', True, [615.627, 615.101, 319.262, 239.469],
        {'right': ([0.06, 0.0240287, -0.5282518], [[389.1863, 211.4898]], [307.3487, 28.179, 472.0544, 223.4898])}),
    ('ho3d', 'evaluation', 'SM1/0006'): ('evaluation/SM1/rgb/0006.jpg', True, [616.627, 616.101, 318.262, 240.469],
        {'right': ([0.06, -0.0352209, -0.4527774], [[399.9746, 288.3946]], [306.3621, 72.1016, 491.4513, 300.3946])}),
    ('ho3d', 'evaluation', 'SM1/0010'): ('evaluation/SM1/rgb/0010.jpg', True, [617.627, 617.101, 317.262, 241.469],
        {'right': ([0.06, 0.0502536, -0.45578], [[398.5679, 173.4284]], [305.3617, -31.9733, 489.7993, 185.4284])}),
    ('ho3d', 'evaluation', 'SM1/0014'): ('evaluation/SM1/rgb/0014.jpg', True, [618.627, 618.101, 316.262, 242.469],
        {'right': ([0.06, -0.0337569, -0.429618], [[402.6588, 291.0359]], [304.3673, 63.9908, 497.3964, 303.0359])}),
    ('ho3d', 'evaluation', 'SM1/0018'): ('evaluation/SM1/rgb/0018.jpg', True, [619.627, 619.101, 315.262, 243.469],
        {'right': ([0.06, 0.0145951, -0.5220196], [[386.4808, 226.1596]], [303.3503, 39.0079, 470.4486, 238.1596])}),
    ('ho3d', 'evaluation', 'SM1/0022'): ('evaluation/SM1/rgb/0022.jpg', True, [620.627, 620.101, 314.262, 244.469],
        {'right': ([0.06, 0.023457, -0.4830987], [[391.3428, 214.3598]], [302.3569, 14.9875, 479.6821, 226.3598])}),
    ('h2o3d', 'train', 'ABBF1/0002'): ('train/ABBF1/rgb/0002.jpg', True, [614.627, 614.101, 320.262, 238.469],
        {'right': ([0.06, 0.0038884, -0.5235193], [[390.7038, 233.9078], [396.5739, 128.3356], [320.3493, 82.0051]], None), 'left': ([-0.08, 0.0086216, -0.5472323], [[230.4095, 228.7939], [224.7938, 127.7963], [299.3494, 83.3667]], None)}),
    ('h2o3d', 'train', 'ABBF1/0006'): ('train/ABBF1/rgb/0006.jpg', True, [615.627, 615.101, 319.262, 239.469],
        {'right': ([0.06, 0.0061357, -0.4687142], [[398.0683, 231.4171], [404.6355, 113.3086], [319.3588, 63.2619]], None), 'left': ([-0.08, -0.047721, -0.4623159], [[212.7328, 302.9608], [206.0747, 183.2178], [294.7949, 126.5963]], None)}),
    ('h2o3d', 'evaluation', 'ABBF2/0002'): ('evaluation/ABBF2/rgb/0002.jpg', True, [614.627, 614.101, 320.262, 238.469],
        {'right': ([0.06, -0.0090515, -0.5287216], [[390.0107, 248.9821]], [308.3485, 63.2026, 472.7163, 260.9821]), 'left': ([-0.08, -0.0582359, -0.4954406], [[221.0167, 310.6527]], [138.0619, 109.2122, 309.3376, 322.6527])}),
}
OFFICIAL_COUNTS = {("ho3d", "train"): 5, ("ho3d", "evaluation"): 10, ("h2o3d", "train"): 2, ("h2o3d", "evaluation"): 1}
KEYS = {"ho3d": {"right": "hand"}, "h2o3d": {"right": "rightHand", "left": "leftHand"}}


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    base = tmp_path_factory.mktemp("ho3d")
    return {release: write_ho3d_sample(base / release, release=release) for release in ("ho3d", "h2o3d")}


@pytest.fixture(scope="module")
def tables(trees, tmp_path_factory):
    out = {}
    for release, sample in trees.items():
        for split in ("train", "evaluation"):
            target = tmp_path_factory.mktemp("ho3d_out") / f"{release}_{split}"
            convert("ho3d", sample.root, target, ho3d.Options(split=split), workers=1)
            out[(release, split)] = handdata.open(target).to_table().to_pylist()
    return out


def test_the_joint_order_is_mano_by_name():
    # vis_HO3D.py:44-49 maps MANO order to "simple" (thumb .. pinky): its inverse, by name, is mano21 itself
    assert HO3D21_NAMES == MANO21_NAMES and ho3d.HO3D_TO_MANO21.tolist() == list(range(21))


@pytest.mark.parametrize("release", ["ho3d", "h2o3d"])
@pytest.mark.parametrize("split", ["train", "evaluation"])
def test_rows_equal_the_official_reading(tables, trees, release, split):
    rows = tables[(release, split)]
    assert len(rows) == OFFICIAL_COUNTS[(release, split)]
    for row in rows:
        line = f"{row['sequence']}/{row['frame']:04d}"
        image, annotated, k4, hands = OFFICIAL[(release, split, line)]
        assert row["image"]["path"] == image and row["image"]["bytes"] == (trees[release].root / image).read_bytes()
        np.testing.assert_allclose(row["intrinsics"], k4, atol=1e-3)  # camMat, per frame
        for side in ("right", "left"):
            if side not in hands:
                assert row[f"{side}_valid"] is False and np.isnan(np.array(row[f"{side}_joints_3d"], float)).all()
                continue
            wrist_gl, uv, box = hands[side]
            assert row[f"{side}_valid"] is True
            j3, j2 = np.array(row[f"{side}_joints_3d"], float), np.array(row[f"{side}_joints_2d"], float)
            np.testing.assert_allclose(j3[0], np.array(wrist_gl) * [1, -1, -1], atol=1e-6)  # OpenGL -> OpenCV
            joints = (0, 4, 20) if split == "train" else (0,)
            np.testing.assert_allclose(j2[list(joints)], uv, atol=1e-3)
            valid = np.array(row[f"{side}_joints_valid"])
            if split == "evaluation":  # the root joint only, and the hand's box
                assert valid.tolist() == [True] + [False] * 20 and np.isnan(j3[1:]).all()
                np.testing.assert_allclose(row[f"{side}_bbox"], box, atol=1e-3)
            else:
                assert valid.all()


@pytest.mark.parametrize("release", ["ho3d", "h2o3d"])
def test_every_joint_equals_the_pickle_read_independently(tables, trees, release):
    """All 21 joints, against the pickles read with plain pickle and flipped by hand: (x, -y, -z)."""
    for row in tables[(release, "train")]:
        with open(trees[release].root / "train" / row["sequence"] / "meta" / f"{row['frame']:04d}.pkl", "rb") as f:
            meta = pickle.load(f, encoding="latin1")
        for side, prefix in KEYS[release].items():
            gl = meta[f"{prefix}Joints3D"]
            if gl is None:
                assert row[f"{side}_valid"] is False
                continue
            cv = np.asarray(gl, np.float64) * [1, -1, -1]
            mano = cv[[HO3D21_NAMES.index(n) for n in MANO21_NAMES]]
            np.testing.assert_allclose(np.array(row[f"{side}_joints_3d"], float), mano, atol=1e-6)
            k = meta["camMat"].astype(np.float64)
            uv = np.stack([k[0, 0] * mano[:, 0] / mano[:, 2] + k[0, 2], k[1, 1] * mano[:, 1] / mano[:, 2] + k[1, 2]], -1)
            np.testing.assert_allclose(np.array(row[f"{side}_joints_2d"], float), uv, atol=1e-3)
            np.testing.assert_allclose(row[f"{side}_mano_shape"], meta["handBeta"], atol=1e-6)


def test_the_unannotated_frame_is_a_row_without_a_hand(tables):
    row = next(r for r in tables[("ho3d", "train")] if (r["sequence"], r["frame"]) == ("ABF10", 6))
    assert row["right_valid"] is False and np.isnan(np.array(row["right_joints_3d"], float)).all() \
        and not any(row["right_joints_valid"])
    assert np.isnan(np.array(row["right_joints_2d"], float)).all()


def _copy(trees, tmp_path, release="ho3d"):
    root = tmp_path / release
    shutil.copytree(trees[release].root, root)
    return root


def test_a_pickle_that_is_not_a_plain_dict_is_named(trees, tmp_path, cli):
    root = _copy(trees, tmp_path)
    path = root / "train" / "MC1" / "meta" / "0002.pkl"
    path.write_bytes(pickle.dumps([1, 2, 3], protocol=2))
    with pytest.raises(HanddataError, match="plain dict") as failure:
        convert("ho3d", root, tmp_path / "a", ho3d.Options(), workers=1)
    assert failure.value.path == str(path)
    skipped = convert("ho3d", root, tmp_path / "b", ho3d.Options(), workers=1, on_error="skip")
    assert skipped.manifest["counts"]["frames"] == 4 and skipped.errors[0]["file"] == str(path)
    path.write_bytes(b"cos\nsystem\n(S'true'\ntR.")  # os.system: refused before it is called
    result = cli("convert", "ho3d", root, tmp_path / "c", "--workers", "1")
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
    assert str(path) in result.stderr and "refused" in result.stderr
    result = cli("convert", "ho3d", root, tmp_path / "d", "--on-error", "skip", "--workers", "1")
    assert result.exit_code == 1


def test_a_missing_image_and_a_bad_cammat_are_named(trees, tmp_path):
    root = _copy(trees, tmp_path)
    image = root / "train" / "ABF10" / "rgb" / "0002.jpg"
    image.unlink()
    with pytest.raises(HanddataError) as failure:
        convert("ho3d", root, tmp_path / "a", ho3d.Options(), workers=1)
    assert str(image) in str(failure.value)
    path = root / "evaluation" / "SM1" / "meta" / "0006.pkl"
    meta = pickle.loads(path.read_bytes())
    meta["camMat"] = np.ones((3, 4))
    path.write_bytes(pickle.dumps(meta, protocol=2))
    with pytest.raises(HanddataError, match="camMat") as failure:
        convert("ho3d", root, tmp_path / "b", ho3d.Options(split="evaluation"), workers=1)
    assert failure.value.path == str(path)


def test_the_released_evaluation_ground_truth_gives_every_joint(trees, tmp_path):
    root = trees["ho3d"].root
    convert("ho3d", root, tmp_path / "gt", ho3d.Options(split="evaluation", evaluation_xyz=root / "evaluation_xyz.json"),
            workers=1)
    rows = handdata.open(tmp_path / "gt").to_table().to_pylist()
    truth = json.loads((root / "evaluation_xyz.json").read_text())  # evaluation.txt's order, OpenGL m
    lines = (root / "evaluation.txt").read_text().split()
    assert len(rows) == len(truth) == len(lines) == 10
    for row in rows:
        k = lines.index(f"{row['sequence']}/{row['frame']:04d}")
        assert json.loads(row["meta"])["list_index"] == k
        np.testing.assert_allclose(np.array(row["right_joints_3d"], float), np.array(truth[k]) * [1, -1, -1], atol=1e-6)
        assert all(row["right_joints_valid"]) and row["right_bbox"] is not None
    with pytest.raises(HanddataError, match="--split evaluation"):
        convert("ho3d", root, tmp_path / "x", ho3d.Options(evaluation_xyz=root / "evaluation_xyz.json"), workers=1)
