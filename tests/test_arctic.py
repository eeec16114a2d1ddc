"""ARCTIC converter: every value against the source arrays, both GT routes, both image sets, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import handdata

from handdata.converters.arctic import Options
from handdata.converters import convert
from handdata.core.schema import fixed_list_to_numpy
from handdata.dataset.manifest import read_manifest

from cases import no_value


def read_table(out: Path) -> pa.Table:
    return handdata.open(out).to_table()


def col(table: pa.Table, name: str) -> np.ndarray:
    return fixed_list_to_numpy(table.column(name))


def load_split(root: Path, protocol: str, split: str = "train") -> dict:
    return np.load(root / "splits" / f"{protocol}_{split}.npy", allow_pickle=True).item()


def expected_rows(root: Path, protocol: str, split: str = "train") -> list[tuple[str, int, int]]:
    """(seq, view, image number) of every image the split lists."""
    rows = []
    for name in load_split(root, protocol, split)["imgnames"]:
        sid, seq, view, fname = name.split("/")[-4:]
        rows.append((f"{sid}/{seq}", int(view), int(fname[:5])))
    return rows


@pytest.fixture(scope="module")
def p2_out(arctic_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("p2") / "out"
    convert("arctic", arctic_sample.root, out, Options(protocol="p2"), workers=2)
    return out


@pytest.fixture(scope="module")
def p1_out(arctic_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("p1") / "out"
    convert("arctic", arctic_sample.root, out, Options(protocol="p1", image_set="cropped"), workers=1)
    return out


def test_p2_values_match_the_split_file(arctic_sample, p2_out):
    root = arctic_sample.root
    split = load_split(root, "p2")
    misc = json.loads((root / "meta" / "misc.json").read_text())
    table = read_table(p2_out)
    assert table.num_rows == len(expected_rows(root, "p2")) == 2 * 6
    assert sorted(table.column("sample_id").to_pylist()) == sorted(
        f"arctic/{seq}/{view}/{n}" for seq, view, n in expected_rows(root, "p2"))
    j3 = {s: col(table, f"{s}_joints_3d") for s in ("right", "left")}
    j2 = {s: col(table, f"{s}_joints_2d") for s in ("right", "left")}
    k = col(table, "intrinsics")
    seen_invalid = {"right": 0, "left": 0}
    for i, row in enumerate(table.to_pylist()):
        seq, number = row["sequence"], row["frame"]
        data = split["data_dict"][seq]
        ioi = misc[seq.split("/")[0]]["ioi_offset"]
        vidx = number - ioi
        assert ioi > 0 and json.loads(row["meta"])["vidx"] == vidx
        # ARCTIC's ego box is fixed (1400, 1000, 14); at x0.3 it is (420, 300, 4.2) (dataset_utils.py)
        np.testing.assert_allclose(json.loads(row["meta"])["bbox"], [420, 300, 4.2], atol=1e-4)
        assert (row["camera"], row["split"], row["dataset"]) == ("0", "train", "arctic")
        assert (row["image_width"], row["image_height"]) == (840, 600)
        path = f"cropped_images/{seq}/0/{number:05d}.jpg"
        assert row["image"] == {"bytes": (root / path).read_bytes(), "path": path}  # bytes verbatim
        K = data["params"]["K_ego"][vidx]
        np.testing.assert_allclose(k[i], 0.3 * np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]), rtol=1e-6)
        np.testing.assert_allclose(row["distortion"], data["params"]["dist"][vidx], rtol=1e-6)
        assert row["distortion_model"] == "opencv"
        is_valid = data["cam_coord"]["is_valid"][vidx, 0]
        for side, short in (("right", "r"), ("left", "l")):
            valid = bool(data["cam_coord"][f"{side}_valid"][vidx, 0] * is_valid)
            seen_invalid[side] += not valid
            assert row[f"{side}_valid"] is valid
            assert row[f"{side}_joints_valid"] == [valid] * 21
            np.testing.assert_array_equal(j3[side][i], data["cam_coord"][f"joints.{side}"][vidx, 0])
            np.testing.assert_allclose(j2[side][i], data["2d"][f"joints.{side}"][vidx, 0] * 0.3, rtol=1e-6)
            pose = np.concatenate([data["cam_coord"][f"rot_{short}_cam"][vidx, 0], data["params"][f"pose_{short}"][vidx]])
            np.testing.assert_allclose(row[f"{side}_mano_pose"], pose, rtol=1e-6)
            shape = data["params"][f"shape_{short}"]
            np.testing.assert_allclose(row[f"{side}_mano_shape"], shape[vidx] if shape.ndim == 2 else shape, rtol=1e-6)
            if valid:
                uv = data["2d"][f"joints.{side}"][vidx, 0] * 0.3
                np.testing.assert_allclose(row[f"{side}_bbox"], [*uv.min(0), *uv.max(0)], rtol=1e-5)
            else:
                assert no_value(row[f"{side}_bbox"])  # NaN: no box (schemas/frame.json)
            assert row[f"{side}_mask"] is None and row[f"{side}_contact"] is None
    assert seen_invalid["right"] and seen_invalid["left"]  # the sample's invalid frames came through
    counts = read_manifest(p2_out)["counts"]
    assert counts["frames"] == table.num_rows
    assert counts["right"]["valid"] == sum(table.column("right_valid").to_pylist())
    assert counts["right"]["with_3d"] == counts["right"]["valid"] and counts["right"]["with_mask"] == 0


def test_a_processed_sequence_with_one_shape_vector_reads_as_the_tiled_one(arctic_copy, tmp_path):
    """Processed sequences tile the betas (T, 10); raw_seqs' mano.npy has one (10,): both readings give the rows."""
    root = Path(arctic_copy)
    path = next((root / "processed").rglob("*.npy"))
    data = np.load(path, allow_pickle=True).item()
    assert np.asarray(data["params"]["shape_r"]).ndim == 2
    tiled = handdata.convert("arctic", root, tmp_path / "tiled", processed=root / "processed", workers=1)
    for side in ("r", "l"):
        data["params"][f"shape_{side}"] = data["params"][f"shape_{side}"][0]
    np.save(path, data)
    single = handdata.convert("arctic", root, tmp_path / "single", processed=root / "processed", workers=1)
    assert [s["sha256"] for s in tiled.manifest["shards"]] == [s["sha256"] for s in single.manifest["shards"]]


def test_ego_joints_project_with_the_stored_intrinsics(p2_out):
    table = read_table(p2_out)
    k, j3, j2 = col(table, "intrinsics"), col(table, "right_joints_3d"), col(table, "right_joints_2d")
    u = k[:, None, 0] * j3[..., 0] / j3[..., 2] + k[:, None, 2]
    v = k[:, None, 1] * j3[..., 1] / j3[..., 2] + k[:, None, 3]
    np.testing.assert_allclose(np.stack([u, v], -1), j2, atol=1e-2)  # undistorted projection, 840x600 px


def test_p1_allocentric_views_through_the_crop(arctic_sample, p1_out):
    root = arctic_sample.root
    split = load_split(root, "p1")
    misc = json.loads((root / "meta" / "misc.json").read_text())
    table = read_table(p1_out)
    assert table.num_rows == len(expected_rows(root, "p1")) == 2 * 6 * 8
    assert sorted(set(table.column("camera").to_pylist())) == [str(v) for v in range(1, 9)]
    k, j2, j3 = col(table, "intrinsics"), col(table, "left_joints_2d"), col(table, "left_joints_3d")
    for i, row in enumerate(table.to_pylist()):
        seq, view, number = row["sequence"], int(row["camera"]), row["frame"]
        data = split["data_dict"][seq]
        vidx = number - misc[seq.split("/")[0]]["ioi_offset"]
        cx, cy, scale = data["bbox"][vidx, view]
        side = 1.5 * 200 * scale  # crop_images.py: 1.5x the object box, resized to 1000
        x0, y0, f = cx - side / 2, cy - side / 2, 1000 / side
        uv = data["2d"]["joints.left"][vidx, view]
        np.testing.assert_allclose(j2[i], np.stack([(uv[:, 0] - x0) * f, (uv[:, 1] - y0) * f], -1), atol=2e-3)
        np.testing.assert_array_equal(j3[i], data["cam_coord"]["joints.left"][vidx, view])
        K = np.array(misc[seq.split("/")[0]]["intris_mat"][view - 1])
        np.testing.assert_allclose(k[i], [K[0, 0] * f, K[1, 1] * f, (K[0, 2] - x0) * f, (K[1, 2] - y0) * f], rtol=1e-5)
        assert (row["image_width"], row["image_height"]) == (1000, 1000)
        assert row["distortion"] is None and row["distortion_model"] is None
        # crop_images.py centres the 1.5x crop on ARCTIC's box: in the 1000x1000 crop it is (500, 500, 1000/300)
        np.testing.assert_allclose(json.loads(row["meta"])["bbox"], [500, 500, 1000 / 300], atol=1e-3)
        assert row["left_valid"] is bool(data["cam_coord"]["left_valid"][vidx, view] * data["cam_coord"]["is_valid"][vidx, view])
    # and the carried-through intrinsics still project the 3D joints onto the stored 2D joints
    u = k[:, None, 0] * j3[..., 0] / j3[..., 2] + k[:, None, 2]
    np.testing.assert_allclose(u, j2[..., 0], atol=1e-2)


def test_full_resolution_image_set(tmp_path):
    from handdata.samples.arctic import write_arctic_sample

    sample = write_arctic_sample(tmp_path / "arctic_data" / "data", num_frames=22, protocols=("p2",), image_sets=("full",),
                                 splits={"train": ["s01/box_grab_01"], "val": [], "test": []})  # 2 egocentric images
    out = tmp_path / "full"
    convert("arctic", sample.root, out, Options(image_set="full"), workers=1)
    split = load_split(sample.root, "p2")
    table = read_table(out)
    row = table.slice(0, 1).to_pylist()[0]
    data = split["data_dict"][row["sequence"]]
    vidx = json.loads(row["meta"])["vidx"]
    K = data["params"]["K_ego"][vidx]
    assert (row["image_width"], row["image_height"]) == (2800, 2000)
    assert row["image"]["path"].startswith("images/")
    np.testing.assert_allclose(row["intrinsics"], [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rtol=1e-6)
    np.testing.assert_allclose(col(table, "right_joints_2d")[0], data["2d"]["joints.right"][vidx, 0], rtol=1e-6)


def test_processed_sequences_give_the_same_shards(arctic_sample, tmp_path, p2_out):
    root = tmp_path / "arctic_data" / "data"
    shutil.copytree(arctic_sample.root, root, ignore=shutil.ignore_patterns("splits"))
    out = tmp_path / "out"
    convert("arctic", root, out, Options(processed=root / "processed"), workers=1)
    a, b = read_manifest(p2_out), read_manifest(out)
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    assert a["counts"] == b["counts"]


def test_images_without_a_gt_row_are_counted(arctic_copy, tmp_path):
    split = load_split(arctic_copy, "p2")
    seq = "s01/box_grab_01"
    T = split["data_dict"][seq]["params"]["pose_r"].shape[0]
    for number in (1, T + 2):  # ioi_offset 2: vidx -1 and T are outside the GT
        rel = f"cropped_images/{seq}/0/{number:05d}.jpg"
        shutil.copy(arctic_copy / f"cropped_images/{seq}/0/00010.jpg", arctic_copy / rel)
        split["imgnames"].append(f"./arctic_data/data/images/{seq}/0/{number:05d}.jpg")
    np.save(arctic_copy / "splits" / "p2_train.npy", split)
    out = tmp_path / "out"
    summary = convert("arctic", arctic_copy, out, workers=1)
    assert summary.manifest["counts"]["skipped"] == {"no_gt_row": 2}
    assert summary.manifest["counts"]["frames"] == 12 and summary.errors == []


def test_single_matrix_intrinsics_and_distortion_are_read(arctic_copy, tmp_path, p2_out):
    """data_doc.md lists K_ego as 3x3 and dist as 8 (UNVERIFIED against (T, 3, 3) / (T, 8)): accept both."""
    split = load_split(arctic_copy, "p2")
    for data in split["data_dict"].values():
        data["params"]["K_ego"] = data["params"]["K_ego"][0]
        data["params"]["dist"] = data["params"]["dist"][0]
    np.save(arctic_copy / "splits" / "p2_train.npy", split)
    out = tmp_path / "out"
    convert("arctic", arctic_copy, out, workers=1)
    np.testing.assert_array_equal(col(read_table(out), "intrinsics"), col(read_table(p2_out), "intrinsics"))


# ----------------------------------------------------------------------------------------------- bad input


def _one_line(text: str) -> str:
    lines = [line for line in text.strip().splitlines() if line]
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def test_truncated_jpeg(arctic_copy, tmp_path, cli):
    path = arctic_copy / "cropped_images/s01/box_grab_01/0/00012.jpg"
    path.write_bytes(path.read_bytes()[:3000])
    result = cli("convert", "arctic", arctic_copy, tmp_path / "a", "--workers", "1")
    assert result.exit_code == 2
    line = _one_line(result.stderr)
    assert str(path) in line and "truncated JPEG" in line
    result = cli("convert", "arctic", arctic_copy, tmp_path / "b", "--on-error", "skip")
    assert result.exit_code == 1
    manifest = read_manifest(tmp_path / "b")
    assert [(e["file"], e["unit"]) for e in manifest["errors"]] == [(str(path), "s01_box_grab_01_p2")]
    assert manifest["counts"]["frames"] == 11 and manifest["counts"]["skipped"] == {"error": 1}


def test_missing_image(arctic_copy, tmp_path, cli):
    path = arctic_copy / "cropped_images/s01/laptop_use_02/0/00013.jpg"
    path.unlink()
    result = cli("convert", "arctic", arctic_copy, tmp_path / "a")
    assert result.exit_code == 2 and "missing image" in _one_line(result.stderr) and str(path) in result.stderr
    result = cli("convert", "arctic", arctic_copy, tmp_path / "b", "--on-error", "skip")
    assert result.exit_code == 1 and "missing image" in result.stderr
    assert read_manifest(tmp_path / "b")["errors"][0]["reason"] == "missing image"


def test_split_file_with_a_missing_key(arctic_copy, tmp_path, cli):
    split = load_split(arctic_copy, "p2")
    del split["data_dict"]["s01/laptop_use_02"]["cam_coord"]["joints.right"]
    np.save(arctic_copy / "splits" / "p2_train.npy", split)
    result = cli("convert", "arctic", arctic_copy, tmp_path / "a")
    line = _one_line(result.stderr)
    assert result.exit_code == 2 and "p2_train.npy" in line and "missing key cam_coord.joints.right" in line
    result = cli("convert", "arctic", arctic_copy, tmp_path / "b", "--on-error", "skip")
    assert result.exit_code == 1
    manifest = read_manifest(tmp_path / "b")
    assert [e["unit"] for e in manifest["errors"]] == ["s01_laptop_use_02_p2"]
    assert manifest["counts"]["frames"] == 6  # the other sequence converted
    del split["imgnames"]
    np.save(arctic_copy / "splits" / "p2_train.npy", split)
    result = cli("convert", "arctic", arctic_copy, tmp_path / "c", "--on-error", "skip")
    assert result.exit_code == 2 and "missing key 'imgnames'" in _one_line(result.stderr)


def test_misc_without_the_subject(arctic_copy, tmp_path, cli):
    misc_path = arctic_copy / "meta" / "misc.json"
    misc = json.loads(misc_path.read_text())
    del misc["s01"]
    misc_path.write_text(json.dumps(misc))
    result = cli("convert", "arctic", arctic_copy, tmp_path / "a")
    line = _one_line(result.stderr)
    assert result.exit_code == 2 and str(misc_path) in line and "subject s01" in line
    result = cli("convert", "arctic", arctic_copy, tmp_path / "b", "--on-error", "skip", "--split", "train")
    assert result.exit_code == 1
    assert {e["unit"] for e in read_manifest(tmp_path / "b")["errors"]} == {"s01_box_grab_01_p2", "s01_laptop_use_02_p2"}


def test_malformed_misc_json_and_missing_split(arctic_copy, tmp_path, cli):
    (arctic_copy / "meta" / "misc.json").write_text("{not json")
    result = cli("convert", "arctic", arctic_copy, tmp_path / "a")
    assert result.exit_code == 2 and "misc.json: malformed JSON" in _one_line(result.stderr)
    result = cli("convert", "arctic", arctic_copy / "nope", tmp_path / "b")
    assert result.exit_code == 2 and "not a folder" in _one_line(result.stderr)


def test_no_split_file_and_no_processed_folder(arctic_copy, tmp_path, cli):
    shutil.rmtree(arctic_copy / "splits")
    result = cli("convert", "arctic", arctic_copy, tmp_path / "a")
    assert result.exit_code == 2 and "p2_train.npy: no split file" in _one_line(result.stderr)


def test_a_wrongly_sized_image_is_refused(arctic_copy, tmp_path, cli):
    """Intrinsics are carried into the stored image's pixels: an image of another size would silently break them."""
    import cv2

    path = arctic_copy / "cropped_images/s01/box_grab_01/0/00011.jpg"
    cv2.imwrite(str(path), np.zeros((300, 420, 3), np.uint8))
    result = cli("convert", "arctic", arctic_copy, tmp_path / "a")
    assert result.exit_code == 2 and "image is 420x300, expected 840x600" in _one_line(result.stderr)
