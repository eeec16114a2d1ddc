"""handdata audit on 3D samples: planted errors of each kind (a bone stretched in one frame, a 2-frame offset in one
sequence, a left/right swap, 2D shifted from the projection) are found by their check, and no clean frame is
flagged; the audit layer leaves flagged hands out of the loaders and of eval."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.converters import arctic
from handdata.converters import convert
from handdata.io.errors import HanddataError
from handdata.quality.audit import audit
from handdata.samples.arctic import write_arctic_sample

INDEX3, INDEX4 = 3, 17  # mano21 (ARCTIC stores mano21)


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("audit")
    root = tmp / "arctic_data" / "data"
    sample = write_arctic_sample(root, num_frames=60, protocols=("p2",), image_sets=("cropped",))
    path = root / "splits" / "p2_train.npy"
    split = np.load(path, allow_pickle=True).item()
    seq_a, seq_b = sorted(split["data_dict"])
    a, b = split["data_dict"][seq_a], split["data_dict"][seq_b]
    offset = sample.misc[seq_a.split("/")[0]]["ioi_offset"]
    fa, fc, fd = 20, 30, 40  # GT rows (image numbers are these + ioi_offset)
    k = a["params"]["K_ego"][fa] if a["params"]["K_ego"].ndim == 3 else a["params"]["K_ego"]
    joints = a["cam_coord"]["joints.right"]
    bone = joints[fa, 0, INDEX4] - joints[fa, 0, INDEX3]
    joints[fa, 0, INDEX4] += 0.6 * bone  # the index tip's bone 60% longer, its 2D where the camera sees it
    uvw = k @ joints[fa, 0, INDEX4]
    a["2d"]["joints.right"][fa, 0, INDEX4] = uvw[:2] / uvw[2]
    a["2d"]["joints.left"][fd, 0] += 80.0  # 2D shifted from the projection (full-resolution px: 24 px stored)
    for group in ("cam_coord", "2d"):  # left and right exchanged in one frame
        r, l = a[group]["joints.right"][fc, 0].copy(), a[group]["joints.left"][fc, 0].copy()
        a[group]["joints.right"][fc, 0], a[group]["joints.left"][fc, 0] = l, r
    for side in ("right", "left"):  # sequence B's 2D two frames ahead of its 3D
        b["2d"][f"joints.{side}"][:-2, 0] = b["2d"][f"joints.{side}"][2:, 0].copy()
    np.save(path, split)
    convert("arctic", root, tmp / "out", arctic.Options(protocol="p2"), workers=1)
    result = audit(tmp / "out", tmp / "report")
    return tmp, result, {"A": seq_a, "B": seq_b, "stretched": fa + offset, "swapped": fc + offset,
                         "shifted": fd + offset}


def _hands(result) -> dict[tuple[str, str], set[str]]:
    out: dict = {}
    for row in result.flags.to_pylist():
        out.setdefault((row["sample_id"], row["side"]), set()).add(row["reason"])
    return out


def test_each_planted_error_is_found_by_its_check(planted):
    tmp, result, p = planted
    flagged = _hands(result)
    sid = lambda seq, frame: f"arctic/{seq}/0/{frame}"  # noqa: E731
    assert "bone_length_3d" in flagged[(sid(p["A"], p["stretched"]), "right")]
    assert "reprojection_2d" in flagged[(sid(p["A"], p["shifted"]), "left")]
    assert {"side_swap"} <= flagged[(sid(p["A"], p["swapped"]), "right")]
    assert {"side_swap"} <= flagged[(sid(p["A"], p["swapped"]), "left")]
    offsets = [r for r in result.flags.to_pylist() if r["reason"] == "frame_offset"]
    assert offsets and {r["sample_id"].split("/0/")[0] for r in offsets} == {f"arctic/{p['B']}"}
    assert {r["value"] for r in offsets} == {2.0}  # 2D(t) matches 3D(t + 2)
    table = handdata.open(tmp / "out").to_table(columns=["sample_id", "sequence", "right_valid", "left_valid"])
    b_hands = sum(r[f"{s}_valid"] for r in table.to_pylist() if r["sequence"] == p["B"] for s in ("right", "left"))
    assert len(offsets) == b_hands  # every hand of the shifted sequence


def test_no_clean_frame_is_flagged(planted):
    tmp, result, p = planted
    planted_rows = {f"arctic/{p['A']}/0/{p[k]}" for k in ("stretched", "swapped", "shifted")}
    for (sample_id, _), reasons in _hands(result).items():
        assert sample_id in planted_rows or sample_id.startswith(f"arctic/{p['B']}/"), (sample_id, reasons)


def test_the_report_files(planted):
    tmp, result, _ = planted
    summary = json.loads((tmp / "report" / "summary.json").read_text())
    assert summary["hands_flagged"] == result.flagged and summary["checks"]["bone_length_3d"]["threshold"] == 0.25
    assert all(c["why"] for c in summary["checks"].values())
    flags = pq.read_table(tmp / "report" / "flags.parquet")
    assert set(flags.column_names) >= {"sample_id", "side", "reason", "value", "threshold"}
    page = (tmp / "report" / "report.html").read_text()
    assert "bone_length_3d" in page and "<svg" in page and "data:image/jpeg;base64" in page


def test_the_audit_layer_leaves_flagged_hands_out(planted):
    from handdata.loaders.crops import HandCrops

    tmp, result, _ = planted
    flagged = _hands(result)
    every = HandCrops(tmp / "out")
    kept = HandCrops(tmp / "out", layers=["audit"], exclude_flags=["bone_length_3d", "side_swap"])
    dropped = {k for k, v in flagged.items() if v & {"bone_length_3d", "side_swap"}}
    assert len(every) - len(kept) == len(dropped) > 0
    ids = {(kept[i]["sample_id"], kept[i]["side"]) for i in range(len(kept))}
    assert not ids & dropped
    with pytest.raises(HanddataError):
        HandCrops(tmp / "out", exclude_flags=["side_swap"])  # no audit layer asked for: say so


def test_eval_leaves_flagged_hands_out(planted, tmp_path):
    from handdata.evaluation import evaluate

    tmp, result, _ = planted
    table = handdata.open(tmp / "out").to_table(columns=["sample_id", "right_joints_3d", "left_joints_3d"])
    pq.write_table(table, tmp_path / "gt_as_predictions.parquet")  # exact predictions: every error is 0 mm
    every = evaluate(tmp / "out", tmp_path / "gt_as_predictions.parquet")
    kept = evaluate(tmp / "out", tmp_path / "gt_as_predictions.parquet", exclude_flags=["frame_offset", "side_swap"])
    flagged = {k for k, v in _hands(result).items() if v & {"frame_offset", "side_swap"}}
    assert every["counts"]["hands"] - kept["counts"]["hands"] == len(flagged) > 0
    assert kept["exclude_flags"] == ["frame_offset", "side_swap"]
    from handdata.samples.h2o import write_h2o_sample

    write_h2o_sample(tmp_path / "h2o")
    convert("h2o", tmp_path / "h2o", tmp_path / "h2o_out", workers=1)  # a dataset never audited
    with pytest.raises(HanddataError) as caught:
        evaluate(tmp_path / "h2o_out", tmp_path / "gt_as_predictions.parquet", exclude_flags=["side_swap"])
    assert "has no audit layer" in str(caught.value)


def test_the_checks_as_jobs_of_whole_sequences_give_the_one_pass_flags(planted, monkeypatch):
    """handdata audit runs whole sequences as jobs of the runner (here a job per sequence, in two worker processes):
    the flags, in their order, and the measures are those of one pass over the whole dataset."""
    from handdata.core.options import RunOptions
    from handdata.quality import audit as audit_module

    tmp, _, _ = planted
    rows, hands = audit_module._load(tmp / "out")
    whole, measures = audit_module.audit_flags(rows, hands)
    monkeypatch.setattr(audit_module, "JOB_ROWS", 1)
    assert len(audit_module._sequence_jobs(rows)) == 2
    flags, parts = audit_module._checks_as_jobs(rows, hands, RunOptions(workers=2))
    assert {f[3] for f in whole} >= {"bone_length_3d", "frame_offset", "side_swap", "reprojection_2d"}
    assert flags == whole
    assert set(parts) == set(measures)
    for reason, values in measures.items():
        assert np.array_equal(np.sort(parts[reason]), np.sort(values), equal_nan=True), reason


def test_the_audit_reads_the_rows_under_the_lock_it_writes_the_layer_with(demo_dir, tmp_path, monkeypatch):
    """A concurrent `convert --overwrite` holds the dataset's lock: the audit stops before reading a row (it used to
    compute its flags first, then fail with KeyError or write the old rows' flags); while it computes them, the
    lock is held (a convert started then is refused)."""
    import shutil

    import handdata.quality.audit as audit_module
    from handdata.dataset.outdir import OutputLock

    dataset = tmp_path / "h2o"
    shutil.copytree(demo_dir / "h2o", dataset)
    computed = []
    real = audit_module.audit_flags

    def flags_while_another_run_tries(rows, hands, *rest):
        with pytest.raises(HanddataError, match="another handdata run .* is writing here"):
            with OutputLock(dataset):
                pass
        computed.append(len(rows["sample_id"]))
        return real(rows, hands, *rest)
    monkeypatch.setattr(audit_module, "audit_flags", flags_while_another_run_tries)
    with OutputLock(dataset):  # the other run
        with pytest.raises(HanddataError, match="another handdata run .* is writing here"):
            audit(dataset, tmp_path / "report")
    assert computed == [] and not (tmp_path / "report").exists()
    audit(dataset, tmp_path / "report")
    assert computed == [8] and "audit" in handdata.open(dataset).manifest["layers"]
