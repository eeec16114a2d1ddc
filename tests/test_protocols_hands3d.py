"""The dexycb and ho3d protocols and submit files against the official scorers' numbers on fixed arrays.

The datasets are tests/cases.py's DexYCB s0 val sample and HO-3D's evaluation split converted with its released
ground truth; the predictions are tests/protocol_cases.py's formula (noise, 10 cm off, mirrored, scaled, rotated,
zeros; one hand left out in the `missing` runs). Out of tree, on the same files:
- NVlabs/dex-ycb-toolkit@64551b0 hpe_eval.py HPEEvaluator("s0_val").evaluate() on `handdata submit dexycb`'s result
  file (its FreiHAND submodule ywchao/freihand@b48ca4e; open3d, imported by that eval.py for mesh scores only, stood
  in by an empty module). The missing run: the same file, on a tree whose sample 5 is labelled -1.
- shreyashampali/ho3d@2fd6ee1 eval.py main() on `handdata submit ho3d`'s pred.json with the sample's
  evaluation_xyz.json and evaluation_verts.json (db_size, hard-coded to 20137, set to the sample's 10); means
  taken from EvalUtil.get_measures at full precision (scores.txt keeps 6 digits). The missing run: entry 3 removed
  from the GT and from pred.json.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from handdata.converters.dexycb import DEXYCB21_ORDER
from handdata.core.joints import MANO21_NAMES
from handdata.core.schema import fixed_list_to_numpy
from handdata.evaluation import evaluate
from handdata.evaluation.predictions import read_predictions
from handdata.evaluation.submit import check, submit
from handdata.io.errors import HanddataError
from protocol_cases import dexycb_predictions, ho3d_predictions

# hpe_eval.py's results dict: {alignment: {mpjpe (mm), auc}}
DEXYCB_OFFICIAL = {
    "full": {"absolute": (118.31003001041825, 0.3832853068327074),
             "root_relative": (52.094320876023055, 0.3318770933449833),
             "procrustes": (18.205696525394153, 0.6777039361137221)},
    "missing": {"absolute": (117.09325236741763, 0.38446102863280773),
                "root_relative": (51.89830749460333, 0.3327217545008956),
                "procrustes": (18.081762319592578, 0.6794714601463067)},
}
DEXYCB_LABELLED = 327  # the toolkit's "# valid samples" on s0 val of the sample (328 samples, one all -1)
# eval.py's get_measures (mean in m, AUC) for xyz, Procrustes aligned, scale-translation aligned
HO3D_OFFICIAL = {
    "full": {"xyz": (0.09300902179814138, 0.3570226070226071),
             "xyz_procrustes_al": (0.01854410395527522, 0.6602934102934103),
             "xyz_scale_trans_al": (0.05141078051441532, 0.3145502645502646)},
    "missing": {"xyz": (0.100586640951713, 0.3406017850462294),
                "xyz_procrustes_al": (0.020065699872124927, 0.6333172999839667),
                "xyz_scale_trans_al": (0.05575208676380467, 0.2658596547485437)},
}
DROPPED = {"dexycb": (5,), "ho3d": (3,)}


@pytest.fixture(scope="module")
def dexycb(case_output, tmp_path_factory):
    out, root = case_output("dexycb_s0_val")
    folder = tmp_path_factory.mktemp("dexycb_pred")
    return out, {name: dexycb_predictions(out, folder / f"{name}.parquet", drop=DROPPED["dexycb"] if name == "missing"
                                          else ()) for name in ("full", "missing")}


@pytest.fixture(scope="module")
def ho3d(case_output, tmp_path_factory):
    out, root = case_output("ho3d_evaluation_gt")
    folder = tmp_path_factory.mktemp("ho3d_pred")
    return out, {name: ho3d_predictions(out, folder / f"{name}.parquet", drop=DROPPED["ho3d"] if name == "missing"
                                        else ()) for name in ("full", "missing")}


@pytest.mark.parametrize("run", ["full", "missing"])
def test_dexycb_equals_hpe_eval(dexycb, run):
    out, predictions = dexycb
    report = evaluate(out, predictions[run], protocol="dexycb")
    for name, (mpjpe, auc) in DEXYCB_OFFICIAL[run].items():
        assert report["metrics"][name]["mpjpe_mm"] == pytest.approx(mpjpe, rel=1e-6)
        assert report["metrics"][name]["auc"] == pytest.approx(auc, rel=1e-6)
    assert report["counts"] == {"samples": DEXYCB_LABELLED - (run == "missing"), "hands_missing": int(run == "missing")}


@pytest.mark.parametrize("run", ["full", "missing"])
def test_ho3d_equals_eval_py(ho3d, run):
    out, predictions = ho3d
    report = evaluate(out, predictions[run], protocol="ho3d")
    for name, (mean_m, auc) in HO3D_OFFICIAL[run].items():
        assert report["metrics"][f"{name}_mean3d"] == pytest.approx(mean_m * 100, rel=1e-6)  # scores.txt: cm
        assert report["metrics"][f"{name}_auc3d"] == pytest.approx(auc, rel=1e-6)
    assert report["counts"]["hands"] == 10 - (run == "missing")


def test_ho3d_on_the_released_root_only_split_scores_nothing_and_says_so(case_output, ho3d, tmp_path):
    from handdata.converters import ho3d as converter
    from handdata.converters import convert

    _, root = case_output("ho3d_evaluation_gt")
    convert("ho3d", root, tmp_path / "root_only", converter.Options(split="evaluation"), workers=1)
    with pytest.raises(HanddataError) as caught:  # no number: one line with the counts, never an empty report
        evaluate(tmp_path / "root_only", ho3d[1]["full"], protocol="ho3d")
    assert "nothing scored (counts: hands 0, hands_missing 0, hands_root_only 10)" in str(caught.value)


def test_the_dexycb_result_file_is_what_the_toolkit_reads(dexycb, tmp_path):
    out, predictions = dexycb
    summary = submit("dexycb", out, predictions["full"], tmp_path / "results.txt")
    lines = (tmp_path / "results.txt").read_text().splitlines()
    assert summary.hands == len(lines) == DEXYCB_LABELLED  # the -1 frame's hand is not written
    table = read_predictions(predictions["full"])
    import handdata

    rows = handdata.open(out).to_table(columns=["sample_id", "meta", "left_valid"]).to_pylist()
    index = {r["sample_id"]: (json.loads(r["meta"])["dexycb_index"], r["left_valid"]) for r in rows}
    to_toolkit = [MANO21_NAMES.index(n) for n in DEXYCB21_ORDER]
    expected = {}
    for i, sample in enumerate(table.column("sample_id").to_pylist()):
        k, left = index[sample]
        joints = fixed_list_to_numpy(table.column("left_joints_3d" if left else "right_joints_3d").slice(i, 1))[0]
        expected[k] = joints[to_toolkit].astype(np.float64) * 1000.0
    for line in lines:  # hpe_eval.py:121-129's reading
        elems = line.split(",")
        assert len(elems) == 64
        np.testing.assert_array_equal(np.array(elems[1:], np.float64).reshape(21, 3), expected[int(elems[0])])
    assert check(tmp_path / "results.txt", "dexycb", out).ok
    (tmp_path / "short.txt").write_text("\n".join(lines[1:]) + "\n")
    report = check(tmp_path / "short.txt", dataset=out)
    assert not report.ok and "index 0" in report.problems[0]
    with pytest.raises(HanddataError, match="hpe_eval.py:161"):
        submit("dexycb", out, predictions["missing"], tmp_path / "refused.txt")
    assert not (tmp_path / "refused.txt").exists()


def test_the_ho3d_pred_json_is_what_eval_py_reads(ho3d, tmp_path):
    import handdata

    out, predictions = ho3d
    submit("ho3d", out, predictions["full"], tmp_path / "pred.json")
    xyz, verts = json.loads((tmp_path / "pred.json").read_text())
    assert len(xyz) == len(verts) == 10
    table = read_predictions(predictions["full"])
    rows = {r["sample_id"]: json.loads(r["meta"])["list_index"]
            for r in handdata.open(out).to_table(columns=["sample_id", "meta"]).to_pylist()}
    joints = fixed_list_to_numpy(table.column("right_joints_3d"))
    for i, sample in enumerate(table.column("sample_id").to_pylist()):
        k = rows[sample]  # evaluation.txt's order; HO-3D's joint order is mano21's; OpenGL: (x, -y, -z)
        np.testing.assert_array_equal(np.array(xyz[k]), joints[i].astype(np.float64) * [1, -1, -1])
    assert check(tmp_path / "pred.json", "ho3d", out).ok and check(tmp_path / "pred.json").benchmark == "ho3d"
    with pytest.raises(HanddataError, match="eval.py:194-197"):
        submit("ho3d", out, predictions["missing"], tmp_path / "refused.json")
