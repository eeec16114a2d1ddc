"""`handdata submit --check` on hostile files, and `submit` refusing what its check flags (issue 30, items 13-16).

Each file below is a good submission of the demo's datasets with one thing changed. What the scorers read, from
their code: Ego-Exo4D's evaluate.py reads each GT hand's prediction as a (21, 3) array (EGO4D/ego-exo4d-egopose
@2494c0d1 handpose/evaluation/evaluate.py:103-108); ARCTIC's leaderboard torch.loads each `pred.*` tensor, trims it
to its own GT frame count and takes `meta_info.*` from its GT folder (zc-alexfan/arctic@49f3eb4b7f
src/extraction/interface.py:24-48, 153-166); the hand tracking toolkit extracts the whole tar and reads the root
`result_pose_hot3d.json` (facebookresearch/hand_tracking_toolkit@ffb20d0 evaluation.py:37-43, 84-89), tests
`hand_side == 1` on a float tensor (mano_hand_model.py:238).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.evaluation.submit import check, submit
from handdata.io.errors import HanddataError
from submissions import arctic_predictions
from zips import mark_encrypted

SIDES = ("right", "left")
MEMBER = "result_pose_hot3d.json"


def _hot3d_mano(dataset: Path, path: Path) -> None:
    rows = {"sample_id": [], **{f"{s}_mano_{c}": [] for s in SIDES for c in ("theta", "wrist_xform")}}
    for r in handdata.open(dataset).to_table(columns=["sample_id", "frame", "right_valid", "left_valid"]).to_pylist():
        rows["sample_id"].append(r["sample_id"])
        for code, side in enumerate(("left", "right")):
            given = r[f"{side}_valid"]
            rows[f"{side}_mano_theta"].append([0.01 * r["frame"] + code] * 15 if given else None)
            rows[f"{side}_mano_wrist_xform"].append([0.1, 0.2, 0.3, 0.0, 0.1, 0.2] if given else None)
    pq.write_table(pa.table(rows), path)


@pytest.fixture(scope="module")
def good(demo_dir, tmp_path_factory) -> dict[str, Path]:
    """The demo's datasets and a good submission of each benchmark."""
    pytest.importorskip("torch")
    tmp = tmp_path_factory.mktemp("good_submissions")
    arctic_predictions(demo_dir / "arctic_p2", tmp / "arctic.parquet")
    _hot3d_mano(demo_dir / "hot3d", tmp / "hot3d.parquet")
    out = {"dir": tmp, "demo": demo_dir}
    for benchmark, dataset, pred, name in (
            ("egoexo4d", "egoexo4d", demo_dir / "eval/egoexo4d_mean_hand.parquet", "ego.json"),
            ("assemblyhands", "assemblyhands_val", demo_dir / "eval/assemblyhands_val_mean_hand.parquet", "ah.json"),
            ("arctic", "arctic_p2", tmp / "arctic.parquet", "arctic.zip"),
            ("hot3d", "hot3d", tmp / "hot3d.parquet", "pose_submission.tar.gz")):
        out[benchmark] = submit(benchmark, demo_dir / dataset, pred, tmp / name).out
    return out


def _exit(cli, *args) -> tuple[int, str]:
    result = cli(*args)
    assert result.exit_code in (0, 1, 2), result.output
    return result.exit_code, result.stderr


def _egoexo_with(good, tmp: Path, hand) -> Path:
    value = json.loads(good["egoexo4d"].read_text())
    take = next(iter(value))
    frame = next(iter(value[take]))
    value[take][frame]["right_hand_3d"] = hand
    (tmp / "x.json").write_text(json.dumps(value))
    return tmp / "x.json"


@pytest.mark.parametrize("hand", [[["a", "b", "c"]] * 21, [[0.1, 0.2, 0.3]] * 20 + [[0.1]], [{"x": 1}] * 21,
                                  [[10 ** 400, 0.0, 0.0]] + [[0.1, 0.2, 0.3]] * 20],
                         ids=["strings", "ragged", "dicts", "400-digit"])
def test_an_egoexo4d_hand_the_scorer_cannot_read_is_a_problem(good, tmp_path, cli, hand):
    file = _egoexo_with(good, tmp_path, hand)
    code, err = _exit(cli, "submit", "--check", file, "egoexo4d")
    assert code == 1 and "frame 0 right_hand_3d: expected" in err and "21 x 3" in err


def test_an_assemblyhands_sequence_that_is_a_list_is_a_problem(tmp_path, cli):
    (tmp_path / "x.json").write_text(json.dumps({"annotations": {"seq": [1, 2]}}))
    code, err = _exit(cli, "submit", "--check", tmp_path / "x.json", "assemblyhands")
    assert code == 1 and "problem: seq: expected {frame:" in err


def _arctic_with(good, tmp: Path, change) -> Path:
    """The good zip with member `name`'s bytes replaced by change(name, data) (None: left out)."""
    with zipfile.ZipFile(good["arctic"]) as src, zipfile.ZipFile(tmp / "x.zip", "w") as out:
        for name in src.namelist():
            data = change(name, src.read(name))
            if data is not None:
                out.writestr(name, data)
    return tmp / "x.zip"


def _saved(value) -> bytes:
    import torch

    buffer = io.BytesIO()
    torch.save(value, buffer)
    return buffer.getvalue()


class _Shell:
    def __reduce__(self):
        return (os.system, ("touch hacked",))


POSE = "pose_p2_train/eval/s01_box_grab_01_0/preds/pred.mano.pose.r.pt"
NAMES = "pose_p2_train/eval/s01_box_grab_01_0/meta_info/meta_info.imgname.pt"


@pytest.mark.parametrize("member,data,expected", [
    (POSE, b"hello", "not a file torch.load reads as tensors"),
    (POSE, b"", "not a file torch.load reads as tensors"),
    (POSE, "dict", "expected a tensor, got dict"),
    (NAMES, "int", "expected a list of image names, got int"),
    (NAMES, "none", "expected a list of image names, got NoneType"),
    (POSE, "pickle", "not a file torch.load reads as tensors (UnpicklingError"),
], ids=["not-torch", "empty", "dict", "imgname-int", "imgname-none", "os.system"])
def test_an_arctic_member_the_leaderboard_cannot_load_is_a_problem(good, tmp_path, cli, monkeypatch, member, data,
                                                                   expected):
    value = {"dict": lambda: _saved({"a": 1}), "int": lambda: _saved(5), "none": lambda: _saved(None),
             "pickle": lambda: pickle.dumps(_Shell())}.get(data, lambda: data)()
    file = _arctic_with(good, tmp_path, lambda name, old: value if name == member else old)
    monkeypatch.chdir(tmp_path)
    code, err = _exit(cli, "submit", "--check", file, "arctic")
    assert code == 1 and f"problem: {member}: {expected}" in err
    assert not (tmp_path / "hacked").exists()  # weights only: no code ran
    assert len([line for line in err.splitlines() if not line.startswith("problem: ")]) == 0  # one line each


def test_unreadable_arctic_members_are_problems(good, tmp_path, cli):
    data = bytearray(good["arctic"].read_bytes())
    with zipfile.ZipFile(good["arctic"]) as archive:
        first = archive.infolist()[0]
        start = first.header_offset + 30 + len(first.filename.encode())
    crc = bytearray(data)
    crc[start + 20] ^= 0xFF  # a byte of the first member's data: its CRC no longer holds
    (tmp_path / "crc.zip").write_bytes(bytes(crc))
    (tmp_path / "enc.zip").write_bytes(bytes(data))
    mark_encrypted(tmp_path / "enc.zip", first.filename)
    for name, expected in (("crc.zip", "Bad CRC-32"), ("enc.zip", "encrypted")):
        code, err = _exit(cli, "submit", "--check", tmp_path / name, "arctic")
        assert code == 1 and f"{first.filename}: unreadable (" in err and expected in err, err


def test_an_arctic_member_larger_than_any_tensor_is_not_read(good, tmp_path, cli, monkeypatch):
    import handdata.evaluation.submit_arctic as submit_arctic

    monkeypatch.setattr(submit_arctic, "MAX_MEMBER_BYTES", 1000)  # a 1 GB member, at the scale of the sample
    code, err = _exit(cli, "submit", "--check", good["arctic"], "arctic")
    assert code == 1 and "bytes, more than 0 MB: not a sequence's tensor" in err


def test_the_arctic_check_reads_the_dataset_it_is_given(good, tmp_path, cli):
    demo = good["demo"]
    code, err = _exit(cli, "submit", "--check", good["arctic"], "arctic", demo / "h2o")
    assert code == 2 and "a h2o dataset: arctic submissions are made and checked against a converted arctic" in err
    assert _exit(cli, "submit", "--check", good["arctic"], "arctic", demo / "arctic_p2")[0] == 0

    def first_three(name, data):  # every tensor and the image names of the first sequence-view cut to 3 frames
        import torch

        if "s01_box_grab_01_0/" not in name:
            return data
        return _saved(torch.load(io.BytesIO(data), weights_only=True)[:3])
    short = _arctic_with(good, tmp_path, first_three)
    assert check(short, "arctic").ok  # alone it is a well-formed zip
    code, err = _exit(cli, "submit", "--check", short, "arctic", demo / "arctic_p2")
    assert code == 1 and "s01_box_grab_01_0: 3 frames, not the dataset's 10 in image-name order" in err
    dropped = _arctic_with(good, tmp_path, lambda name, data: None if "s01_box_grab_01_0/" in name else data)
    code, err = _exit(cli, "submit", "--check", dropped, "arctic", demo / "arctic_p2")
    assert code == 1 and "s01_box_grab_01_0: missing (the dataset has 10 frames there)" in err


def test_submit_arctic_refuses_what_the_leaderboard_would_misread(good, tmp_path, cli):
    dataset = good["demo"] / "arctic_p2"
    ids = handdata.open(dataset).to_table(columns=["sample_id"]).column("sample_id").to_pylist()
    cases = {"3 of 20": (ids[:3], None, "no prediction: the predictions give 3 of the dataset's 20 frames"),
             "repeated": (ids + ids[:1], None, f"sample_id {ids[0]}: predicted more than once"),
             "1e300 pose": (ids, ("right_mano_pose", 1e300), "right_mano_pose: not a rotation"),
             "cam_t 1e6": (ids, ("left_cam_t", 1e6), "left_cam_t: not finite or beyond 65504, the largest float16")}
    for name, (given, change, expected) in cases.items():
        columns = arctic_predictions(dataset, tmp_path / "p.parquet", given)
        if change is not None:
            column, value = change
            columns[column][4] = [value] * len(columns[column][4])
            pq.write_table(pa.table(columns), tmp_path / "p.parquet")
        code, err = _exit(cli, "submit", "arctic", dataset, tmp_path / "p.parquet", "--out", tmp_path / "a.zip")
        assert code == 2 and expected in err and len(err.strip().splitlines()) == 1, (name, err)
        assert not (tmp_path / "a.zip").exists(), name


def test_submit_writes_nothing_its_check_would_flag(good, tmp_path, monkeypatch):
    """The writer's file is checked before it replaces OUT: a problem leaves OUT as it was."""
    import handdata.evaluation.submit_egoexo4d as module

    demo = good["demo"]
    (tmp_path / "s.json").write_text("the user's file")
    monkeypatch.setattr(module, "check", lambda file, dataset, offset=None: (["take t frame 0: a problem"], []))
    with pytest.raises(HanddataError, match="not written: its check finds 1 problem.*take t frame 0: a problem"):
        submit("egoexo4d", demo / "egoexo4d", demo / "eval/egoexo4d_mean_hand.parquet", tmp_path / "s.json")
    assert (tmp_path / "s.json").read_text() == "the user's file"
    assert [p.name for p in tmp_path.iterdir()] == ["s.json"]  # no temporary file left


def test_submit_egoexo4d_refuses_millimetres_as_eval_does(good, tmp_path, cli):
    demo = good["demo"]
    table = pq.read_table(demo / "eval/egoexo4d_mean_hand.parquet").to_pydict()
    for side in SIDES:
        table[f"{side}_joints_3d"] = [None if v is None else (np.array(v) * 1000).tolist()
                                      for v in table[f"{side}_joints_3d"]]
    pq.write_table(pa.table(table), tmp_path / "mm.parquet")
    for args in (("submit", "egoexo4d", demo / "egoexo4d", tmp_path / "mm.parquet", "--out", tmp_path / "s.json"),
                 ("eval", demo / "egoexo4d", tmp_path / "mm.parquet", "--protocol", "egoexo4d")):
        code, err = _exit(cli, *args)
        assert code == 2 and "the size of the ground truth's: a units error?" in err
    assert not (tmp_path / "s.json").exists()


def _tar(path: Path, members: list[tuple[str, bytes]]) -> Path:
    with tarfile.open(path, "w:gz") as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def test_a_hot3d_tar_is_checked_as_the_scorer_extracts_it(good, tmp_path, cli):
    with tarfile.open(good["hot3d"]) as tar:
        text = tar.extractfile("result_pose_hot3d.json").read()
    bad = json.dumps([{**e, "mano_theta": ["x"] * 15} for e in json.loads(text)]).encode()
    dataset = good["demo"] / "hot3d"
    for members, expected in (
            ([("sub/result_pose_hot3d.json", text)], "'sub/result_pose_hot3d.json': the scorer reads only"),
            ([("../result_pose_hot3d.json", text)], "'../result_pose_hot3d.json': the scorer reads only"),
            ([("/result_pose_hot3d.json", text)], "'/result_pose_hot3d.json': the scorer reads only"),
            ([("result_pose_hot3d.json", text), ("result_pose_hot3d.json", bad)], "mano_theta: expected an array")):
        code, err = _exit(cli, "submit", "--check", _tar(tmp_path / "s.tar.gz", members), "hot3d", dataset)
        assert code == 1 and expected in err, err
    # duplicates: the last one extracted is the one scored
    code, _ = _exit(cli, "submit", "--check", _tar(tmp_path / "s.tar.gz", [("result_pose_hot3d.json", bad),
                                                                         ("./result_pose_hot3d.json", text)]), "hot3d")
    assert code == 0
    code, err = _exit(cli, "submit", "--check", _tar(tmp_path / "s.tar.gz", [("result_pose_hot3d.json", b"[" * 100000)]),
                      "hot3d")
    assert code == 2 and "s.tar.gz: result_pose_hot3d.json: " in err and "nested" in err


def test_a_hot3d_hand_side_is_what_the_scorers_test_reads(good, tmp_path):
    with tarfile.open(good["hot3d"]) as tar:
        entries = json.loads(tar.extractfile("result_pose_hot3d.json").read())
    for value, ok in ((1.0, True), (0.5, False), ("1", False)):
        changed = [{**e, "hand_side": value if e["hand_side"] == 1 else e["hand_side"]} for e in entries]
        (tmp_path / "s.json").write_text(json.dumps(changed))
        report = check(tmp_path / "s.json", "hot3d", good["demo"] / "hot3d")
        assert report.ok == ok, (value, report.problems)


def test_one_wild_joint_is_not_a_unit_error(good, tmp_path):
    """Metre predictions with one joint 0.5 m off in every hand: evaluate.py scores them; the check says ok."""
    value = json.loads(good["egoexo4d"].read_text())
    for frames in value.values():
        for entry in frames.values():
            for hand in entry.values():
                hand[8][0] += 0.5
    (tmp_path / "wild.json").write_text(json.dumps(value))
    assert check(tmp_path / "wild.json", "egoexo4d", good["demo"] / "egoexo4d").ok
    annotations = json.loads(good["assemblyhands"].read_text())
    for frames in annotations["annotations"].values():
        for entry in frames.values():
            if any(entry["world_coord"][0]):
                entry["world_coord"][5][1] += 600.0  # mm
    (tmp_path / "wild_ah.json").write_text(json.dumps(annotations))
    assert check(tmp_path / "wild_ah.json", "assemblyhands").ok
    in_cm = {t: {f: {k: (np.array(v) * 100).tolist() for k, v in e.items()} for f, e in fr.items()}
             for t, fr in json.loads(good["egoexo4d"].read_text()).items()}
    (tmp_path / "cm.json").write_text(json.dumps(in_cm))
    problems = check(tmp_path / "cm.json", "egoexo4d").problems
    assert len(problems) == 1 and "the hands' median size is 5" in problems[0] and "another unit" in problems[0]


def _has_3d(joints) -> bool:
    """A row's joints_3d holds a hand: not null (another writer's "none") nor NaN throughout (handdata's, schema v4)."""
    return joints is not None and bool(np.isfinite(np.array(joints, float)).any())


def _unbox(dataset: Path, side: str, frames: dict) -> None:
    """Set `{side}_valid` false (no box) on the rows of each (sequence, frame) in `frames`, in cameras[:k] of it."""
    for shard in sorted((dataset / "shards").glob("*.parquet")):
        table = pq.read_table(shard)
        rows = zip(table.column("sequence").to_pylist(), table.column("frame").to_pylist(),
                   table.column("camera").to_pylist(), table.column(f"{side}_valid").to_pylist())
        values = [False if (s, f) in frames and c in frames[(s, f)] else v for s, f, c, v in rows]
        k = table.column_names.index(f"{side}_valid")
        pq.write_table(table.set_column(k, table.schema.field(k), pa.array(values, pa.bool_())), shard)


def test_assemblyhands_hands_without_a_box_are_zeros(good, tmp_path):
    """README.md:27 (fill in 0s where the data file gives no box): a prediction for a hand no camera has a box for
    is not written, and one made in a camera without its box is not averaged in; the check, given the dataset,
    flags a file that is not zeros there."""
    import shutil

    demo = good["demo"]
    dataset = tmp_path / "ah"
    shutil.copytree(demo / "assemblyhands_val", dataset)
    table = handdata.open(dataset).to_table(columns=["sequence", "frame", "camera", "left_valid", "left_joints_3d"])
    cameras: dict = {}
    for r in table.to_pylist():
        if r["left_valid"] and _has_3d(r["left_joints_3d"]):
            cameras.setdefault((r["sequence"], r["frame"]), []).append(r["camera"])
    (none, all_cameras), (some, several) = [(k, v) for k, v in sorted(cameras.items()) if len(v) > 1][:2]
    _unbox(dataset, "left", {none: all_cameras, some: several[:1]})
    rows = handdata.open(dataset).to_table(columns=["sample_id", "sequence", "frame", "camera", "left_joints_3d"])
    predictions = {"sample_id": rows.column("sample_id").to_pylist(), "right_joints_3d": [], "left_joints_3d": []}
    for r in rows.to_pylist():
        joints = np.array(r["left_joints_3d"], float) if _has_3d(r["left_joints_3d"]) else np.full((21, 3), 0.1)
        joints = np.where(np.isfinite(joints), joints, joints[:1])
        unboxed = {none: all_cameras, some: several[:1]}.get((r["sequence"], r["frame"]), [])
        if r["camera"] in unboxed:
            joints = joints + 1.0  # a wrong prediction in a camera without the box: never used
        predictions["left_joints_3d"].append(joints.tolist())
        predictions["right_joints_3d"].append(None)
    pq.write_table(pa.table(predictions), tmp_path / "p.parquet")
    written = json.loads(submit("assemblyhands", dataset, tmp_path / "p.parquet", tmp_path / "s.json").out.read_text())
    left = slice(21, 42)
    assert not np.any(written["annotations"][none[0]][f"{none[1]:06d}"]["world_coord"][left])
    truth = json.loads(next((demo / "raw/assemblyhands/annotations/val").glob("*joint_3d*.json")).read_text())
    entry = truth["annotations"][some[0]][f"{some[1]:06d}"]
    valid = np.array(entry["joint_valid"], float).reshape(-1)[left] > 0
    got = np.array(written["annotations"][some[0]][f"{some[1]:06d}"]["world_coord"])[left]
    np.testing.assert_allclose(got[valid], np.array(entry["world_coord"])[left][valid], atol=0.05)  # mm, the GT's own
    written["annotations"][none[0]][f"{none[1]:06d}"]["world_coord"][30] = [1.0, 2.0, 3.0]
    (tmp_path / "x.json").write_text(json.dumps(written))
    problems = check(tmp_path / "x.json", "assemblyhands", dataset).problems
    assert problems == [f"{none[0]} frame {none[1]:06d} left: not zeros, but no camera has its box (README.md:27: "
                        "fill in 0s); 1 hand(s) like it"]


def test_a_hot3d_hand_of_nan_is_no_prediction(good, tmp_path):
    """Schema v4's "no value" (NaN throughout, as handdata writes an absent hand) is read as the null it replaces:
    the same submission, not a problem naming a NaN theta."""
    table = pq.read_table(good["dir"] / "hot3d.parquet")
    columns = {"sample_id": table.column("sample_id")}
    for name in table.column_names[1:]:
        width = len(next(v for v in table.column(name).to_pylist() if v is not None))
        columns[name] = [[float("nan")] * width if v is None else v for v in table.column(name).to_pylist()]
    assert any(v[0] != v[0] for v in columns["left_mano_theta"])  # the file has absent hands, now as NaN
    pq.write_table(pa.table(columns), tmp_path / "nan.parquet")
    out = submit("hot3d", good["demo"] / "hot3d", tmp_path / "nan.parquet", tmp_path / "s.tar.gz").out
    with tarfile.open(out) as a, tarfile.open(good["hot3d"]) as b:
        assert a.extractfile(MEMBER).read() == b.extractfile(MEMBER).read()
