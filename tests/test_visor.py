"""VISOR converter: masks against an independent rasterisation, glove and contact semantics, both frame sources."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import handdata
from skimage.draw import polygon as fill_polygon

from handdata.core import masks
from handdata.converters.visor import Options
from handdata.converters import convert
from handdata.samples.visor import write_visor_sample
from handdata.core.schema import fixed_list_to_numpy
from handdata.dataset.manifest import read_manifest
from handdata.quality.validate import validate


@pytest.fixture(scope="module")
def corrections(real_dir):
    return json.loads((real_dir / "visor" / "correct.json").read_text())


@pytest.fixture(scope="module")
def sample(tmp_path_factory, corrections):
    return write_visor_sample(tmp_path_factory.mktemp("visor") / "visor", corrections=corrections)


@pytest.fixture(scope="module")
def out(sample, real_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("visor_out") / "out"
    options = Options(correct=real_dir / "visor" / "correct.json",
                      classes=real_dir / "visor" / "EPIC_100_noun_classes_v2.csv")
    convert("visor", sample.root, out, options, workers=2)
    return out


def rows(out) -> dict[str, dict]:
    table = handdata.open(out).to_table()
    return {r["sample_id"]: r for r in table.to_pylist()}


def independent_mask(polygons, h=1080, w=1920) -> np.ndarray:
    mask = np.zeros((h, w), bool)
    for polygon in polygons:
        if len(polygon) >= 3:
            points = np.asarray(polygon)
            rr, cc = fill_polygon(points[:, 1], points[:, 0], shape=(h, w))
            mask[rr, cc] = True
    return mask


def entity(sample, name, entity_name):
    return next(e for e in sample.frames[name]["annotations"] if e["name"] == entity_name)


def test_masks_match_an_independent_rasterisation(sample, out):
    got = rows(out)
    cases = {  # (frame, side): the polygons that make the hand, per VISOR-HOS's rules, spelled out here
        ("P01_01_frame_0000000140.jpg", "left"): [("left hand",)],  # two polygons, plus an empty and a 2-point one
        ("P01_01_frame_0000000212.jpg", "left"): [("left hand",), ("rubber glove",)],  # hand in glove
        ("P01_01_frame_0000000305.jpg", "right"): [("right hand",), ("oven glove",)],  # typo 'rigth hand'
        ("P01_01_frame_0000000388.jpg", "right"): [("right hand",)],  # glove without on_which_hand: not merged
        ("P01_01_frame_0000000451.jpg", "right"): [("glove",)],  # the glove stands for the unannotated hand
        ("P01_01_frame_0000000530.jpg", "left"): [("left hand",)],  # lists the hand, not in contact: not merged
        ("P01_01_frame_0000000602.jpg", "left"): [("oven glove",)],  # on both hands, none annotated: one, the left
    }
    for (name, side), parts in cases.items():
        polygons = [p for (part,) in parts for p in entity(sample, name, part)["segments"]]
        expected = independent_mask(polygons)
        row = got[f"visor/P01_01/0/{int(name[-14:-4])}"]
        mask = masks.decode(row[f"{side}_mask"]).astype(bool)
        assert mask.shape == (1080, 1920)
        iou = (mask & expected).sum() / (mask | expected).sum()
        assert iou > 0.97, (name, side, iou)
        ys, xs = np.nonzero(expected)
        np.testing.assert_allclose(row[f"{side}_bbox"], [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], atol=1.5)


def test_contact_and_gloves(sample, out):
    got = rows(out)
    meta = lambda frame: json.loads(got[f"visor/P01_01/0/{frame}"]["meta"])
    row = lambda frame: got[f"visor/P01_01/0/{frame}"]
    assert (row(140)["right_contact"], row(140)["left_contact"]) == ("object", "none")
    assert meta(140)["right"]["contact_class"] == "knife" and meta(140)["right"]["contact_name"] == "knife"
    assert row(212)["left_contact"] == "object" and meta(212)["left"]["contact_name"] == "plate"  # through the glove
    assert meta(212)["left"]["glove_ids"] == [entity(sample, "P01_01_frame_0000000212.jpg", "rubber glove")["id"]]
    assert row(212)["right_contact"] == "inconclusive"  # none-of-the-above
    assert (row(305)["left_contact"], row(305)["right_contact"]) == ("none", "none")  # glove-not-in-contact
    assert meta(305)["right"]["glove_ids"] == meta(305)["left"]["glove_ids"] != []
    assert row(388)["right_contact"] == "object" and meta(388)["right"]["contact_class"] == "glove"
    assert row(388)["left_contact"] == "inconclusive"
    assert row(451)["right_valid"] and meta(451)["right"]["entity_id"] is None  # glove-only hand
    assert row(451)["right_contact"] == "object" and meta(451)["right"]["contact_name"] == "pan"
    assert row(451)["left_contact"] == "inconclusive"  # None
    assert row(530)["left_contact"] == "none" and meta(530)["left"]["glove_ids"] == []
    assert row(530)["right_contact"] == "object" and meta(530)["right"]["contact_name"] == "rubber glove"
    assert row(602)["left_valid"] and not row(602)["right_valid"] and row(602)["left_contact"] == "none"
    assert meta(140)["subsequence"] == "P01_01_seq_00000"
    assert read_manifest(out)["counts"]["skipped"]["polygon_under_3_points"] == 6  # 2 per copy of frame 140


def test_the_real_correct_json_is_applied(sample, out, tmp_path, corrections):
    name = "P02_03_frame_0000003199.jpg"
    assert name in corrections and name in sample.frames
    fixed = rows(out)["visor/P02_03/0/3199"]
    assert fixed["right_contact"] == "object"
    assert json.loads(fixed["meta"])["right"]["contact_id"] == corrections[name]["right hand"]
    plain = tmp_path / "plain"
    convert("visor", sample.root, plain, workers=1)
    assert rows(plain)["visor/P02_03/0/3199"]["right_contact"] == "none"  # what the file says before the fix


def test_no_geometry_beyond_masks(out):
    table = handdata.open(out).to_table()
    assert np.isnan(fixed_list_to_numpy(table.column("intrinsics"))).all()  # NaN: unknown (schemas/frame.json)
    assert np.isnan(fixed_list_to_numpy(table.column("right_joints_3d"))).all()
    assert np.isnan(fixed_list_to_numpy(table.column("left_joints_2d"))).all()
    assert not fixed_list_to_numpy(table.column("left_joints_valid")).any()
    assert validate(out, workers=1).ok


def test_zipped_and_extracted_frames_give_identical_shards(tmp_path, corrections):
    shas = []
    for form, kwargs in (("zip", {"extracted": False}), ("dir", {"zipped": False})):
        root = tmp_path / form
        write_visor_sample(root, corrections=corrections, **kwargs)
        convert("visor", root, tmp_path / f"out_{form}", Options(correct=None), workers=1)
        shas.append([s["sha256"] for s in read_manifest(tmp_path / f"out_{form}")["shards"]])
    assert shas[0] == shas[1] and len(shas[0]) == 3


def test_bad_input(sample, tmp_path, cli):
    root = tmp_path / "visor"
    shutil.copytree(sample.root, root)
    frames = root / "GroundTruth-SparseAnnotations/rgb_frames/train/P03/P03_101"
    shutil.rmtree(frames)
    frames.with_suffix(".zip").unlink()
    result = cli("convert", "visor", root, tmp_path / "a")
    assert result.exit_code == 2 and "no frames: neither this folder nor P03_101.zip" in result.stderr
    result = cli("convert", "visor", root, tmp_path / "b", "--on-error", "skip")
    assert result.exit_code == 1 and read_manifest(tmp_path / "b")["errors"][0]["unit"] == "P03_101"
    shutil.rmtree(root / "GroundTruth-SparseAnnotations/rgb_frames/train/P01/P01_01")  # only the zip is left
    result = cli("convert", "visor", root, tmp_path / "c", "--on-error", "skip", "--images", "reference")
    assert result.exit_code == 1 and "--images reference needs image files of their own" in result.stderr
    (root / "GroundTruth-SparseAnnotations/annotations/train/P02_03.json").write_text("{oops")
    result = cli("convert", "visor", root, tmp_path / "d", "--on-error", "skip")
    assert result.exit_code == 1
    assert any("P02_03.json: malformed JSON" in e["file"] + ": " + e["reason"] for e in
               read_manifest(tmp_path / "d")["errors"])
