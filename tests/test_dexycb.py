"""DexYCB converter: rows against dex-ycb-toolkit's own reading of the same tree, splits as the toolkit computes them,
the -1 "no hand" frame, the remap by joint name, bad input named.

The literals come from NVlabs/dex-ycb-toolkit@64551b0 (dex_ycb_toolkit/dex_ycb.py, DexYCBDataset) run out of tree
on trees written by handdata.samples.dexycb (seed 0): `get_dataset("s0_val")` over the default sample (2
subjects), each sample's label file read with np.load, and every setup's split over a tree of the 10 subjects'
meta.yml files. The toolkit needs no MANO for this.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

import handdata
from handdata.converters import dexycb
from handdata.core.context import Context
from handdata.core.joints import MANO21_NAMES
from handdata.core.schema import fixed_list_to_numpy
from handdata.converters import convert
from handdata.io.errors import HanddataError
from handdata.samples.dexycb import write_dexycb_sample

# formats/next_datasets.md §1.1, the OpenPose / manopth row: canonical[i] = source[MAP[i]]
DOC_MAP = [0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20]
# get_dataset("s0_val") on the sample tree (dex-ycb-toolkit@64551b0, out of tree)
TOOLKIT_LEN = 328
TOOLKIT_NO_HAND = [187]  # its label file: 20200813-subject-02/20200813_142436/841412060263/labels_000000.npz
TOOLKIT_LEFT = list(range(16, 24))  # mano_side "left": the 8 cameras of one sequence
TOOLKIT_JOINT_3D_SHA256 = "480245ad406aa5732f0d27d04edff1b70319bc0df3388ec373a4311154510a85"  # float32, index order
TOOLKIT_JOINT_2D_SHA256 = "1f00ebae82361ebdea8d657417e3b572f8904e5a8aa4a4d040f3df4c9fb84534"
TOOLKIT_SAMPLE_0 = {"color": "20200709-subject-01/20200709_140713/836212060125/color_000000.jpg",
                    "fx": 613.0762329101562, "fy": 611.9989624023438, "ppx": 313.0279846191406,
                    "ppy": 245.00865173339844, "wrist": [-0.02288629114627838, 0.008807805366814137, 0.49951907992362976],
                    "little_tip": [-0.0828058198094368, -0.1316285878419876, 0.5424565672874451]}
# every setup's split over the 10 subjects' meta.yml files: (len(dataset), sha256 of "\n".join(ds._sequences) [:16],
# the last sample's color file)
TOOLKIT_SPLITS = {
    "s0_train": (411200, "0b52f5f0acb9f513", "20201022-subject-10/20201022_175109/932122062010/color_000075.jpg"),
    "s0_val": (20960, "79a9fd5dbd85bdc9", "20200813-subject-02/20200813_175822/932122062010/color_000082.jpg"),
    "s0_test": (83840, "1dcfc00283f547be", "20201022-subject-10/20201022_175822/932122062010/color_000082.jpg"),
    "s1_train": (361200, "19b892ecae318ef2", "20201022-subject-10/20201022_175822/932122062010/color_000082.jpg"),
    "s1_val": (51600, "2281efd39eed62af", "20200928-subject-07/20200928_175822/932122062010/color_000082.jpg"),
    "s1_test": (103200, "08fcfff9d5331a3e", "20201015-subject-09/20201015_175822/932122062010/color_000082.jpg"),
    "s2_train": (387000, "eccee958dd531ef8", "20201022-subject-10/20201022_175822/932122060861/color_000082.jpg"),
    "s2_val": (64500, "eccee958dd531ef8", "20201022-subject-10/20201022_175822/932122061900/color_000082.jpg"),
    "s2_test": (64500, "eccee958dd531ef8", "20201022-subject-10/20201022_175822/932122062010/color_000082.jpg"),
    "s3_train": (386000, "d14b5abf60f51ae4", "20201022-subject-10/20201022_173030/932122062010/color_000047.jpg"),
    "s3_val": (51200, "2f3e68e6a4890a1d", "20201022-subject-10/20201022_175822/932122062010/color_000082.jpg"),
    "s3_test": (78800, "efea5877acc013b6", "20201022-subject-10/20201022_163505/932122062010/color_000042.jpg"),
}
QUICK_SPLITS = ("s0_val", "s1_test", "s3_val")  # the others read up to 1000 meta.yml each: in the slow suite
TOOLKIT_SAMPLE_9 = {"color": "20200709-subject-01/20200709_140713/932122060857/color_000001.jpg",
                    "thumb_tip_2d": [451.0716247558594, 210.6074676513672]}


@pytest.fixture(scope="module")
def converted(case_output):
    return case_output("dexycb_s0_val")  # tests/cases.py: the default sample (seed 0), setup s0, split val


@pytest.fixture(scope="module")
def sample(converted):
    return SimpleNamespace(root=converted[1])


@pytest.fixture(scope="module")
def rows(converted):
    table = handdata.open(converted[0]).to_table()
    index = np.array([json.loads(m)["dexycb_index"] for m in table.column("meta").to_pylist()])
    return table.take(np.argsort(index)), np.sort(index)


def _toolkit_order(mano21: np.ndarray) -> np.ndarray:
    """mano21 rows back into the toolkit's order, by name (dex_ycb.py:59-81: wrist, thumb_mcp .. little_tip)."""
    names = ["wrist"] + [f"{f}{k}" for f in ("thumb", "index", "middle", "ring", "pinky") for k in (1, 2, 3, 4)]
    return mano21[:, [MANO21_NAMES.index(n) for n in names]]


@pytest.fixture(scope="module")
def meta_tree(tmp_path_factory):
    """The 10 subjects' 100 sequences each, meta.yml and calibration only (what the toolkit's constructor reads)."""
    return write_dexycb_sample(tmp_path_factory.mktemp("dexycb_meta") / "root", subjects=dexycb.SUBJECTS, populate=())


@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n in QUICK_SPLITS else pytest.mark.slow)
                                  for n in TOOLKIT_SPLITS])
def test_every_split_is_the_toolkits(meta_tree, name):
    setup, split = name.split("_")
    found = dexycb.units(meta_tree.root, dexycb.Options(setup=setup, split=split), Context())
    size, sequences, last = TOOLKIT_SPLITS[name]
    assert sum(u.frames for u in found) == size
    names = "\n".join(f"{u.payload.subject}/{u.payload.sequence}" for u in found)
    assert hashlib.sha256(names.encode()).hexdigest()[:16] == sequences
    job = found[-1].payload  # the last sample: the last camera's last frame, at index size - 1
    assert job.first_index + len(job.serials) * job.num_frames == size
    assert f"{job.subject}/{job.sequence}/{job.serials[-1]}/color_{job.num_frames - 1:06d}.jpg" == last


def test_the_remap_is_the_documented_one():
    assert dexycb.DEXYCB_TO_MANO21.tolist() == DOC_MAP


def test_counts_and_sample_indices_are_the_toolkits(rows):
    table, index = rows
    assert table.num_rows == TOOLKIT_LEN and index.tolist() == list(range(TOOLKIT_LEN))
    first = table.slice(0, 1).to_pylist()[0]
    assert first["image"]["path"] == TOOLKIT_SAMPLE_0["color"]
    assert table.slice(9, 1).to_pylist()[0]["image"]["path"] == TOOLKIT_SAMPLE_9["color"]
    np.testing.assert_array_equal(first["intrinsics"], [TOOLKIT_SAMPLE_0[k] for k in ("fx", "fy", "ppx", "ppy")])
    assert set(table.column("split").to_pylist()) == {"val"}


def test_joints_sides_and_validity_are_the_toolkits(rows):
    table, _ = rows
    right, left = (np.array(table.column(f"{s}_valid").to_pylist()) for s in ("right", "left"))
    assert np.flatnonzero(left).tolist() == TOOLKIT_LEFT
    assert np.flatnonzero(~right & ~left).tolist() == TOOLKIT_NO_HAND  # joint_3d all -1: no hand, not -1
    no_hand = table.slice(TOOLKIT_NO_HAND[0], 1).to_pylist()[0]
    assert np.isnan(np.array(no_hand["right_joints_3d"], float)).all() and not any(no_hand["right_joints_valid"])
    assert np.isnan(np.array(no_hand["right_joints_2d"], float)).all()
    j3, j2 = [], []
    for i in range(table.num_rows):
        side = "left" if left[i] else "right"
        if right[i] or left[i]:
            j3.append(fixed_list_to_numpy(table.column(f"{side}_joints_3d").slice(i, 1))[0])
            j2.append(fixed_list_to_numpy(table.column(f"{side}_joints_2d").slice(i, 1))[0])
    j3, j2 = _toolkit_order(np.array(j3)), _toolkit_order(np.array(j2))
    assert hashlib.sha256(j3.astype(np.float32).tobytes()).hexdigest() == TOOLKIT_JOINT_3D_SHA256  # exact: < 1e-6 m
    assert hashlib.sha256(j2.astype(np.float32).tobytes()).hexdigest() == TOOLKIT_JOINT_2D_SHA256  # exact: < 1e-3 px
    np.testing.assert_allclose(j3[0, 0], TOOLKIT_SAMPLE_0["wrist"], atol=1e-7)
    np.testing.assert_allclose(j3[0, 20], TOOLKIT_SAMPLE_0["little_tip"], atol=1e-7)
    np.testing.assert_allclose(j2[9, 4], TOOLKIT_SAMPLE_9["thumb_tip_2d"], atol=1e-4)
    valid = np.array(table.column("right_joints_valid").to_pylist())
    assert valid[right].all() and not valid[~right].any()  # no per-joint flag: a labelled hand's joints are valid


def test_image_bytes_mask_and_mano_are_the_files(rows, sample):
    table, _ = rows
    row = table.slice(0, 1).to_pylist()[0]
    assert row["image"]["bytes"] == (sample.root / row["image"]["path"]).read_bytes()
    label = np.load(sample.root / row["image"]["path"].replace("color_", "labels_").replace(".jpg", ".npz"))
    from pycocotools import mask as coco

    rle = {"size": row["right_mask"]["size"], "counts": row["right_mask"]["counts"].encode()}
    np.testing.assert_array_equal(coco.decode(rle), label["seg"] == 255)
    meta = json.loads(row["meta"])
    np.testing.assert_array_equal(np.array(meta["mano_pca_pose"], np.float32), label["pose_m"][0])
    betas = yaml.safe_load((sample.root / "calibration" / "mano_20200709_subject_01" / "mano.yml").read_text())
    np.testing.assert_allclose(row["right_mano_shape"], betas["betas"], rtol=1e-6)
    assert np.isnan(row["right_mano_pose"]).all()  # PCA coefficients: not the contract's axis-angle (module docstring)


@pytest.fixture(scope="module")
def one_camera(tmp_path_factory):
    """The sample with its first camera's files only (the tests that damage a tree copy this one: 41 frames)."""
    return write_dexycb_sample(tmp_path_factory.mktemp("dexycb_one") / "root", cameras=dexycb.SERIALS[:1])


def _copy(tree, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(tree.root, root)
    return root


def test_bad_files_are_named(one_camera, tmp_path):
    root = _copy(one_camera, tmp_path)
    options = dexycb.Options(setup="s0", split="val", cameras=dexycb.SERIALS[:1])
    intrinsics = root / "calibration" / "intrinsics" / f"{dexycb.SERIALS[2]}_640x480.yml"
    good = intrinsics.read_text()
    intrinsics.write_text("color:\n  fx: [1, 2]\n  fy: 600.0\n  ppx: 320.0\n  ppy: 240.0\n")  # a list for a number
    with pytest.raises(HanddataError, match="color.fx") as failure:
        convert("dexycb", root, tmp_path / "a", options, workers=1, limit=1)
    assert failure.value.path == str(intrinsics)
    intrinsics.write_text(good)
    image = root / TOOLKIT_SAMPLE_0["color"]
    image.unlink()
    with pytest.raises(HanddataError) as failure:
        convert("dexycb", root, tmp_path / "b", options, workers=1, limit=1)
    assert str(image) in str(failure.value)
    skipped = convert("dexycb", root, tmp_path / "c", options, workers=1, on_error="skip", limit=1)
    assert skipped.manifest["counts"]["frames"] == 2 - 1 and skipped.errors[0]["file"] == str(image)
    label = root / TOOLKIT_SAMPLE_0["color"].replace("color_000000", "labels_000001").replace(".jpg", ".npz")
    data = dict(np.load(label))
    np.savez(label, **{**data, "joint_3d": data["joint_3d"][:, :20]})  # 20 joints
    with pytest.raises(HanddataError, match="joint_3d") as failure:
        convert("dexycb", root, tmp_path / "d", options, workers=1, limit=1)
    assert failure.value.path == str(label)
    sequences = sorted((root / "20200813-subject-02").iterdir())
    shutil.rmtree(sequences[0])  # 99 sequences: the toolkit asserts 100
    with pytest.raises(HanddataError, match="exactly 100") as failure:
        convert("dexycb", root, tmp_path / "e", options, workers=1, limit=1)
    assert failure.value.path == str(root / "20200813-subject-02")


def test_cameras_picks_serials_and_keeps_the_toolkits_index(sample, rows, tmp_path):
    table, _ = rows
    out = convert("dexycb", sample.root, tmp_path / "one", dexycb.Options(setup="s0", split="val",
                                                                          cameras=[dexycb.SERIALS[3]]), workers=1)
    one = handdata.open(tmp_path / "one").to_table()
    assert out.manifest["counts"]["frames"] == one.num_rows == 41 and set(one.column("camera").to_pylist()) == {
        dexycb.SERIALS[3]}
    index = {json.loads(m)["dexycb_index"]: p["path"] for m, p in zip(one.column("meta").to_pylist(),
                                                                       one.column("image").to_pylist())}
    full = dict(zip(range(table.num_rows), (p["path"] for p in table.column("image").to_pylist())))
    assert all(full[i] == path for i, path in index.items())
    with pytest.raises(HanddataError, match="--cameras"):
        convert("dexycb", sample.root, tmp_path / "bad", dexycb.Options(setup="s2", split="val",
                                                                        cameras=[dexycb.SERIALS[0]]), workers=1)


def test_the_cli_exits_2_with_one_line_naming_the_file(sample, tmp_path, cli):
    root = tmp_path / "root"
    shutil.copytree(sample.root / "calibration", root / "calibration")
    for subject in ("20200709-subject-01", "20200813-subject-02"):
        (root / subject).mkdir()
    (root / "calibration" / "intrinsics" / f"{dexycb.SERIALS[0]}_640x480.yml").write_text("color: [1, 2, 3]\n")
    result = cli("convert", "dexycb", root, tmp_path / "out", "--setup", "s0", "--split", "val", "--workers", "1")
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{dexycb.SERIALS[0]}_640x480.yml" in lines[0]


def test_the_audit_flags_a_2d_label_that_leaves_its_3d(one_camera, tmp_path):
    """DexYCB ships joint_2d beside joint_3d (whether one is K X of the other is not documented: formats §13): the
    audit's reprojection check is the one that catches a disagreement. The sample's 2D is the projection; one frame's
    is moved 25 px."""
    from handdata.quality.audit import audit

    root = _copy(one_camera, tmp_path)
    label = root / TOOLKIT_SAMPLE_0["color"].replace("color_", "labels_").replace(".jpg", ".npz")
    data = dict(np.load(label))
    np.savez(label, **{**data, "joint_2d": data["joint_2d"] + np.float32(25.0)})
    convert("dexycb", root, tmp_path / "out", dexycb.Options(setup="s0", split="val", cameras=dexycb.SERIALS[:1]),
            workers=1, limit=1)
    summary = audit(tmp_path / "out", tmp_path / "report", layer=False)
    flagged = {(r["sample_id"], r["reason"]) for r in summary.flags.to_pylist()}
    assert flagged == {("dexycb/20200709-subject-01/20200709_140713/836212060125/0", "reprojection_2d")}
    assert summary.hands == 2
