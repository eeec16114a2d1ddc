"""InterHand2.6M: the converter's rows against the official loader's reading of the same files, the release's
pitfalls, the MANO columns, bad input; the interhand protocol against the official evaluate.

tests/data/interhand_official.json was recorded by running facebookresearch/InterHand2.6M@5d0e456
data/InterHand2.6M/dataset.py (Dataset.__init__, lines 38-108) out of tree on the sample trees this module writes
(its "how" says exactly how). The protocol's numbers below came from the same repository's Dataset.evaluate
(lines 145-272) run out of tree on tests/evaluation_fixture.py's interhand(0) arrays: the datalist built from them
as __init__ builds it (GT camera mm, the root rule of lines 82-83, hand_type from the hands a row has, abs_depth the
GT root depths), predictions put into the network output form evaluate decodes (identity inv_trans, heatmap
coordinates, root-relative depth), the function's locals read at its return. It printed "MPJPE for all hand
sequences: 25.09", "single hand sequences: 24.83", "interacting hand sequences: 25.18", "MRRPE:
48.19313071366287", "Handedness accuracy: 0.9699248120300752".
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pytest

import handdata
from cases import no_value
from evaluation_fixture import batch, interhand
from handdata.converters import interhand as converter
from handdata.core.schema import given
from handdata.dataset.manifest import read_manifest
from handdata.evaluation import PROTOCOLS
from handdata.converters import convert
from handdata.samples.interhand import write_interhand_sample

OFFICIAL = json.loads((Path(__file__).parent / "data" / "interhand_official.json").read_text())
# formats/joints.md: canonical[i] = source[MAP[i]] for the InterHand layout (left: the same into 21..41)
DOC_MAP = [20, 7, 6, 5, 11, 10, 9, 19, 18, 17, 15, 14, 13, 3, 2, 1, 0, 4, 8, 12, 16]
EVALUATE = {"rows": 151, "single": 62, "interacting": 89, "mrrpe_pairs": 76, "handedness_images": 133,
            "mpjpe_all_mm": 25.089981566170692, "mpjpe_single_mm": 24.82935483104607,
            "mpjpe_interacting_mm": 25.175610005624424, "mrrpe_mm": 48.19313071366287,
            "handedness_accuracy": 0.9699248120300752,
            "single_r_thumb4_mm": 22.459961345362135, "single_l_pinky1_mm": 26.343435175742673}


@pytest.fixture(scope="module")
def samples(case_output, tmp_path_factory):
    """The train tree of tests/cases.py's interhand case (converted once per session; written again here for what
    the writer planted), and a test split."""
    out, root = case_output("interhand")
    again = tmp_path_factory.mktemp("interhand_again")
    train = write_interhand_sample(again, "train")
    test = write_interhand_sample(again, "test", frames_per_sequence=1, seed=1)
    return {"train": dataclasses.replace(train, root=root), "test": test, "train_out": out}


@pytest.fixture(scope="module")
def outs(samples, tmp_path_factory):
    test = tmp_path_factory.mktemp("interhand_out") / "test"
    convert("interhand", samples["test"].root, test, converter.Options(split="test"), workers=1)
    return {"train": samples["train_out"], "test": test}


@pytest.fixture(scope="module")
def tables(outs):
    return {split: handdata.open(out).to_table() for split, out in outs.items()}


def _rows_by_path(table: pa.Table) -> dict[str, dict]:
    return {r["image"]["path"]: r for r in table.to_pylist()}


def test_rows_are_the_official_loaders_reading(samples, tables, outs):
    official = OFFICIAL["train"]
    rows = _rows_by_path(tables["train"])
    assert len(rows) == len(official["rows"]) == official["single"] + official["interacting"] == 23
    checked = 0
    for o in official["rows"]:
        row = rows[f"images/{o['img_path']}"]
        assert row["image"]["bytes"] == (samples["train"].root / "images" / o["img_path"]).read_bytes()
        assert (row["split"], row["sequence"], row["camera"], row["frame"]) == (
            "train", f"train/Capture{o['capture']}/{o['seq_name']}", o["cam"], o["frame"])
        np.testing.assert_allclose(row["intrinsics"], o["focal"] + o["princpt"], rtol=1e-7)
        assert json.loads(row["meta"])["hand_type_valid"] == o["hand_type_valid"]
        cam_m, uv, valid = np.array(o["cam_coord_mm"]) / 1000, np.array(o["img_coord_px"]), np.array(o["joint_valid"])
        for side, offset in (("right", 0), ("left", 21)):
            assert row[f"{side}_valid"] is (o["hand_type"] in (side, "interacting"))
            expected_valid = valid[offset : offset + 21][DOC_MAP] > 0
            assert row[f"{side}_joints_valid"] == expected_valid.tolist()
            j3 = np.array(row[f"{side}_joints_3d"], float)  # schema v4: NaN where no value, never null
            j2 = np.array(row[f"{side}_joints_2d"], float)
            want3, want2 = cam_m[offset : offset + 21][DOC_MAP], uv[offset : offset + 21][DOC_MAP]
            np.testing.assert_allclose(j3[expected_valid], want3[expected_valid], atol=1e-6, rtol=0)  # metres
            np.testing.assert_allclose(j2[expected_valid], want2[expected_valid], atol=1e-3, rtol=0)  # pixels
            checked += int(expected_valid.sum())
            # joints without a value in the release ([1, 1, 1] mm world placeholders) are NaN, never numbers
            world = samples["train"].joint_3d[str(o["capture"])][str(o["frame"])]["world_coord"][offset : offset + 21]
            placeholder = (np.array(world)[DOC_MAP] == 1.0).all(1)
            if row[f"{side}_valid"]:
                assert np.isnan(j3[placeholder]).all() and np.isfinite(j3[~placeholder]).all()
            else:
                assert placeholder.all() and np.isnan(j3).all()
    assert checked == 12 * 21 - 2 * 3 + 11 * 42 - 2 * 21  # single, 2 with 3 joints off; interacting, 2 left roots off
    counts = read_manifest(outs["train"])["counts"]
    assert counts["frames"] == 23 and counts["observed"]["single_hand_images"] == official["single"]
    assert counts["observed"]["interacting_images"] == official["interacting"]


def test_the_split_is_the_loaders(tables):
    official = OFFICIAL["test"]
    rows = _rows_by_path(tables["test"])
    assert set(rows) == {f"images/{o['img_path']}" for o in official["rows"]}
    assert {r["split"] for r in rows.values()} == {"test"}
    interacting = sum(r["right_valid"] and r["left_valid"] for r in rows.values())
    assert (len(rows) - interacting, interacting) == (official["single"], official["interacting"]) == (4, 3)


def test_the_releases_pitfalls(samples, tables, outs):
    sample, rows = samples["train"], tables["train"].to_pylist()
    def frame(capture, idx):
        return [r for r in rows if r["sequence"].startswith(f"train/Capture{capture}/") and r["frame"] == idx]

    for row in frame(*sample.left_root_invalid):  # interacting, left wrist not valid: no left joint counts
        meta = json.loads(row["meta"])
        assert row["left_valid"] and not any(row["left_joints_valid"]) and all(row["right_joints_valid"])
        assert meta["joint_valid"][21:41] == [1] * 20 and meta["joint_valid"][41] == 0
    capture, idx, joints = sample.partial
    for row in frame(capture, idx):
        assert [i for i, v in enumerate(row["right_joints_valid"]) if not v] == sorted(DOC_MAP.index(j) for j in joints)
        assert no_value(row["left_joints_3d"]) and not row["left_valid"]  # the other side holds placeholders only
    assert {json.loads(r["meta"])["image_id"] for r in rows if json.loads(r["meta"])["hand_type_valid"] == 0} == set(
        sample.type_not_valid)
    capture, idx, joints = sample.joint_3d_disagrees
    for row in frame(capture, idx):
        meta = json.loads(row["meta"])
        assert [meta["joint_valid_3d"][j] for j in joints] == [0, 0] and all(row["left_joints_valid"])
    for row in frame(*sample.no_mano):
        assert no_value(row["left_mano_pose"]) and no_value(row["left_mano_shape"]) and row["left_valid"]
    capture, camera = sample.transposed
    for row in (r for r in rows if r["camera"] == camera):
        assert (row["image_width"], row["image_height"]) == (334, 512)  # the JPEG's, not the data file's
        assert json.loads(row["meta"])["json_size"] == [512, 334]
    assert {json.loads(r["meta"])["channels"] for r in rows if r["camera"] == "410053"} == {1}  # a grey cam41*
    counts = read_manifest(outs["train"])["counts"]
    assert counts["skipped"] == {"no_annotation": 1}
    assert counts["observed"]["joint_valid_3d_disagrees"] == 4 and counts["observed"]["hands_root_not_valid"] == 2
    assert sample.no_annotation not in {json.loads(r["meta"])["image_id"] for r in rows}
    single = [r for r in rows if r["right_valid"] != r["left_valid"]]
    for row in single:  # a single hand's box is the annotation's (x, y, w, h); an interacting image's is in meta
        x, y, w, h = json.loads(row["meta"])["bbox_xywh"]
        side = "right" if row["right_valid"] else "left"
        np.testing.assert_allclose(row[f"{side}_bbox"], [x, y, x + w, y + h], rtol=1e-6)


def test_mano_columns_are_the_official_camera_frame_conversion(samples, tables):
    """tool/MANO_world_to_camera/convert.py:101-104: root_pose = Rodrigues(camrot Rodrigues(pose[:3])), computed
    here with OpenCV; the 45 articulation values and the shape as the file gives them; trans (world) in meta."""
    sample = samples["train"]
    checked = 0
    for row in tables["train"].to_pylist():
        capture, seq = row["sequence"][len("train/Capture"):].split("/")
        params = sample.mano[capture].get(str(row["frame"]))
        camrot = np.array(sample.camera[capture]["camrot"][row["camera"]], np.float64)
        for side in ("right", "left"):
            given = None if params is None else params[side]
            if given is None:
                assert no_value(row[f"{side}_mano_pose"])
                continue
            root = cv2.Rodrigues(camrot @ cv2.Rodrigues(np.array(given["pose"][:3]))[0])[0][:, 0]
            np.testing.assert_allclose(row[f"{side}_mano_pose"][:3], root, atol=2e-6)
            np.testing.assert_allclose(row[f"{side}_mano_pose"][3:], given["pose"][3:], rtol=1e-6)
            np.testing.assert_allclose(row[f"{side}_mano_shape"], given["shape"], rtol=1e-6)
            assert json.loads(row["meta"])["mano_trans_world_m"][side] == given["trans"]
            checked += 1
    assert checked == 32


def _copy(samples, tmp_path) -> Path:
    root = tmp_path / "InterHand2.6M"
    shutil.copytree(samples["train"].root, root)
    return root


def test_bad_input_is_one_line_naming_the_file(samples, tmp_path, cli):
    root = _copy(samples, tmp_path)
    camera_file = root / "annotations/train/InterHand2.6M_train_camera.json"
    cameras = json.loads(camera_file.read_text())
    cameras["3"]["camrot"]["400026"] = [[1, 0, 0], [0, 1, 0]]
    camera_file.write_text(json.dumps(cameras))
    result = cli("convert", "interhand", root, tmp_path / "a", "--workers", "1")
    assert result.exit_code == 2 and str(camera_file) in result.stderr
    assert "capture 3 camrot 400026: expected shape (3, 3), got (2, 3)" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    image = root / "images/train/Capture7/0115_rocker_backside/cam400030/image29593.jpg"
    image.unlink()
    (root / "annotations/train/InterHand2.6M_train_MANO_NeuralAnnot.json").unlink()  # optional: no MANO columns
    result = cli("convert", "interhand", root, tmp_path / "b", "--workers", "1", "--on-error", "skip")
    manifest = read_manifest(tmp_path / "b")
    assert result.exit_code == 1 and {str(camera_file), str(image)} <= {e["file"] for e in manifest["errors"]}
    assert manifest["counts"]["observed"]["mano_file_absent"] == 1
    table = handdata.open(tmp_path / "b").to_table(columns=["right_mano_pose", "right_joints_3d"])
    assert not given(table.column("right_mano_pose")).any() and given(table.column("right_joints_3d")).any()
    data_file = root / "annotations/train/InterHand2.6M_train_data.json"
    data_file.write_text(data_file.read_text()[:-40])
    result = cli("convert", "interhand", root, tmp_path / "c", "--workers", "1")
    assert result.exit_code == 2 and f"{data_file}: malformed JSON" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def _fixture_batch():
    fx, type_valid = interhand(0)
    return dataclasses.replace(batch(fx, "interhand"),
                               meta=pa.array([json.dumps({"hand_type_valid": int(v)}) for v in type_valid]))


def test_the_protocol_equals_the_official_evaluate():
    protocol = PROTOCOLS["interhand"]
    b = _fixture_batch()
    result = protocol.reduce(protocol.rows(b), np.ones(len(b), bool))
    got = result["metrics"]
    for key in ("mpjpe_all_mm", "mpjpe_single_mm", "mpjpe_interacting_mm", "mrrpe_mm", "handedness_accuracy"):
        assert got[key] == pytest.approx(EVALUATE[key], rel=1e-6), key
    assert got["mpjpe_per_joint_mm"]["single"]["r_thumb4"] == pytest.approx(EVALUATE["single_r_thumb4_mm"], rel=1e-6)
    assert got["mpjpe_per_joint_mm"]["single"]["l_pinky1"] == pytest.approx(EVALUATE["single_l_pinky1_mm"], rel=1e-6)
    counts = result["counts"]
    assert (counts["single_hand_images"], counts["interacting_images"]) == (EVALUATE["single"], EVALUATE["interacting"])
    assert counts["mrrpe_pairs"] == EVALUATE["mrrpe_pairs"] and counts["handedness_images"] == EVALUATE["handedness_images"]


def test_a_hand_without_prediction_is_left_out_and_counted():
    protocol = PROTOCOLS["interhand"]
    b = _fixture_batch()
    full = protocol.reduce(protocol.rows(b), np.ones(len(b), bool))
    pred = {k: v.copy() for k, v in b.pred.items()}
    dropped = np.flatnonzero(b.hands["left"].present & b.hands["left"].joints_valid[:, 0])[:5]  # wrist valid
    pred[("left", "3d")][dropped] = np.nan
    partial = protocol.reduce(protocol.rows(dataclasses.replace(b, pred=pred)), np.ones(len(b), bool))
    assert partial["counts"]["hands_missing"] == 5
    assert partial["metrics"]["mpjpe_all_mm"] != full["metrics"]["mpjpe_all_mm"]
    assert partial["counts"]["mrrpe_pairs"] < full["counts"]["mrrpe_pairs"]
    assert partial["metrics"]["handedness_accuracy"] < full["metrics"]["handedness_accuracy"]


def test_eval_reads_the_converted_rows(outs, tmp_path):
    """The GT as prediction scores 0 everywhere; the hand types come from the rows' sides (4 single, 3 both)."""
    from handdata.core.schema import fixed_list_to_numpy
    from handdata.evaluation import evaluate, write_predictions

    table = handdata.open(outs["test"]).to_table()
    sides = {f"{s}_joints_3d": np.where(table.column(f"{s}_valid").to_numpy(zero_copy_only=False)[:, None, None],
                                        np.nan_to_num(fixed_list_to_numpy(table.column(f"{s}_joints_3d"))), np.nan)
             for s in ("right", "left")}  # joints without a value (invalid) predicted at 0
    path = write_predictions(tmp_path / "gt.parquet", table.column("sample_id").to_pylist(), **sides)
    report = evaluate(outs["test"], path, protocol="interhand")
    assert report["metrics"]["mpjpe_all_mm"] == 0 and report["metrics"]["mrrpe_mm"] == 0
    assert report["metrics"]["handedness_accuracy"] == 1
    assert (report["counts"]["single_hand_images"], report["counts"]["interacting_images"]) == (4, 3)


def test_overlap_tells_the_splits_captures_apart(outs, tmp_path):
    """Captures are numbered per split (images/test/Capture3 is not images/train/Capture3): the test sample reuses
    the train sample's capture numbers, sequence names, cameras and frame numbers, and shares no frame with it."""
    from handdata.evaluation.overlap import overlap

    train = handdata.open(outs["train"]).to_table(columns=["sequence", "camera", "frame"]).to_pylist()
    test = handdata.open(outs["test"]).to_table(columns=["sequence", "camera", "frame"]).to_pylist()
    strip = lambda r: (r["sequence"].split("/", 1)[1], r["camera"], r["frame"])
    assert {strip(r) for r in test} <= {strip(r) for r in train}  # the same names but for the split
    report = overlap([outs["train"]], [outs["test"]], out=tmp_path / "shared.parquet", workers=1)
    assert [(p.eval_rows, p.eval_rows_shared, p.counts) for p in report.pairs] == [
        (7, 0, {"identity": 0, "bytes": 0, "perceptual": 0})]


def test_no_prediction_at_all_scores_nothing(outs, tmp_path):
    """An image without any predicted hand is a missing prediction, not a handedness error: predictions of NaN
    only give no number, and eval says so (the official code has a prediction for every image)."""
    from handdata.evaluation import evaluate, write_predictions
    from handdata.io.errors import HanddataError

    ids = handdata.open(outs["test"]).to_table(columns=["sample_id"]).column("sample_id").to_pylist()
    path = write_predictions(tmp_path / "nan.parquet", ids, right_joints_3d=[None] * len(ids))
    with pytest.raises(HanddataError, match="nothing scored"):
        evaluate(outs["test"], path, protocol="interhand")
