"""A newcomer's first hour (issue 25): nothing empty passes, errors say where and what to do, one predictions
writer, reference datasets whose ROOT moved, and the small things (--version, no stray files, no stale lock)."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.io.errors import HanddataError


@pytest.fixture
def demo(demo_dir, tmp_path):
    copy = tmp_path / "demo"
    shutil.copytree(demo_dir, copy, symlinks=True)
    return copy


def _exit_2(result, *needles):
    assert result.exit_code == 2, result.output
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    for needle in needles:
        assert needle in result.stderr, (needle, result.stderr)


def test_a_split_without_frames_says_which_splits_have_them(demo, tmp_path, cli):
    root = tmp_path / "h2o"
    shutil.copytree(demo / "raw" / "h2o", root)
    (root / "label_split" / "pose_val.txt").write_text("")  # only train (and test) have frames
    _exit_2(cli("convert", "h2o", root, tmp_path / "out"), "nothing to convert", "the splits with frames here: ",
            "train", "--split")
    assert not (tmp_path / "out").exists()  # nothing written: the fix needs no --overwrite


def test_a_scenario_in_the_wrong_case_suggests_the_right_one(demo, tmp_path, cli):
    _exit_2(cli("convert", "ego4d", demo / "raw" / "ego4d", tmp_path / "out", "--scenarios", "cooking"),
            "did you mean 'Cooking'?")
    assert not (tmp_path / "out").exists()


def test_another_datasets_detections_are_refused_not_an_empty_layer(demo, cli):
    _exit_2(cli("label", "hands23", demo / "h2o", "--detections", demo / "raw/hands23/ego4d/result.json"),
            "no image names a row", "another dataset")
    assert not handdata.open(demo / "h2o").manifest.get("layers")


def test_predictions_in_millimetres_or_with_a_typo_are_refused_by_name(demo, tmp_path, cli):
    table = pq.read_table(demo / "eval" / "h2o_mean_hand.parquet")
    mm = table.set_column(table.column_names.index("right_joints_3d"), "right_joints_3d",
                          [[[[c * 1000 for c in j] for j in hand] if hand else None
                            for hand in table.column("right_joints_3d").to_pylist()]])
    pq.write_table(mm, tmp_path / "mm.parquet")
    _exit_2(cli("eval", demo / "h2o", tmp_path / "mm.parquet"), "right_joints_3d", "994x the size", "units error")
    typo = table.rename_columns([c.replace("right_joints_3d", "right_joint_3d") for c in table.column_names])
    pq.write_table(typo, tmp_path / "typo.parquet")
    _exit_2(cli("eval", demo / "h2o", tmp_path / "typo.parquet"), "right_joint_3d (did you mean right_joints_3d?)")


def test_write_predictions_takes_arrays_and_nan_for_no_prediction(demo, tmp_path):
    from handdata.evaluation import evaluate, write_predictions

    data = handdata.open(demo / "h2o")
    table = data.to_table(columns=["sample_id", "right_joints_3d", "right_valid"])
    ids = table.column("sample_id").to_pylist()
    joints = np.array([v if v is not None else np.full((21, 3), np.nan) for v in
                       table.column("right_joints_3d").to_pylist()], np.float64)
    joints[0] = np.nan  # no prediction for the first hand
    path = write_predictions(tmp_path / "p.parquet", ids, right_joints_3d=joints)
    report = evaluate(demo / "h2o", path)
    assert report["counts"]["hands_missing"] >= 1 and report["metrics"]["mpjpe_mm"]["right"] == pytest.approx(0, abs=1e-3)
    with pytest.raises(HanddataError, match="right_joints_3d: infinite values"):  # the reader's rule
        bad = joints.copy()
        bad[1, 3, 0] = np.inf
        write_predictions(tmp_path / "q.parquet", ids, right_joints_3d=bad)


def test_a_layer_name_typo_in_the_loaders_is_refused(demo):
    from handdata.loaders.crops import HandCrops

    with pytest.raises(HanddataError, match="no dataset of these has a label layer 'hand23'.*layers: hands23"):
        HandCrops([demo / "visor"], layers=["hand23"])


def test_a_root_one_level_off_is_located(demo, tmp_path, cli):
    _exit_2(cli("convert", "arctic", demo / "raw" / "arctic", tmp_path / "a"),
            f"{demo / 'raw' / 'arctic' / 'arctic_data' / 'data'} holds it: give that as ROOT")
    _exit_2(cli("convert", "assemblyhands", demo / "raw" / "assemblyhands" / "annotations", tmp_path / "b"),
            f"{demo / 'raw' / 'assemblyhands'} holds it")


def test_a_reference_dataset_whose_root_moved(demo, tmp_path, cli):
    root = tmp_path / "visor_root"
    shutil.copytree(demo / "raw" / "visor", root)
    out = tmp_path / "ref"
    assert cli("convert", "visor", root, out, "--images", "reference").exit_code == 0
    moved = tmp_path / "visor_moved"
    root.rename(moved)
    with pytest.raises(HanddataError, match=r"moved\? handdata.open\(path, root=NEW_ROOT\)"):
        handdata.open(out)[0]
    assert handdata.open(out, root=moved)[0]["image"].ndim == 3
    result = cli("validate", out)
    assert result.exit_code == 1 and "validate --root NEW_ROOT" in result.stderr
    assert len([line for line in result.stderr.splitlines() if "not there" in line]) <= len(handdata.open(out).shards)
    assert cli("validate", out, "--root", moved).exit_code == 0


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_the_small_things(demo, tmp_path, cli, monkeypatch):
    result = cli("--version")
    assert result.exit_code == 0 and result.output.strip() == f"handdata {handdata.__version__}"
    monkeypatch.chdir(tmp_path)
    result = cli("overlap", demo / "h2o", "--against", demo / "assemblyhands_val")
    assert result.exit_code in (0, 1) and not (tmp_path / "overlap.parquet").exists()  # no file unasked
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "mine.txt").write_text("x")
    _exit_2(cli("export-images", demo / "h2o", tmp_path / "busy"), "not empty", "mine.txt")
    assert cli("export-images", demo / "h2o", tmp_path / "images").exit_code == 0
    assert cli("export-images", demo / "h2o", tmp_path / "images").exit_code == 0  # an earlier export: replaced
    assert cli("label", "hands23", demo / "visor", "--detections", demo / "raw/hands23/visor/result.json").exit_code == 0
    assert not (demo / "visor" / "_work").exists()  # no lock left behind
    help_text = " ".join(cli("convert", "arctic", "--help").output.replace("│", " ").split())
    assert "a unit: the source's piece of work" in help_text


def test_an_audit_of_a_dataset_without_keypoints_says_so(demo, tmp_path, cli):
    _exit_2(cli("epichands", "audit", demo / "visor", "--report", tmp_path / "r"), "has no 2D keypoints to audit")
    from handdata.converters.epichands import MIN_VISIBLE

    help_text = " ".join(cli("epichands", "audit", "--help").output.replace("│", " ").split())
    assert MIN_VISIBLE == 4 and "default 4" in help_text  # the build's and the audit's minimum: WildHands' > 3


def test_no_hand_is_arrays_and_switches_in_the_numpy_and_torch_forms(demo):
    """Every source's absent hand: `{side}_valid` false, no joint valid; the numpy form has arrays, never None."""
    for name in ("arctic_p2", "assemblyhands", "h2o", "egoexo4d", "visor", "epichands"):
        data = handdata.open(demo / name, decode=False).with_format("numpy")
        for i in range(min(len(data), 12)):
            row = data[i]
            for side in ("right", "left"):
                assert isinstance(row[f"{side}_joints_3d"], np.ndarray) and row[f"{side}_joints_3d"].shape == (21, 3)
                assert isinstance(row[f"{side}_joints_2d"], np.ndarray)
                if not row[f"{side}_valid"] and name != "epichands":  # (README: EpicHands' filtered hands)
                    assert not row[f"{side}_joints_valid"].any(), (name, i, side)
