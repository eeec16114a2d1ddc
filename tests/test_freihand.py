"""FreiHAND: the converter's rows against the official loader functions' reading of the same files, the version
offsets, bad input; the freihand protocol on the converter's rows against FreiHAND's own eval.py.

tests/data/freihand_official.json was recorded by running lmb-freiburg/freihand@5ea4ab9 utils/fh_utils.py
(load_db_annotation, read_img, projectPoints, db_size, sample_version) out of tree on the sample tree this module
writes (its "how" says how). The protocol's numbers below came from the same repository's eval.py main() run out of
tree on that tree's evaluation set and predictions made as `_predictions` makes them (float32, remapped to
FreiHAND's order), with two stand-ins: db_size (3960 hard-coded, eval.py:208-214) returning the sample's 4, and an
open3d module (its pre-0.8 API, brute-force distances; only the F-scores use it); main()'s EvalUtil objects read at
its return (createHTML then fails on Python 3, eval.py:125, after scores.txt is written). Its scores.txt:
"xyz_mean3d: 2.708729, xyz_auc3d: 0.458033, xyz_al_mean3d: 1.235103, xyz_al_auc3d: 0.752525".
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import handdata
from handdata.converters import freihand as converter
from handdata.core.schema import fixed_list_to_numpy, given
from handdata.dataset.manifest import read_manifest
from handdata.evaluation import evaluate, write_predictions
from handdata.converters import convert
from handdata.io.errors import HanddataError
from handdata.samples.freihand import FreiHANDSample

OFFICIAL = json.loads((Path(__file__).parent / "data" / "freihand_official.json").read_text())
# formats/joints.md: the OpenPose order -> mano21, canonical[i] = source[MAP[i]]
OPENPOSE_MAP = [0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20]
EVAL_PY = {"xyz_mean3d_cm": 2.7087292520652757, "xyz_median3d_cm": 2.7787531574759945,
           "xyz_auc3d": 0.4580327080327081, "xyz_al_mean3d_cm": 1.2351027324192507,
           "xyz_al_median3d_cm": 1.2016421828104837, "xyz_al_auc3d": 0.7525252525252526}


@pytest.fixture(scope="module")
def sample(case_output):
    """The tree of tests/cases.py's freihand case (its training set converted once per session)."""
    out, root = case_output("freihand")
    return FreiHANDSample(root, training=5, evaluation=4), out


@pytest.fixture(scope="module")
def outs(sample, tmp_path_factory):
    evaluation = tmp_path_factory.mktemp("freihand_out") / "evaluation"
    convert("freihand", sample[0].root, evaluation, converter.Options(split="evaluation"), workers=1)
    return {"training": sample[1], "evaluation": evaluation}


def test_rows_are_the_official_loaders_reading(sample, outs):
    sample = sample[0]
    assert OFFICIAL["db_size"]["training"] == converter.TRAINING_SIZE == 32560
    assert OFFICIAL["versions"] == list(converter.VERSIONS)
    for split in ("training", "evaluation"):
        official = OFFICIAL[split]
        rows = {r["image"]["path"]: r for r in handdata.open(outs[split]).to_table().to_pylist()}
        assert len(rows) == len(official["images"]) == {"training": 20, "evaluation": 4}[split]
        for image in official["images"]:
            row = rows[image["path"]]  # the file read_img opened for (idx, version)
            anno = official["samples"][image["idx"]]
            assert row["image"]["bytes"] == (sample.root / image["path"]).read_bytes()
            assert (row["image_height"], row["image_width"], 3) == tuple(image["shape"])
            assert (row["split"], row["sequence"], row["camera"]) == (split, f"{split}/{image['version']}", "rgb")
            assert row["frame"] == int(Path(image["path"]).stem)
            meta = json.loads(row["meta"])
            assert (meta["sample"], meta["version"]) == (image["idx"], image["version"])
            K = np.array(anno["K"])
            np.testing.assert_allclose(row["intrinsics"], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-7)
            xyz = np.array(anno["xyz"])[OPENPOSE_MAP]
            np.testing.assert_allclose(np.array(row["right_joints_3d"]), xyz, atol=1e-6, rtol=0)  # metres
            np.testing.assert_allclose(np.array(row["right_joints_2d"]), np.array(anno["uv"])[OPENPOSE_MAP],
                                       atol=1e-3, rtol=0)  # pixels
            assert row["right_valid"] and all(row["right_joints_valid"]) and not row["left_valid"]
            mano = np.array(anno["mano"]).reshape(61)
            np.testing.assert_allclose(row["right_mano_pose"], mano[:48], rtol=1e-6)
            np.testing.assert_allclose(row["right_mano_shape"], mano[48:58], rtol=1e-6)
            np.testing.assert_allclose(meta["mano_uv_root"] + [meta["mano_scale"]], mano[58:], rtol=1e-12)
    counts = read_manifest(outs["training"])["counts"]
    assert counts["frames"] == 20 and counts["right"]["with_3d"] == 20 and counts["left"]["valid"] == 0


def test_the_version_offset_is_the_releases_not_the_number_of_samples(outs):
    """5 samples written, yet the hom version of sample 0 is file 32560 (fh_utils.py:113, 165-167)."""
    table = handdata.open(outs["training"]).to_table(columns=["sequence", "frame"])
    frames = {}
    for seq, frame in zip(table.column("sequence").to_pylist(), table.column("frame").to_pylist()):
        frames.setdefault(seq, []).append(frame)
    assert frames == {f"training/{v}": [k * 32560 + i for i in range(5)] for k, v in
                      enumerate(("gs", "hom", "sample", "auto"))}


def test_versions_option(sample, tmp_path, cli):
    convert("freihand", sample[0].root, tmp_path / "a", converter.Options(versions="auto"), workers=1)
    table = handdata.open(tmp_path / "a").to_table(columns=["sequence", "frame"])
    assert set(table.column("sequence").to_pylist()) == {"training/auto"}
    assert table.column("frame").to_pylist() == [3 * 32560 + i for i in range(5)]
    assert converter.Options().chosen() == ("gs", "hom", "sample", "auto")  # the release's order
    result = cli("convert", "freihand", sample[0].root, tmp_path / "b", "--versions", "grey", "--workers", "1")
    assert result.exit_code == 2 and "'grey' is not one of" in result.output
    with pytest.raises(HanddataError, match="the evaluation set has gs images only"):
        converter.Options(split="evaluation", versions="hom")


def test_bad_input_is_one_line_naming_the_file(sample, tmp_path, cli):
    sample = sample[0]
    root = tmp_path / "FreiHAND_pub_v2"
    shutil.copytree(sample.root, root)
    k_file = root / "training_K.json"
    K = json.loads(k_file.read_text())
    K[2] = K[2][:2]
    k_file.write_text(json.dumps(K))
    result = cli("convert", "freihand", root, tmp_path / "a", "--workers", "1")
    assert result.exit_code == 2 and f"{k_file}: entry 2: expected shape (3, 3), got (2, 3)" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    shutil.copy(sample.root / "training_K.json", k_file)
    xyz_file = root / "training_xyz.json"
    xyz_file.write_text(json.dumps(json.loads(xyz_file.read_text())[:4]))
    result = cli("convert", "freihand", root, tmp_path / "b", "--workers", "1")
    assert result.exit_code == 2 and f"{xyz_file}: 4 entries, but training_K.json has 5" in result.stderr
    shutil.copy(sample.root / "training_xyz.json", xyz_file)
    (root / "training" / "rgb" / "00065121.jpg").unlink()  # sample 1, version "sample"
    result = cli("convert", "freihand", root, tmp_path / "c", "--workers", "1")
    assert result.exit_code == 2 and "00065121.jpg" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    (root / "training_mano.json").write_text("[[[0.1, ")
    result = cli("convert", "freihand", root, tmp_path / "e", "--workers", "1")
    assert result.exit_code == 2 and "training_mano.json: malformed JSON" in result.stderr


def test_evaluation_without_its_annotations(sample, tmp_path):
    root = tmp_path / "FreiHAND_pub_v2"
    shutil.copytree(sample[0].root, root)
    (root / "evaluation_xyz.json").unlink()
    done = convert("freihand", root, tmp_path / "out", converter.Options(split="evaluation"), workers=1)
    table = handdata.open(tmp_path / "out").to_table()
    assert table.num_rows == 4 and not given(table.column("right_joints_3d")).any()
    assert not any(any(v) for v in table.column("right_joints_valid").to_pylist())
    assert given(table.column("intrinsics")).all()
    assert done.manifest["counts"]["observed"]["samples_without_xyz"] == 4
    with pytest.raises(HanddataError, match="training_xyz.json: missing annotation file"):
        (root / "training_xyz.json").unlink()
        convert("freihand", root, tmp_path / "t", workers=1)


def _predictions(table) -> np.ndarray:
    """GT + seeded noise (per joint 8 mm, per hand 15 mm), as the out-of-tree run made them."""
    gt = fixed_list_to_numpy(table.column("right_joints_3d"))
    rng = np.random.default_rng(35)
    return gt.astype(np.float64) + rng.normal(0, 0.008, gt.shape) + rng.normal(0, 0.015, (len(gt), 1, 3))


def test_the_freihand_protocol_on_these_rows_equals_eval_py(outs, tmp_path):
    table = handdata.open(outs["evaluation"]).to_table()
    path = write_predictions(tmp_path / "p.parquet", table.column("sample_id").to_pylist(),
                             right_joints_3d=_predictions(table))
    report = evaluate(outs["evaluation"], path, protocol="freihand")
    for key, value in EVAL_PY.items():
        assert report["metrics"][key] == pytest.approx(value, rel=1e-6), key
    assert report["counts"] == {"hands": 4, "hands_missing": 0}


def test_the_pred_json_is_what_eval_py_reads(outs, tmp_path):
    """`handdata submit freihand` on the predictions above: lmb-freiburg/freihand@5ea4ab9 eval.py main() run out of
    tree on that very file (the stand-ins above) gave EVAL_PY's six numbers to the last digit, shape_is_mano False
    (21 points per verts entry); its scores.txt: "xyz_mean3d: 2.708729, xyz_auc3d: 0.458033, xyz_al_mean3d:
    1.235103, xyz_al_auc3d: 0.752525, mesh_mean3d: -100.000000, mesh_auc3d: -1.000000, ..., f_score_15: 0.280628".
    Here: its reading, pred[0][sample] = the prediction in the OpenPose order, metres, camera frame."""
    from handdata.evaluation.predictions import read_predictions
    from handdata.evaluation.submit import check, submit

    table = handdata.open(outs["evaluation"]).to_table(columns=["sample_id", "meta"])
    path = write_predictions(tmp_path / "p.parquet", table.column("sample_id").to_pylist(),
                             right_joints_3d=_predictions(handdata.open(outs["evaluation"]).to_table()))
    summary = submit("freihand", outs["evaluation"], path, tmp_path / "pred.json")
    xyz, verts = json.loads((tmp_path / "pred.json").read_text())
    assert summary.hands == len(xyz) == len(verts) == 4 and xyz == verts
    stored = fixed_list_to_numpy(read_predictions(path).column("right_joints_3d"))
    samples = [json.loads(m)["sample"] for m in table.column("meta").to_pylist()]
    assert sorted(samples) == [0, 1, 2, 3]
    for row, sample in enumerate(samples):  # eval.py:194-197 reads pred[0][idx] against evaluation_xyz.json[idx]
        inverse = np.argsort(OPENPOSE_MAP)  # mano21 -> OpenPose
        np.testing.assert_array_equal(np.array(xyz[sample]), stored[row][inverse].astype(np.float64))
    assert check(tmp_path / "pred.json", "freihand", outs["evaluation"]).ok
    assert check(tmp_path / "pred.json").benchmark == "freihand"  # z > 0: not HO-3D's OpenGL file
    flipped = [[[[x, -y, -z] for x, y, z in hand] for hand in part] for part in (xyz, verts)]
    (tmp_path / "gl.json").write_text(json.dumps(flipped))
    report = check(tmp_path / "gl.json", "freihand")
    assert not report.ok and "not FreiHAND's camera frame" in report.problems[0]
    training = handdata.open(outs["training"]).to_table()
    on_training = write_predictions(tmp_path / "t.parquet", training.column("sample_id").to_pylist(),
                                    right_joints_3d=_predictions(training))
    with pytest.raises(HanddataError, match="not FreiHAND's evaluation set"):
        submit("freihand", outs["training"], on_training, tmp_path / "training.json")
    one_left_out = _predictions(handdata.open(outs["evaluation"]).to_table())
    one_left_out[1] = np.nan  # "no prediction" for sample row 1
    missing = write_predictions(tmp_path / "m.parquet", table.column("sample_id").to_pylist(),
                                right_joints_3d=one_left_out)
    with pytest.raises(HanddataError, match="eval.py:194-197"):
        submit("freihand", outs["evaluation"], missing, tmp_path / "refused.json")
    assert not (tmp_path / "refused.json").exists()
