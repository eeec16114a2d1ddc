"""`handdata eval --protocol hot3d` against the hand tracking toolkit's own metrics, and `handdata submit hot3d`.

The literals: facebookresearch/hand_tracking_toolkit@ffb20d0 hand_tracking_toolkit/metrics.py (compute_mpjpe,
compute_pck_auc, compute_fingertip_pck_auc: :162-218) and evaluation.py:101-113 (compute_aggregate_metrics), run
out of tree on this fixture: its GT from the toolkit's own UmeTrack FK of each tar (world frame), its entries as
scripts/write_annotations_files.py:78-138 makes them (every 10th frame, one per hand with a crop camera), the
predictions below moved to the world by each row's T_world_from_camera. Stood in for: the MANO forward kinematics of
a submitted pose (licensed MANO files): the predicted landmarks were given to the metric functions directly.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.evaluation import evaluate
from handdata.converters import convert
from handdata.samples.hot3d import write_hot3d_sample

OFFICIAL = {"clip-000001": {"entries": 6, "MPJPE": 17.498835731080383, "PCK_AUC": 65.03508771929825,
                            "FINGERTIP_PCK_AUC": 65.03333333333335},
            "clip-000002": {"entries": 6, "MPJPE": 18.73320831363708, "PCK_AUC": 62.57894736842105,
                            "FINGERTIP_PCK_AUC": 60.53333333333334},
            "aggregate": {"MPJPE": 18.11602202235873, "PCK_AUC": 63.80701754385965,
                          "FINGERTIP_PCK_AUC": 62.78333333333334}}


def _predictions(table: pa.Table, seed: int = 7, drop=lambda row, side: False) -> pa.Table:
    """GT + N(0, 12 mm) on every present hand (the out-of-tree run used the same draws)."""
    rng = np.random.default_rng(seed)
    rows = {"sample_id": [], "right_joints_3d": [], "left_joints_3d": []}
    for r in table.to_pylist():
        rows["sample_id"].append(r["sample_id"])
        for side in ("right", "left"):
            j = r[f"{side}_joints_3d"]
            if r[f"{side}_valid"] and j is not None:
                j = np.array(j, float)
                j[np.isnan(j)] = 0.0
                noisy = (j + rng.normal(0, 0.012, j.shape)).tolist()
                rows[f"{side}_joints_3d"].append(None if drop(r, side) else noisy)
            else:
                rows[f"{side}_joints_3d"].append(None)
    return pa.table(rows)


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hot3d_protocol")
    sample = write_hot3d_sample(tmp / "clips", frames=21)
    convert("hot3d", sample.root, tmp / "ds", workers=1)
    table = handdata.open(tmp / "ds").to_table()
    pq.write_table(_predictions(table), tmp / "pred.parquet")
    return tmp, table


def test_hot3d_equals_the_toolkits_metrics(fixture):
    tmp, _ = fixture
    result = evaluate(tmp / "ds", tmp / "pred.parquet", protocol="hot3d", by="sequence")
    for key, value in OFFICIAL["aggregate"].items():  # joints stored as float32: 1e-7 relative
        assert result["metrics"][key] == pytest.approx(value, rel=1e-7), key
    assert result["counts"] == {"entries": 12, "scored": 12, "hands_missing": 0, "sequences": 2}
    for clip in ("clip-000001", "clip-000002"):
        part = result["by"][clip]
        assert part["counts"]["scored"] == OFFICIAL[clip]["entries"]
        for key in ("MPJPE", "PCK_AUC", "FINGERTIP_PCK_AUC"):
            assert part["metrics"][key] == pytest.approx(OFFICIAL[clip][key], rel=1e-7), (clip, key)


def test_an_entry_without_a_prediction_is_counted_not_shifted(fixture, tmp_path):
    tmp, table = fixture
    # the RGB rows of Aria frame 10 lose the right hand: the entry is then scored on the next stream (1201-1)
    drop_rgb = _predictions(table, drop=lambda r, side: r["sample_id"] == "hot3d/clip-000001/214-1/10" and side == "right")
    pq.write_table(drop_rgb, tmp_path / "a.parquet")
    a = evaluate(tmp / "ds", tmp_path / "a.parquet", protocol="hot3d")
    assert a["counts"]["scored"] == 12 and a["metrics"]["MPJPE"] != pytest.approx(OFFICIAL["aggregate"]["MPJPE"], rel=1e-9)
    # every stream of that frame without it: one entry missing, counted
    drop_all = _predictions(table, drop=lambda r, side: r["sample_id"].startswith("hot3d/clip-000001/")
                            and r["sample_id"].endswith("/10") and side == "right")
    pq.write_table(drop_all, tmp_path / "b.parquet")
    b = evaluate(tmp / "ds", tmp_path / "b.parquet", protocol="hot3d")
    assert b["counts"] == {"entries": 12, "scored": 11, "hands_missing": 1, "sequences": 2}


def test_entries_are_the_hands_with_a_crop_camera(fixture):
    tmp, table = fixture
    entries = [(r["sequence"], r["frame"], tuple(json.loads(r["meta"]).get("hot3d_entry", ())))
               for r in table.to_pylist() if "hot3d_entry" in json.loads(r["meta"]) and r["frame"] % 10 == 0]
    assert sum(len(sides) for _, _, sides in entries) == 12  # 3 frames (0, 10, 20) x 2 hands x 2 clips


def _mano(table: pa.Table, skip=None) -> pa.Table:
    """A MANO prediction for each present hand on every row (theta from the row, wrist at the hand's world wrist)."""
    rows = {"sample_id": [], "right_mano_theta": [], "right_mano_wrist_xform": [], "left_mano_theta": [],
            "left_mano_wrist_xform": []}
    for r in table.to_pylist():
        rows["sample_id"].append(r["sample_id"])
        meta = json.loads(r["meta"])
        for side in ("right", "left"):
            given = r[f"{side}_valid"] and (skip is None or not skip(r, side))
            code = 0 if side == "left" else 1
            rows[f"{side}_mano_theta"].append([0.01 * r["frame"] + code] * 15 if given else None)
            rows[f"{side}_mano_wrist_xform"].append([0.1, 0.2, 0.3, *meta["T_world_from_camera"][0][3:4] * 3]
                                                    if given else None)
    return pa.table(rows)


def _expected_entries(root) -> list[tuple[str, int, int]]:
    """From the tars alone: every 10th frame, each hand with crop cameras, left (0) then right (1)."""
    import tarfile

    out = []
    for tar_path in sorted(root.glob("train_*/clip-*.tar")):
        with tarfile.open(tar_path) as tar:
            for member in sorted(m.name for m in tar.getmembers() if m.name.endswith(".hand_crops.json")):
                frame = int(member[:6])
                crops = json.loads(tar.extractfile(member).read())
                if frame % 10 == 0:
                    out += [(tar_path.stem, frame, code) for code, side in enumerate(("left", "right")) if crops.get(side)]
    return out


def test_submit_hot3d_writes_the_ground_truths_entries_in_order(fixture, tmp_path, cli):
    import tarfile

    from handdata.evaluation.submit import check, submit

    tmp, table = fixture
    pq.write_table(_mano(table), tmp_path / "mano.parquet")
    summary = submit("hot3d", tmp / "ds", tmp_path / "mano.parquet", tmp_path / "pose_submission.tar.gz")
    with tarfile.open(summary.out) as tar:
        assert tar.getnames() == ["result_pose_hot3d.json"]
        items = json.loads(tar.extractfile("result_pose_hot3d.json").read())
    assert [(i["sequence_name"], i["frame_id"], i["hand_side"]) for i in items] == _expected_entries(tmp / "clips")
    for item in items:  # the first stream's prediction: theta = 0.01 frame + side code
        assert item["mano_theta"] == pytest.approx([0.01 * item["frame_id"] + item["hand_side"]] * 15)
        assert set(item) == {"sequence_name", "frame_id", "mano_theta", "wrist_xform", "hand_side"}
    assert check(summary.out, "hot3d", tmp / "ds").ok
    result = cli("submit", "--check", summary.out, "hot3d", tmp / "ds")
    assert result.exit_code == 0 and "hot3d submission ok" in result.output


def test_submit_hot3d_refuses_a_missing_hand(fixture, tmp_path):
    from handdata.evaluation.submit import submit
    from handdata.io.errors import HanddataError

    tmp, table = fixture
    pq.write_table(_mano(table, skip=lambda r, side: r["sequence"] == "clip-000002" and r["frame"] == 10
                         and side == "left"), tmp_path / "mano.parquet")
    with pytest.raises(HanddataError) as caught:
        submit("hot3d", tmp / "ds", tmp_path / "mano.parquet", tmp_path / "x.json")
    assert "clip-000002 frame 10 left" in str(caught.value) and "by position" in str(caught.value)
    assert not (tmp_path / "x.json").exists()


def test_the_check_names_what_the_scorer_would_misread(fixture, tmp_path):
    from handdata.evaluation.submit import check, submit

    tmp, table = fixture
    pq.write_table(_mano(table), tmp_path / "mano.parquet")
    good = json.loads(submit("hot3d", tmp / "ds", tmp_path / "mano.parquet", tmp_path / "ok.json").out.read_text())
    swapped = list(good)
    swapped[0], swapped[1] = swapped[1], swapped[0]  # left and right of frame 0 in the other order
    (tmp_path / "swapped.json").write_text(json.dumps(swapped))
    problems = check(tmp_path / "swapped.json", "hot3d", tmp / "ds").problems
    assert any("would be compared with frame 0 left" in p for p in problems), problems
    readme_key = [{**{k: v for k, v in e.items() if k != "mano_theta"}, "pose": e["mano_theta"]} for e in good]
    (tmp_path / "pose.json").write_text(json.dumps(readme_key))
    assert any("'pose' is the README's example key" in p for p in check(tmp_path / "pose.json", "hot3d").problems)
    short = good[:-1]
    (tmp_path / "short.json").write_text(json.dumps(short))
    assert any("clip-000002: 5 entries for 6 ground-truth hands" in p for p in check(tmp_path / "short.json", "hot3d", tmp / "ds").problems)
    mm = [{**e, "wrist_xform": [*e["wrist_xform"][:3], 250.0, 80.0, 400.0]} for e in good]
    (tmp_path / "mm.json").write_text(json.dumps(mm))
    assert any("millimetres" in p for p in check(tmp_path / "mm.json", "hot3d").problems)


# An entry whose hand no stream sees (visibility 0 in every stream, its crop cameras kept): the toolkit's GT has it
# (write_annotations_files.py:90-138 writes one entry per hand with a crop camera, whatever its visibility).
# facebookresearch/hand_tracking_toolkit@ffb20d0 evaluation.py evaluate() run out of tree on `handdata submit hot3d`'s
# tar for this fixture, against the GT tar its scripts/write_annotations_files.py --every-n-frames 10 wrote from the
# clips; stood in for: MANO forward kinematics (licensed files): each submitted theta named the landmarks predicted
# for its row (the joints below, moved to the world by the row's T_world_from_camera).
OFFICIAL_BLIND = {"MPJPE": 18.62640380859375, "PCK_AUC": 62.76315498352051, "FINGERTIP_PCK_AUC": 63.0}  # 8 entries
BEFORE_BLIND_MPJPE = 17.67362540053109  # handdata eval before the fix: 6 of the 8 entries, "2 GT hands have no prediction"


def _blind(tar, frame: int, side: str) -> None:
    """Visibility 0 in every stream for `side` in `frame`, its crop cameras kept."""
    def change(name, data):
        if name != f"{frame:06d}.hands.json":
            return data
        hands = json.loads(data)
        hands[side]["visibilities_modeled"] = {s: 0.0 for s in hands[side]["visibilities_modeled"]}
        return json.dumps(hands).encode()
    _rewrite_members(tar, change)


def _rewrite_members(tar, change) -> None:
    import io
    import tarfile

    with tarfile.open(tar) as t:
        members = [(m.name, change(m.name, t.extractfile(m).read())) for m in t.getmembers()]
    with tarfile.open(tar, "w", format=tarfile.USTAR_FORMAT) as t:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(data), 1_700_000_000, 0o644
            t.addfile(info, io.BytesIO(data))


def test_an_entry_no_stream_sees_is_scored_as_the_toolkit_scores_it(tmp_path, cli):
    from handdata.core.joints import MANO21_NAMES

    sample = write_hot3d_sample(tmp_path / "clips", frames=11, clips=(("train", "aria", 1), ("train", "quest3", 4)))
    _blind(sample.root / "train_aria/clip-000001.tar", 10, "left")
    _blind(sample.root / "train_quest3/clip-000004.tar", 10, "right")
    convert("hot3d", sample.root, tmp_path / "ds", workers=1)
    table = handdata.open(tmp_path / "ds").to_table()
    blind = [r for r in table.to_pylist() if r["frame"] == 10 and r["sequence"] == "clip-000001"]
    assert not any(r["left_valid"] for r in blind) and all(np.isfinite(np.array(r["left_joints_3d"], float)).any() for r in blind)
    rng = np.random.default_rng(7)  # the out-of-tree run's draws: GT + N(0, 12 mm) on every row's joints
    thumb1 = MANO21_NAMES.index("thumb1")  # HOT3D has no landmark there: NaN in every row
    joints = {"sample_id": [], "right_joints_3d": [], "left_joints_3d": []}
    mano = {"sample_id": [], **{f"{s}_mano_{c}": [] for s in ("right", "left") for c in ("theta", "wrist_xform")}}
    for r in table.to_pylist():
        joints["sample_id"].append(r["sample_id"])
        mano["sample_id"].append(r["sample_id"])
        for side in ("right", "left"):
            j = None if r[f"{side}_joints_3d"] is None else np.array(r[f"{side}_joints_3d"], float)
            given = j is not None and np.isfinite(np.delete(j, thumb1, 0)).all()
            if given:
                j[np.isnan(j)] = 0.0
                j = j + rng.normal(0, 0.012, j.shape)
            joints[f"{side}_joints_3d"].append(j.tolist() if given else None)
            mano[f"{side}_mano_theta"].append([0.5] * 15 if given else None)
            mano[f"{side}_mano_wrist_xform"].append([0.1, 0.2, 0.3, 0.0, 0.0, 0.0] if given else None)
    pq.write_table(pa.table(joints), tmp_path / "joints.parquet")
    pq.write_table(pa.table(mano), tmp_path / "mano.parquet")
    result = evaluate(tmp_path / "ds", tmp_path / "joints.parquet", protocol="hot3d")
    assert result["counts"] == {"entries": 8, "scored": 8, "hands_missing": 0, "sequences": 2}
    for key, value in OFFICIAL_BLIND.items():  # the official numbers are float32
        assert result["metrics"][key] == pytest.approx(value, rel=1e-6), key
    assert result["metrics"]["MPJPE"] != pytest.approx(BEFORE_BLIND_MPJPE, rel=1e-3)
    printed = cli("submit", "hot3d", tmp_path / "ds", tmp_path / "mano.parquet", "--out", tmp_path / "s.tar.gz")
    assert printed.exit_code == 0 and "8 hands in 4 frames" in printed.output and "of 2 clips" in printed.output
