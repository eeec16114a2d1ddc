"""`handdata eval`: the `handdata` protocol's metrics against hand-computed cases, the predictions' checks, and
real converted datasets through the CLI (the other protocols' parity with their official code: test_protocols.py)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.io.errors import HanddataError
from handdata.evaluation import PROTOCOLS, evaluate
from handdata.evaluation.predictions import align
from handdata.evaluation.protocol import score
from handdata.converters import convert
from handdata.core.schema import fixed_list_to_numpy

N = 6
SIDES = ("right", "left")


def _hand(rng, centre):
    return centre + rng.normal(0, 0.03, (21, 3))


class TableDataset:
    """What the scorer reads of a dataset (column names and record batches), over an in-memory table."""

    def __init__(self, table: pa.Table):
        self.table = table
        self.column_names = table.column_names

    def iter_batches(self, columns):
        yield from self.table.select(columns).to_batches(max_chunksize=4)


def _fixed(values: np.ndarray) -> pa.Array:
    array = pa.array(np.asarray(values, np.float64).reshape(-1))
    for size in reversed(values.shape[1:]):
        array = pa.FixedSizeListArray.from_arrays(array, size)
    return array


def _gt(rng=None, wrist_valid=True) -> dict:
    rng = rng or np.random.default_rng(0)
    gt = {"sample_id": np.array([f"d/s{i % 2}/c/{i}" for i in range(N)], dtype=object)}
    for side, x in zip(SIDES, (0.1, -0.1)):
        j3 = np.stack([_hand(rng, (x, 0.0, 0.5)) for _ in range(N)])
        j2 = 500 * j3[..., :2] / j3[..., 2:] + 320
        valid = np.ones((N, 21), bool)
        valid[:, 0] = wrist_valid
        gt[side] = {"joints_3d": j3, "joints_2d": j2, "joints_valid": valid,
                    "bbox": np.concatenate([j2.min(1), j2.max(1)], 1), "eval_box": np.full((N, 4), np.nan)}
    return gt


def _dataset(gt: dict) -> TableDataset:
    ids = list(gt["sample_id"])
    columns = {"sample_id": pa.array(ids), "dataset": pa.array(["d"] * N), "sequence": pa.array([i.split("/")[1] for i in ids]),
               "camera": pa.array(["c"] * N), "frame": pa.array(np.arange(N)), "image_width": pa.array([640] * N),
               "image_height": pa.array([640] * N), "intrinsics": _fixed(np.tile([500.0, 500, 320, 320], (N, 1))),
               "meta": pa.array(["{}"] * N)}
    for side in SIDES:
        h = gt[side]
        columns[f"{side}_valid"] = pa.array([True] * N)
        for name in ("joints_3d", "joints_2d", "bbox", "eval_box"):
            columns[f"{side}_{name}"] = _fixed(h[name])
        columns[f"{side}_joints_valid"] = pa.FixedSizeListArray.from_arrays(pa.array(h["joints_valid"].reshape(-1)), 21)
    return TableDataset(pa.table(columns))


def _table(ids, **columns) -> pa.Table:
    """Predictions as a user writes them: nested lists (None: no prediction for that hand)."""
    data = {"sample_id": list(ids)}
    for name, values in columns.items():
        data[name] = [None if v is None else np.asarray(v).tolist() for v in values]
    return pa.table(data)


def _score(gt, table: pa.Table | None = None, **columns) -> dict:
    table = table if table is not None else _table(gt["sample_id"], **columns)
    predictions = align(table, pa.array(list(gt["sample_id"])), "<test>")
    return score(_dataset(gt), predictions, [PROTOCOLS["handdata"]])["handdata"]


def test_a_translated_prediction_has_zero_mpjpe_and_mrrpe():
    gt = _gt()
    shift = np.array([0.3, -0.2, 0.1])
    m = _score(gt, right_joints_3d=gt["right"]["joints_3d"] + shift, left_joints_3d=gt["left"]["joints_3d"] + shift)
    m = m["metrics"]
    assert m["mpjpe_mm"]["all"] == pytest.approx(0, abs=1e-6) and m["mrrpe_mm"] == pytest.approx(0, abs=1e-6)
    assert m["pa_mpjpe_mm"]["all"] == pytest.approx(0, abs=1e-6)


def test_a_rotated_scaled_copy_has_zero_pa_mpjpe_but_not_mpjpe():
    gt = _gt()
    R = cv2.Rodrigues(np.array([0.4, -0.3, 0.8]))[0]
    pred = {s: 1.7 * gt[s]["joints_3d"] @ R.T + np.array([0.05, 0.0, 0.2]) for s in SIDES}
    m = _score(gt, right_joints_3d=pred["right"], left_joints_3d=pred["left"])["metrics"]
    assert m["pa_mpjpe_mm"]["all"] == pytest.approx(0, abs=1e-6)
    assert m["mpjpe_mm"]["all"] > 10
    # every aligned error is 0 or ~1e-13 mm: under every threshold but perhaps 0 mm (1 of 100), so the area is
    # 1 - (1 - z) 0.5 / 99 for the share z of errors that come out exactly 0 (FreiHAND's EvalUtil counts e <= t)
    assert 1 - 0.5 / 99 - 1e-12 <= m["auc_pa_3d_0_50mm"]["all"] <= 1 and m["auc_3d_0_50mm"]["all"] < 0.9


def test_a_mirrored_prediction_is_not_aligned_away():
    """The similarity has det R = +1: a reflected hand keeps an error (FreiHAND's alignment would remove it)."""
    gt = _gt()
    mirrored = {s: gt[s]["joints_3d"] * np.array([-1.0, 1.0, 1.0]) for s in SIDES}
    m = _score(gt, right_joints_3d=mirrored["right"], left_joints_3d=mirrored["left"])["metrics"]
    assert m["pa_mpjpe_mm"]["all"] > 5


def _offsets(rng, n, mm):
    directions = rng.normal(size=(n, 21, 3))
    return directions / np.linalg.norm(directions, axis=-1, keepdims=True) * mm / 1000


def test_a_10mm_offset_on_the_valid_joints_gives_mpjpe_10_and_invalid_joints_do_not_count():
    rng = np.random.default_rng(1)
    gt = _gt(wrist_valid=False)  # the wrist known (the root) but not scored, as Ego-Exo4D's can be
    pred = {}
    for s in SIDES:
        pred[s] = gt[s]["joints_3d"] + _offsets(rng, N, 10.0)
        pred[s][:, 0] = gt[s]["joints_3d"][:, 0]  # the root where the GT's is
    gt["right"]["joints_valid"][:, 7] = False
    pred["right"][:, 7] += 1.0  # a metre off, on a joint the GT calls invalid
    m = _score(gt, right_joints_3d=pred["right"], left_joints_3d=pred["left"])["metrics"]
    assert m["mpjpe_mm"]["right"] == pytest.approx(10.0) and m["mpjpe_mm"]["all"] == pytest.approx(10.0)
    gt = _gt(wrist_valid=True)  # the wrist scored too: its root-relative error is 0
    offsets = np.concatenate([np.zeros((N, 1, 3)), _offsets(rng, N, 10.0)[:, 1:]], 1)
    m = _score(gt, right_joints_3d=gt["right"]["joints_3d"] + offsets)["metrics"]
    assert m["mpjpe_mm"]["right"] == pytest.approx(10.0 * 20 / 21)
    assert m["mpjpe_mm"]["left"] is None  # no left predictions column: not scored


def test_mrrpe_against_a_direct_computation():
    rng = np.random.default_rng(2)
    gt = _gt()
    pred = {s: gt[s]["joints_3d"] + rng.normal(0, 0.02, (N, 21, 3)) for s in SIDES}
    gt["left"]["joints_valid"][2, 0] = False  # frame 2 has no valid left wrist: out of MRRPE
    m = _score(gt, right_joints_3d=pred["right"], left_joints_3d=pred["left"])
    expected = []
    for i in range(N):
        if i == 2:
            continue
        d_pred = pred["left"][i, 0] - pred["right"][i, 0]
        d_gt = gt["left"]["joints_3d"][i, 0] - gt["right"]["joints_3d"][i, 0]
        expected.append(1000 * np.sqrt(((d_pred - d_gt) ** 2).sum()))
    assert m["metrics"]["mrrpe_mm"] == pytest.approx(np.mean(expected))
    assert m["counts"]["frames_mrrpe"] == N - 1


def test_2d_l2_is_measured_in_the_224_crop_of_the_eval_box_or_the_15x_box():
    gt = _gt()
    offset = np.array([3.0, 4.0])  # 5 px everywhere
    box = gt["right"]["bbox"]
    sides = np.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])
    m = _score(gt, right_joints_2d=gt["right"]["joints_2d"] + offset)["metrics"]
    assert m["l2_crop224_px"]["right"] == pytest.approx(np.mean(5 * 224 / (1.5 * sides)))
    gt["right"]["eval_box"][:] = [100, 100, 300, 300]  # EpicHands' stored crops: 200 px
    m = _score(gt, right_joints_2d=gt["right"]["joints_2d"] + offset)["metrics"]
    assert m["l2_crop224_px"]["right"] == pytest.approx(5 * 224 / 200)


def test_2d_pck_thresholds_are_fractions_of_the_gt_boxs_longer_side():
    gt = _gt()
    box = gt["right"]["bbox"]
    sides = np.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])
    pred = gt["right"]["joints_2d"].copy()
    pred[:, :7, 0] += 0.07 * sides[:, None]  # 7 joints between 0.05 and 0.1 of the box, 7 beyond 0.15, 7 exact
    pred[:, 7:14, 0] += 0.2 * sides[:, None]
    m = _score(gt, right_joints_2d=pred)["metrics"]
    assert m["pck_2d_0.05"]["right"] == pytest.approx(7 / 21)
    assert m["pck_2d_0.1"]["right"] == pytest.approx(14 / 21) and m["pck_2d_0.15"]["right"] == pytest.approx(14 / 21)


def test_3d_auc_bounds():
    gt = _gt()
    rng = np.random.default_rng(3)

    def auc_of(mm):
        pred = gt["right"]["joints_3d"] + np.concatenate([np.zeros((N, 1, 3)), _offsets(rng, N, mm)[:, 1:]], 1)
        return _score(gt, right_joints_3d=pred)["metrics"]["auc_3d_0_50mm"]["right"]

    assert auc_of(60.0) == pytest.approx(1 / 21, abs=1e-9)  # only the wrist (0 error) is ever within 50 mm
    # FreiHAND's EvalUtil: per joint, PCK(t) over 100 thresholds 0-50 mm, trapezoid area / 50; mean over joints
    thresholds = np.linspace(0, 50, 100)
    off = (thresholds >= 25.3).astype(float)  # a joint 25.3 mm off counts from that threshold on
    area = sum((off[k] + off[k + 1]) / 2 * (thresholds[k + 1] - thresholds[k]) for k in range(len(off) - 1))
    expected = (1 * 1 + 20 * area / 50) / 21
    assert auc_of(25.3) == pytest.approx(expected, abs=1e-9)


def test_missing_predictions_are_counted_and_bad_predictions_refused():
    gt = _gt()
    right = list(gt["right"]["joints_3d"])
    right[1] = None
    report = _score(gt, right_joints_3d=right, left_joints_3d=gt["left"]["joints_3d"])
    assert report["counts"]["hands_missing"] == 1 and report["counts"]["hands_predicted"] == 2 * N - 1
    report = _score(gt, _table(gt["sample_id"][:3], right_joints_3d=gt["right"]["joints_3d"][:3]))
    assert report["counts"]["hands_missing"] == N + 3  # 3 right hands and every left hand of the dataset
    ids = pa.array(list(gt["sample_id"]))
    one = gt["right"]["joints_3d"][:1]
    with pytest.raises(HanddataError, match="sample_id d/x/c/9: not in the dataset"):
        align(_table(["d/x/c/9"], right_joints_3d=one), ids, "preds.parquet")
    with pytest.raises(HanddataError, match="predicted more than once"):
        align(_table([gt["sample_id"][0]] * 2, right_joints_3d=[one[0]] * 2), ids, "p")
    with pytest.raises(HanddataError, match="expected 21 x 3"):
        align(_table(gt["sample_id"][:1], right_joints_3d=[np.zeros((20, 3))]), ids, "p")
    with pytest.raises(HanddataError, match=r"right_joints3d \(did you mean right_joints_3d\?\)"):
        align(_table(gt["sample_id"][:1], right_joints3d=one), ids, "p")
    bad = one.copy()
    bad[0, 3, 0] = np.nan
    with pytest.raises(HanddataError, match="NaN for some joints"):
        _score(gt, _table(gt["sample_id"][:1], right_joints_3d=bad))
    with pytest.raises(HanddataError, match="beyond"):
        _score(gt, _table(gt["sample_id"][:1], right_joints_3d=one + 1e7))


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
    for side in SIDES:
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
    assert "mpjpe_mm" in result.output and "under handdata" in result.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["protocol"]["name"] == "handdata" and report["protocol"]["choices"]["root"].startswith("the wrist")
    assert report["metrics"]["mpjpe_mm"]["all"] == pytest.approx(np.mean(expected), abs=1e-3)
    assert report["counts"]["hands"] == len(expected) and report["counts"]["hands_missing"] == 0
    assert sum(part["counts"]["hands"] for part in report["by"].values()) == len(expected)
    result = cli("eval", assemblyhands_val, path, "--protocol", "all")
    assert result.exit_code == 0, result.output
    for name in ("handdata", "wildhands", "assemblyhands", "arctic", "freihand"):
        assert name in result.output
    unknown = tmp_path / "unknown.parquet"
    pq.write_table(_table(["assemblyhands/nope/HMC_1/0"], right_joints_3d=[np.zeros((21, 3))]), unknown)
    result = cli("eval", assemblyhands_val, unknown)
    assert result.exit_code == 2 and "assemblyhands/nope/HMC_1/0" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    result = cli("eval", assemblyhands_val, path, "--protocol", "egoexo")
    assert result.exit_code == 2 and "expected one of" in result.stderr


def test_epichands_under_both_protocols(tmp_path):
    """handdata: the error in the stored 224 crop of each hand; wildhands: pixels of the whole image letterboxed
    into 224, the GT truncated plus one (data_utils.py:42-44), every valid joint pooled, hands with > 3 joints."""
    from handdata.converters import epichands
    from handdata.samples.epichands import write_epichands_sample

    write_epichands_sample(tmp_path, frames_per_video=3)
    convert("epichands", tmp_path / "visor", tmp_path / "out",
            epichands.Options(keypoints=tmp_path / "epic_hands" / "hands_5000.pkl",
                              detections=tmp_path / "hands23" / "result.json"), workers=1)
    data = handdata.open(tmp_path / "out")
    table = data.to_table()
    columns, expected, pooled = {}, [], []
    width, height = table.column("image_width").to_numpy(), table.column("image_height").to_numpy()
    for side in SIDES:
        j2 = fixed_list_to_numpy(table.column(f"{side}_joints_2d"))
        box = fixed_list_to_numpy(table.column(f"{side}_eval_box"))
        valid = np.array(table.column(f"{side}_joints_valid").to_pylist(), bool)
        present = np.array(table.column(f"{side}_valid").to_pylist(), bool) & valid.any(1)
        pred = [np.nan_to_num(j) + [6.0, 8.0] if p else None for j, p in zip(j2, present)]
        columns[f"{side}_joints_2d"] = pred
        expected += [10 * 224 / (b[2] - b[0]) for b, p in zip(box, present) if p]
        for i in np.flatnonzero(present & (valid.sum(1) > 3)):
            scale, centre = 224 / max(width[i], height[i]), np.array([width[i], height[i]]) / 2
            for j in np.flatnonzero(valid[i]):
                g = np.trunc(scale * (j2[i, j] - centre) + 112) + 1
                pooled.append(np.linalg.norm(scale * (pred[i][j] - centre) + 112 - g))
    report = evaluate(data, _table(table.column("sample_id").to_pylist(), **columns))
    assert report["metrics"]["l2_crop224_px"]["all"] == pytest.approx(np.mean(expected))
    assert "mpjpe_mm" not in report["metrics"]
    report = evaluate(data, _table(table.column("sample_id").to_pylist(), **columns), protocol="wildhands")
    assert report["metrics"]["pix_err/h"] == pytest.approx(np.mean(pooled))
    assert "mpjpe/ra/h" not in report["metrics"]  # EpicHands is scored in 2D only (wrapper.py:51-54)
