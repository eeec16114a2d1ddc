"""`handdata submit`: each benchmark's file as its scorer or server reads it, and `--check` before upload.

The Ego-Exo4D numbers below were given by the challenge's own scorer (EGO4D/ego-exo4d-egopose@2494c0d1
handpose/evaluation/evaluate.py main()), run out of tree on the files `handdata submit egoexo4d` wrote for the
predictions of `_egoexo4d_predictions` (with and without --offset), against the sample's GT file; on the same
file with its first left hand taken out it raised KeyError 'left_hand_3d' at take 3c5b2f1a-...-00000000000a
frame 0. `handdata eval --protocol egoexo4d` must give the same numbers (within 1e-6 relative: the GT is stored
as float32 in the shards).
"""

from __future__ import annotations

import json
import zipfile

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.evaluation import evaluate
from handdata.evaluation.submit import check
from handdata.core.joints import ASSEMBLYHANDS21_TO_MANO21, OPENPOSE21_TO_MANO21
from handdata.converters import convert
from handdata.core.schema import fixed_list_to_numpy
from submissions import arctic_predictions

SIDES = ("right", "left")
OFFICIAL_EGOEXO4D = {  # evaluate.py's two np.mean values, at full precision
    "absolute": {"mpjpe": 48.671279136753974, "pa_mpjpe": 19.627397021536364},
    "offset": {"mpjpe": 31.24742924443196, "pa_mpjpe": 19.627395097811277},
}
FIRST_TAKE = "3c5b2f1a-0000-4000-8000-00000000000a"


@pytest.fixture(scope="module")
def egoexo(tmp_path_factory):
    from handdata.samples.egoexo4d import write_egoexo4d_sample

    base = tmp_path_factory.mktemp("egoexo_submit")
    sample = write_egoexo4d_sample(base / "egoexo")
    name, frame = sample.missing_image  # the GT file scores that frame: give it its image, so the dataset has it
    cv2.imwrite(str(sample.processed / "image/undistorted/val" / name / f"{frame:06d}.jpg"),
                np.zeros((512, 512, 3), np.uint8))
    convert("egoexo4d", sample.root, base / "out", workers=1)
    table = handdata.open(base / "out").to_table()
    rng = np.random.default_rng(7)
    columns = {"sample_id": table.column("sample_id").to_pylist()}
    for side in SIDES:
        j3 = fixed_list_to_numpy(table.column(f"{side}_joints_3d"))
        present = np.array(table.column(f"{side}_valid").to_pylist(), bool)
        filled = np.where(np.isfinite(j3), j3, j3[:, :1])
        pred = filled + rng.normal(0, 0.015, j3.shape) + rng.normal(0, 0.03, (len(j3), 1, 3))
        columns[f"{side}_joints_3d"] = [p.tolist() if ok else None for p, ok in zip(pred, present)]
    pq.write_table(pa.table(columns), base / "pred.parquet")
    return sample, base / "out", base / "pred.parquet", base


def test_egoexo4d_submission_scores_as_eval_says(egoexo, cli):
    sample, out, pred, base = egoexo
    metrics = evaluate(out, pred, protocol="egoexo4d")["metrics"]
    assert metrics["mpjpe_mm"] == pytest.approx(OFFICIAL_EGOEXO4D["absolute"]["mpjpe"], rel=1e-6)
    assert metrics["mpjpe_offset_mm"] == pytest.approx(OFFICIAL_EGOEXO4D["offset"]["mpjpe"], rel=1e-6)
    assert metrics["pa_mpjpe_mm"] == pytest.approx(OFFICIAL_EGOEXO4D["absolute"]["pa_mpjpe"], rel=1e-6)
    for offset in (False, True):
        file = base / f"submission_{offset}.json"
        args = ["submit", "egoexo4d", out, pred, "--out", file] + (["--offset"] if offset else [])
        result = cli(*args)
        assert result.exit_code == 0, result.output
        assert ("--offset" in result.output) and (("without --offset" in result.output) != offset)
        written = json.loads(file.read_text())
        gt = json.loads((sample.processed / "annotation/manual/ego_pose_gt_anno_val_public.json").read_text())
        hands = 0
        for uid, frames in gt.items():  # every hand evaluate.py scores is there, in OpenPose order
            for frame, entry in frames.items():
                for side in SIDES:
                    if entry.get(f"{side}_hand_3d"):
                        joints = np.array(written[uid][frame][f"{side}_hand_3d"])
                        assert joints.shape == (21, 3)
                        assert (np.abs(joints[0]).max() < 1e-9) == offset  # wrist-relative only for --offset
                        hands += 1
        assert hands == 10  # the GT file's 6 frames: 6 right and 4 left hands with 3D
        result = cli("submit", "--check", file, "egoexo4d", out)
        assert result.exit_code == 0, result.output


def test_the_checker_names_the_hand_the_official_script_raises_on(egoexo, cli):
    _, out, pred, base = egoexo
    file = base / "whole.json"
    assert cli("submit", "egoexo4d", out, pred, "--out", file).exit_code == 0
    value = json.loads(file.read_text())
    del value[FIRST_TAKE]["0"]["left_hand_3d"]
    broken = base / "broken.json"
    broken.write_text(json.dumps(value))
    report = check(broken, "egoexo4d", out)
    assert not report.ok and report.problems[0].startswith(f"take {FIRST_TAKE} frame 0 left hand: missing")
    result = cli("submit", "--check", broken, "egoexo4d", out)
    assert result.exit_code == 1 and f"take {FIRST_TAKE} frame 0 left hand" in result.output


def test_egoexo4d_checker_catches_units_and_joint_order(egoexo, tmp_path):
    _, out, pred, base = egoexo
    file = tmp_path / "sub.json"
    handdata.evaluation.submit.submit("egoexo4d", out, pred, file)
    value = json.loads(file.read_text())
    in_mm = {t: {f: {k: (np.array(v) * 1000).tolist() for k, v in e.items()} for f, e in fr.items()} for t, fr in value.items()}
    (tmp_path / "mm.json").write_text(json.dumps(in_mm))
    assert any("another unit" in p for p in check(tmp_path / "mm.json", "egoexo4d").problems)
    # written in mano21 order instead (mano21[i] = openpose[OPENPOSE21_TO_MANO21[i]], formats/joints.md)
    mano = {t: {f: {k: np.array(v)[OPENPOSE21_TO_MANO21].tolist() for k, v in e.items()} for f, e in fr.items()}
            for t, fr in value.items()}
    (tmp_path / "mano.json").write_text(json.dumps(mano))
    assert any("mano21 order" in p for p in check(tmp_path / "mano.json", "egoexo4d").problems)
    assert check(file, "egoexo4d").ok


def test_a_prediction_missing_for_a_scored_hand_is_refused_before_writing(egoexo, tmp_path, cli):
    _, out, pred, _ = egoexo
    table = pq.read_table(pred)
    right = table.column("right_joints_3d").to_pylist()
    first = next(i for i, v in enumerate(right) if v is not None)
    right[first] = None
    holed = tmp_path / "holed.parquet"
    pq.write_table(table.set_column(table.column_names.index("right_joints_3d"), "right_joints_3d",
                                    pa.array(right, table.column("right_joints_3d").type)), holed)
    result = cli("submit", "egoexo4d", out, holed, "--out", tmp_path / "s.json")
    assert result.exit_code == 2 and "right hand" in result.stderr and "evaluate.py" in result.stderr
    assert not (tmp_path / "s.json").exists()


def test_assemblyhands_submission_is_the_world_coordinates_of_the_camera_predictions(tmp_path, cli):
    """Predicting the GT in every camera gives back the 3D file's own world coordinates (mm, AssemblyHands'
    order, right 0-20, left 21-41), each frame averaged over its cameras."""
    from handdata.converters import assemblyhands
    from handdata.samples.assemblyhands import write_assemblyhands_sample

    sample = write_assemblyhands_sample(tmp_path / "root", split="val")
    convert("assemblyhands", sample.root, tmp_path / "out", assemblyhands.Options(split="val"), workers=1)
    table = handdata.open(tmp_path / "out").to_table()
    columns = {"sample_id": table.column("sample_id").to_pylist()}
    for side in SIDES:
        j3 = fixed_list_to_numpy(table.column(f"{side}_joints_3d"))
        present = np.array(table.column(f"{side}_valid").to_pylist(), bool) & np.isfinite(j3[:, 0]).all(1)
        filled = np.where(np.isfinite(j3), j3, j3[:, :1])
        columns[f"{side}_joints_3d"] = [p.tolist() if ok else None for p, ok in zip(filled, present)]
    pq.write_table(pa.table(columns), tmp_path / "pred.parquet")
    result = cli("submit", "assemblyhands", tmp_path / "out", tmp_path / "pred.parquet", "--out", tmp_path / "s.json")
    assert result.exit_code == 0, result.output
    written = json.loads((tmp_path / "s.json").read_text())["annotations"]
    compared = 0
    for seq, frames in sample.joint_3d["annotations"].items():
        for key, entry in frames.items():
            if seq not in written or key not in written[seq]:
                continue
            got, want = np.array(written[seq][key]["world_coord"]), np.array(entry["world_coord"])
            valid = np.array(entry["joint_valid"], float).reshape(-1) > 0
            assert got.shape == (42, 3)
            np.testing.assert_allclose(got[valid], want[valid], atol=0.05)  # mm: the 3D file rounds to 1 µm
            compared += 1
    assert compared >= 4
    assert np.all(np.array(ASSEMBLYHANDS21_TO_MANO21) >= 0)
    assert cli("submit", "--check", tmp_path / "s.json", "assemblyhands", tmp_path / "out").exit_code == 0


def test_arctic_submission_is_the_leaderboards_folder(tmp_path, cli, case_output):
    torch = pytest.importorskip("torch")
    out, _ = case_output("arctic_p2")
    source = handdata.open(out).manifest["source"]["options"]
    columns = arctic_predictions(out, tmp_path / "pred.parquet")
    result = cli("submit", "arctic", out, tmp_path / "pred.parquet", "--out", tmp_path / "arctic.zip")
    assert result.exit_code == 0, result.output
    with zipfile.ZipFile(tmp_path / "arctic.zip") as archive:
        names = archive.namelist()
        folder = names[0].split("/preds/")[0].split("/meta_info/")[0]
        # <task>/eval/<subject>_<sequence>_<view> (scripts_method/extract_predicts.py)
        assert folder.startswith(f"pose_{source['protocol']}_{source['split']}/eval/s0")
        with archive.open(f"{folder}/preds/pred.mano.pose.r.pt") as f:
            pose = torch.load(f)
        with archive.open(f"{folder}/meta_info/meta_info.imgname.pt") as f:
            imgnames = torch.load(f)
    assert pose.dtype == torch.float16 and tuple(pose.shape[1:]) == (16, 3, 3)
    assert imgnames == sorted(imgnames) and len(imgnames) == pose.shape[0]
    rows = handdata.open(out).to_table(columns=["sample_id", "image"]).to_pylist()
    row = next(k for k, r in enumerate(rows) if imgnames[0].endswith(r["image"]["path"]))
    axis_angles = np.array(columns["right_mano_pose"][row]).reshape(16, 3)
    expected = np.stack([cv2.Rodrigues(a)[0] for a in axis_angles])  # Rodrigues, computed here by OpenCV
    np.testing.assert_allclose(pose[0].float().numpy(), expected, atol=2e-3)  # float16
    assert cli("submit", "--check", tmp_path / "arctic.zip").exit_code == 0
