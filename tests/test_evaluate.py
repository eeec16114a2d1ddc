"""`handdata eval`: each metric against a hand-computed case, counts, errors, and real converted datasets."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.errors import HanddataError
from handdata.evaluate import GroundTruth, align_predictions, evaluate, score
from handdata.run import convert
from handdata.schema import fixed_list_to_numpy

N = 6


def _hand(rng, centre):
    return centre + rng.normal(0, 0.03, (21, 3))


def _gt(rng=None, wrist_valid=True) -> GroundTruth:
    rng = rng or np.random.default_rng(0)
    j3 = {"right": np.stack([_hand(rng, (0.1, 0.0, 0.5)) for _ in range(N)]),
          "left": np.stack([_hand(rng, (-0.1, 0.0, 0.5)) for _ in range(N)])}
    valid = {s: np.ones((N, 21), bool) for s in j3}
    if not wrist_valid:
        for s in valid:
            valid[s][:, 0] = False
    j2 = {s: 500 * j3[s][..., :2] / j3[s][..., 2:] + 320 for s in j3}
    bbox = {s: np.concatenate([j2[s].min(1), j2[s].max(1)], 1) for s in j3}
    return GroundTruth(sample_id=np.array([f"d/s{i % 2}/c/{i}" for i in range(N)], dtype=object),
                       groups={"sequence": np.array([f"s{i % 2}" for i in range(N)], dtype=object),
                               "camera": np.array(["c"] * N, dtype=object)},
                       joints_3d=j3, joints_2d=j2, joints_valid=valid, present={s: np.ones(N, bool) for s in j3},
                       bbox=bbox, eval_box={s: np.full((N, 4), np.nan) for s in j3}, meta=["{}"] * N,
                       frame=np.arange(N))


def _table(ids, **columns) -> pa.Table:
    """Predictions as a user writes them: nested lists (None: no prediction for that hand)."""
    data = {"sample_id": list(ids)}
    for name, values in columns.items():
        data[name] = [None if v is None else np.asarray(v).tolist() for v in values]
    return pa.table(data)


def _score(gt, **columns):
    return score(gt, align_predictions(_table(gt.sample_id, **columns), gt, "<test>"))


def test_ground_truth_against_itself_is_zero_everywhere():
    gt = _gt()
    report = _score(gt, right_joints_3d=gt.joints_3d["right"], left_joints_3d=gt.joints_3d["left"],
                    right_joints_2d=gt.joints_2d["right"], left_joints_2d=gt.joints_2d["left"])
    m = report["metrics"]
    for key in ("mpjpe_mm", "pa_mpjpe_mm", "l2_224_px"):
        assert all(abs(v) < 1e-6 for v in m[key].values()), key
    assert abs(m["mrrpe_mm"]) < 1e-9
    assert m["auc_3d_0_50mm"]["all"] == pytest.approx(1.0) and m["pck_2d_0.05"]["all"] == 1.0
    assert report["counts"]["hands"] == 2 * N and report["counts"]["hands_missing"] == 0
    assert report["counts"]["frames_mrrpe"] == N


def test_a_translated_prediction_has_zero_mpjpe_and_mrrpe():
    gt = _gt()
    shift = np.array([0.3, -0.2, 0.1])
    m = _score(gt, right_joints_3d=gt.joints_3d["right"] + shift, left_joints_3d=gt.joints_3d["left"] + shift)["metrics"]
    assert m["mpjpe_mm"]["all"] == pytest.approx(0, abs=1e-6) and m["mrrpe_mm"] == pytest.approx(0, abs=1e-6)
    assert m["pa_mpjpe_mm"]["all"] == pytest.approx(0, abs=1e-6)


def test_a_rotated_scaled_copy_has_zero_pa_mpjpe_but_not_mpjpe():
    gt = _gt()
    R = cv2.Rodrigues(np.array([0.4, -0.3, 0.8]))[0]
    pred = {s: 1.7 * gt.joints_3d[s] @ R.T + np.array([0.05, 0.0, 0.2]) for s in ("right", "left")}
    m = _score(gt, right_joints_3d=pred["right"], left_joints_3d=pred["left"])["metrics"]
    assert m["pa_mpjpe_mm"]["all"] == pytest.approx(0, abs=1e-6)
    assert m["mpjpe_mm"]["all"] > 10
    # every aligned error is ~1e-13 mm: above the 0 mm threshold only (1 of 100), as FreiHAND's EvalUtil counts it
    assert m["auc_pa_3d_0_50mm"]["all"] == pytest.approx(1 - 0.5 / 99) and m["auc_3d_0_50mm"]["all"] < 0.9


def _offsets(rng, n, mm):
    directions = rng.normal(size=(n, 21, 3))
    return directions / np.linalg.norm(directions, axis=-1, keepdims=True) * mm / 1000


def test_a_10mm_offset_on_the_valid_joints_gives_mpjpe_10_and_invalid_joints_do_not_count():
    rng = np.random.default_rng(1)
    gt = _gt(wrist_valid=False)  # the wrist known (the root) but not scored, as Ego-Exo4D's can be
    pred = {}
    for s in ("right", "left"):
        pred[s] = gt.joints_3d[s] + _offsets(rng, N, 10.0)
        pred[s][:, 0] = gt.joints_3d[s][:, 0]  # the root where the GT's is
    gt.joints_valid["right"][:, 7] = False
    pred["right"][:, 7] += 1.0  # a metre off, on a joint the GT calls invalid
    m = _score(gt, right_joints_3d=pred["right"], left_joints_3d=pred["left"])["metrics"]
    assert m["mpjpe_mm"]["right"] == pytest.approx(10.0) and m["mpjpe_mm"]["all"] == pytest.approx(10.0)
    gt_valid_wrist = _gt(wrist_valid=True)  # the wrist scored too: its root-relative error is 0
    m = _score(gt_valid_wrist, right_joints_3d=gt_valid_wrist.joints_3d["right"] + np.concatenate(
        [np.zeros((N, 1, 3)), _offsets(rng, N, 10.0)[:, 1:]], 1))["metrics"]
    assert m["mpjpe_mm"]["right"] == pytest.approx(10.0 * 20 / 21)
    assert m["mpjpe_mm"]["left"] is None  # no left predictions column: not scored


def test_mrrpe_against_a_direct_computation():
    rng = np.random.default_rng(2)
    gt = _gt()
    pred = {s: gt.joints_3d[s] + rng.normal(0, 0.02, (N, 21, 3)) for s in ("right", "left")}
    gt.joints_valid["left"][2, 0] = False  # frame 2 has no valid left wrist: out of MRRPE
    m = _score(gt, right_joints_3d=pred["right"], left_joints_3d=pred["left"])
    expected = []
    for i in range(N):
        if i == 2:
            continue
        d_pred = pred["left"][i, 0] - pred["right"][i, 0]
        d_gt = gt.joints_3d["left"][i, 0] - gt.joints_3d["right"][i, 0]
        expected.append(1000 * np.sqrt(((d_pred - d_gt) ** 2).sum()))
    assert m["metrics"]["mrrpe_mm"] == pytest.approx(np.mean(expected))
    assert m["counts"]["frames_mrrpe"] == N - 1


def test_2d_l2_is_measured_in_the_224_crop_of_the_eval_box_or_the_15x_box():
    gt = _gt()
    offset = np.array([3.0, 4.0])  # 5 px everywhere
    sides = np.maximum(gt.bbox["right"][:, 2] - gt.bbox["right"][:, 0], gt.bbox["right"][:, 3] - gt.bbox["right"][:, 1])
    m = _score(gt, right_joints_2d=gt.joints_2d["right"] + offset)["metrics"]
    assert m["l2_224_px"]["right"] == pytest.approx(np.mean(5 * 224 / (1.5 * sides)))
    gt.eval_box["right"][:] = [100, 100, 300, 300]  # EpicHands' stored crops: 200 px
    m = _score(gt, right_joints_2d=gt.joints_2d["right"] + offset)["metrics"]
    assert m["l2_224_px"]["right"] == pytest.approx(5 * 224 / 200)


def test_2d_pck_thresholds_are_fractions_of_the_gt_boxs_longer_side():
    gt = _gt()
    sides = np.maximum(gt.bbox["right"][:, 2] - gt.bbox["right"][:, 0], gt.bbox["right"][:, 3] - gt.bbox["right"][:, 1])
    pred = gt.joints_2d["right"].copy()
    pred[:, :7, 0] += 0.07 * sides[:, None]  # 7 joints between 0.05 and 0.1 of the box, 7 beyond 0.15, 7 exact
    pred[:, 7:14, 0] += 0.2 * sides[:, None]
    m = _score(gt, right_joints_2d=pred)["metrics"]
    assert m["pck_2d_0.05"]["right"] == pytest.approx(7 / 21)
    assert m["pck_2d_0.1"]["right"] == pytest.approx(14 / 21) and m["pck_2d_0.15"]["right"] == pytest.approx(14 / 21)


def test_3d_auc_bounds():
    gt = _gt()
    rng = np.random.default_rng(3)
    def auc_of(mm):
        pred = gt.joints_3d["right"] + np.concatenate([np.zeros((N, 1, 3)), _offsets(rng, N, mm)[:, 1:]], 1)
        return _score(gt, right_joints_3d=pred)["metrics"]["auc_3d_0_50mm"]["right"]
    assert auc_of(60.0) == pytest.approx(1 / 21, abs=1e-9)  # only the wrist (0 error) is ever within 50 mm
    assert 0.48 < auc_of(25.0) < 0.55  # half the curve, plus the wrist's share


def test_missing_predictions_are_counted_and_unknown_ids_refused():
    gt = _gt()
    right = list(gt.joints_3d["right"])
    right[1] = None
    report = _score(gt, right_joints_3d=right, left_joints_3d=gt.joints_3d["left"])
    assert report["counts"]["hands_missing"] == 1 and report["counts"]["hands_predicted"] == 2 * N - 1
    partial = _table(gt.sample_id[:3], right_joints_3d=gt.joints_3d["right"][:3])
    report = score(gt, align_predictions(partial, gt, "<test>"))
    assert report["counts"]["hands_missing"] == N + 3  # 3 right hands and every left hand of the dataset
    with pytest.raises(HanddataError, match="sample_id d/x/c/9: not in the dataset"):
        align_predictions(_table(["d/x/c/9"], right_joints_3d=[gt.joints_3d["right"][0]]), gt, "preds.parquet")
    with pytest.raises(HanddataError, match="predicted more than once"):
        align_predictions(_table([gt.sample_id[0]] * 2, right_joints_3d=[gt.joints_3d["right"][0]] * 2), gt, "p")
    with pytest.raises(HanddataError, match="expected 21 x 3"):
        align_predictions(_table(gt.sample_id[:1], right_joints_3d=[np.zeros((20, 3))]), gt, "p")
    bad = gt.joints_3d["right"][:1].copy()
    bad[0, 3, 0] = np.nan
    with pytest.raises(HanddataError, match="NaN"):
        align_predictions(_table(gt.sample_id[:1], right_joints_3d=bad), gt, "p")


# ----------------------------------------------------------------------------------- on converted datasets


@pytest.fixture(scope="module")
def assemblyhands_val(tmp_path_factory):
    from handdata.converters import assemblyhands
    from handdata.samples.assemblyhands import write_assemblyhands_sample

    base = tmp_path_factory.mktemp("ah_val")
    sample = write_assemblyhands_sample(base / "root", split="val")
    convert("assemblyhands", sample.root, base / "out", assemblyhands.Options(split="val"), workers=1)
    return base / "out"


def test_assemblyhands_val_through_the_cli(assemblyhands_val, tmp_path, cli):
    table = handdata.open(assemblyhands_val).to_table()
    rng = np.random.default_rng(4)
    columns, expected = {}, []
    for side in ("right", "left"):
        j3 = fixed_list_to_numpy(table.column(f"{side}_joints_3d"))
        valid = np.array(table.column(f"{side}_joints_valid").to_pylist(), bool)
        ok = np.array(table.column(f"{side}_valid").to_pylist(), bool) & np.isfinite(j3[:, 0]).all(1) & valid.any(1)
        pred = j3 + np.concatenate([np.zeros((len(j3), 1, 3)), _offsets(rng, len(j3), 10.0)[:, 1:]], 1)
        columns[f"{side}_joints_3d"] = [p if o else None for p, o in zip(pred, ok)]
        for i in np.nonzero(ok)[0]:  # root-relative error per valid joint, by hand: 0 at the wrist, 10 elsewhere
            errors = [0.0 if j == 0 else 10.0 for j in range(21) if valid[i, j]]
            expected.append(np.mean(errors))
    path = tmp_path / "preds.parquet"
    pq.write_table(_table(table.column("sample_id").to_pylist(), **columns), path)
    result = cli("eval", assemblyhands_val, path, "--json", tmp_path / "report.json", "--by", "sequence")
    assert result.exit_code == 0, result.output
    assert "mpjpe_mm" in result.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["metrics"]["mpjpe_mm"]["all"] == pytest.approx(np.mean(expected), abs=1e-3)
    assert report["counts"]["hands"] == len(expected) and report["counts"]["hands_missing"] == 0
    assert sum(part["counts"]["hands"] for part in report["by"].values()) == len(expected)
    unknown = tmp_path / "unknown.parquet"
    pq.write_table(_table(["assemblyhands/nope/HMC_1/0"], right_joints_3d=[np.zeros((21, 3))]), unknown)
    result = cli("eval", assemblyhands_val, unknown)
    assert result.exit_code == 2 and "assemblyhands/nope/HMC_1/0" in result.stderr


def test_egoexo4d_export_matches_the_official_files_layout(tmp_path, cli):
    from handdata.samples.egoexo4d import write_egoexo4d_sample

    sample = write_egoexo4d_sample(tmp_path / "egoexo")
    convert("egoexo4d", sample.root, tmp_path / "out", workers=1)
    table = handdata.open(tmp_path / "out").to_table()
    columns = {f"{s}_joints_3d": [None if v is None else v for v in table.column(f"{s}_joints_3d").to_pylist()]
               for s in ("right", "left")}
    for s in ("right", "left"):  # the GT with its NaN joints filled: a prediction is complete
        columns[f"{s}_joints_3d"] = [None if v is None else np.nan_to_num(np.array(v, float)) for v in columns[f"{s}_joints_3d"]]
    path = tmp_path / "preds.parquet"
    pq.write_table(_table(table.column("sample_id").to_pylist(), **columns), path)
    result = cli("eval", tmp_path / "out", path, "--export", "egoexo4d", tmp_path / "egoexo_preds.json")
    assert result.exit_code == 0, result.output
    exported = json.loads((tmp_path / "egoexo_preds.json").read_text())
    gt = json.loads((sample.root / "annotation/manual/ego_pose_gt_anno_val_public.json").read_text())
    compared = 0
    for uid, frames in exported.items():
        for frame, hands in frames.items():
            for key, joints in hands.items():
                valid = np.array(gt[uid][frame][key.replace("_3d", "_valid_3d")], bool)
                np.testing.assert_allclose(np.array(joints)[valid], np.array(gt[uid][frame][key], float)[valid],
                                           atol=1e-6)  # the OpenPose order, metres, as evaluate.py reads them
                compared += 1
    assert compared == 8  # 5 right + 3 left hands of the rows


def test_epichands_scores_2d_in_its_stored_crops(tmp_path):
    from handdata.converters import epichands
    from handdata.samples.epichands import write_epichands_sample

    write_epichands_sample(tmp_path, frames_per_video=3)
    convert("epichands", tmp_path / "visor", tmp_path / "out",
            epichands.Options(keypoints=tmp_path / "epic_hands" / "hands_5000.pkl",
                              detections=tmp_path / "hands23" / "result.json"), workers=1)
    data = handdata.open(tmp_path / "out")
    table = data.to_table()
    columns, expected = {}, []
    for side in ("right", "left"):
        j2 = fixed_list_to_numpy(table.column(f"{side}_joints_2d"))
        box = fixed_list_to_numpy(table.column(f"{side}_eval_box"))
        valid = np.array(table.column(f"{side}_joints_valid").to_pylist(), bool)
        present = np.array(table.column(f"{side}_valid").to_pylist(), bool) & valid.any(1)
        columns[f"{side}_joints_2d"] = [np.nan_to_num(j) + [6.0, 8.0] if p else None for j, p in zip(j2, present)]
        expected += [10 * 224 / (b[2] - b[0]) for b, p in zip(box, present) if p]
    report = evaluate(data, _table(table.column("sample_id").to_pylist(), **columns))
    assert report["metrics"]["l2_224_px"]["all"] == pytest.approx(np.mean(expected))
    assert "mpjpe_mm" not in report["metrics"]
