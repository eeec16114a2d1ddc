"""Label layers: the real Hands23 output, both stages on sample datasets, alignment, replacement, validation."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import handdata
import handdata.converters.visor
from handdata.core import masks
from handdata.core.context import Context
from handdata.io.errors import HanddataError
from handdata.labels.hands23 import label_hands23, parse_result
from handdata.labels.wildhands import label_wildhands
from handdata.converters import convert
from handdata.samples.hands23 import write_hands23_result
from handdata.samples.visor import write_visor_from_images, write_visor_sample
from handdata.samples.wildhands import write_wildhands_files

# formats/visor_hands23_ego4d.md §2.3: the released model's classes, in its order (demo.py writes "Later" for Lat)
DOC_GRASP_ORDER = ["NP-Palm", "NP-Fin", "Pow-Pris", "Pre-Pris", "Pow-Circ", "Pre-Circ", "Later", "Other"]
EPIC_FRAMES = {"EK_0010_P04_101_frame_0000013113.jpg": "P04_101_frame_0000013113.jpg",
               "EK_0028_P12_101_frame_0000086975.jpg": "P12_101_frame_0000086975.jpg"}


@pytest.fixture(scope="module")
def demo(real_dir):
    return real_dir / "hands23_demo"


def test_the_real_result_json_parses_as_the_file_says(demo):
    raw = json.loads((demo / "result" / "result.json").read_text())
    images = parse_result(demo / "result" / "result.json", demo / "result" / "masks", Context())
    parsed = [d for image in images for d in image.detections]
    expected = [(image["file_name"], p) for image in raw["images"] for p in image["predictions"]]
    assert len(parsed) == len(expected) == 11
    for detection, (file_name, prediction) in zip(parsed, expected):
        assert detection.grasp == DOC_GRASP_ORDER.index(prediction["grasp"])
        np.testing.assert_allclose(detection.grasp_scores,
                                   [float(prediction["grasp_scores"][g]) for g in DOC_GRASP_ORDER], rtol=1e-6)
        np.testing.assert_allclose(detection.box, [float(v) for v in prediction["hand_bbox"]])
        assert detection.side == prediction["hand_side"].split("_")[0]
        assert detection.score == float(prediction["hand_pred_score"])
        assert detection.contact_state == prediction["contact_state"]
        stem = file_name.split(".")[0]
        assert detection.mask == demo / "result" / "masks" / f"2_{prediction['hand_id']}_{stem}.png"


@pytest.fixture(scope="module")
def epic_visor(demo, tmp_path_factory):
    """A VISOR val dataset made of the two real EPIC frames the detector ran on, with a hand where it found one."""
    raw = json.loads((demo / "result" / "result.json").read_text())
    frames = {}
    for image in raw["images"]:
        if image["file_name"] not in EPIC_FRAMES:
            continue
        hands = {}
        for p in image["predictions"]:
            x0, y0, x1, y1 = (float(v) for v in p["hand_bbox"])
            inset = 0.04 * (x1 - x0)  # a ground-truth outline a little inside the detected box
            hands[p["hand_side"].replace("_", " ")] = [[x0 + inset, y0 + inset], [x1 - inset, y0 + inset],
                                                       [x1 - inset, y1 - inset], [x0 + inset, y1 - inset]]
        frames[EPIC_FRAMES[image["file_name"]]] = ((demo / "images" / image["file_name"]).read_bytes(), hands)
    root = tmp_path_factory.mktemp("epic") / "visor"
    write_visor_from_images(root, frames)
    out = root.parent / "out"
    convert("visor", root, out, handdata.converters.visor.Options(split="val"), workers=1)
    return out


def test_the_real_detections_land_on_the_epic_rows(demo, epic_visor):
    summary = label_hands23(epic_visor, demo / "result" / "result.json")
    counts = summary.counts
    assert (counts["images_in_file"], counts["images_matched"], counts["images_not_in_dataset"]) == (5, 2, 3)
    assert counts["right_matched"] + counts["left_matched"] == 4 and counts["detections_unassigned"] == 7
    ds = handdata.open(epic_visor, layers=["hands23"], decode=False)
    raw = {i["file_name"]: i for i in json.loads((demo / "result" / "result.json").read_text())["images"]}
    for row in ds:
        name = next(k for k, v in EPIC_FRAMES.items() if row["image"]["path"].endswith(v))
        for p in raw[name]["predictions"]:
            side = p["hand_side"].split("_")[0]
            assert row[f"{side}_grasp"] == DOC_GRASP_ORDER.index(p["grasp"])
            np.testing.assert_allclose(row[f"{side}_det_bbox"], [float(v) for v in p["hand_bbox"]], rtol=1e-6)
            assert row[f"{side}_match_iou"] > 0.8
            png = cv2.imread(str(demo / "result" / "masks" / f"2_{p['hand_id']}_{name.split('.')[0]}.png"))
            assert masks.area(row[f"{side}_det_mask"]) == int((png[:, :, 2] > 128).sum()) > 0


def _converted_visor(tmp_path, videos: dict) -> Path:
    """A VISOR sample of the given videos (extracted frames), converted: the dataset a layer is written to."""
    root = tmp_path / "visor"
    write_visor_sample(root, videos=videos, zipped=False)
    out = tmp_path / "out"
    convert("visor", root, out, workers=1)
    return out


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_a_layer_reads_in_step_and_touches_no_image_bytes(tmp_path, monkeypatch):
    out = _converted_visor(tmp_path, {"train": ["P01_01", "P02_03"]})
    detections = write_hands23_result(out, tmp_path / "det")
    import pyarrow.parquet as pq

    real_read = pq.ParquetFile.read_row_group

    def no_images(self, i, columns=None, **kwargs):  # a layer over N frames touches no image bytes
        assert columns is not None and "image" not in columns, columns
        return real_read(self, i, columns=columns, **kwargs)

    monkeypatch.setattr(pq.ParquetFile, "read_row_group", no_images)
    summary = label_hands23(out, detections.result)
    monkeypatch.undo()
    ds = handdata.open(out, layers=["hands23"], decode=False)
    assert "right_grasp" in ds.column_names and len(ds) == len(handdata.open(out))
    checked = 0
    for row in ds:
        for side in ("right", "left"):
            truth = detections.truth.get((row["sample_id"], side))
            if truth is None:
                assert row[f"{side}_grasp"] is None and row[f"{side}_det_bbox"] is None
                continue
            assert row[f"{side}_grasp"] == DOC_GRASP_ORDER.index(truth["grasp"])
            np.testing.assert_allclose(row[f"{side}_grasp_scores"], [float(truth["grasp_scores"][g]) for g in
                                                                     DOC_GRASP_ORDER], rtol=1e-6)
            assert row[f"{side}_det_score"] == pytest.approx(float(truth["hand_pred_score"]))
            assert masks.iou(row[f"{side}_det_mask"], row[f"{side}_mask"]) == pytest.approx(1.0)
            checked += 1
    assert checked >= 10 and summary.counts["detections_unassigned"] >= 1
    assert handdata.open(out).validate().ok


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_rerunning_replaces_the_layer_and_validate_notices_a_changed_file(tmp_path):
    out = _converted_visor(tmp_path, {"train": ["P01_01"]})
    detections = write_hands23_result(out, tmp_path / "det")
    label_hands23(out, detections.result, min_iou=0.5)
    first = json.loads((out / "manifest.json").read_text())["layers"]["hands23"]
    summary = label_hands23(out, detections.result, min_iou=1.0)  # only an identical box would match
    layer = json.loads((out / "manifest.json").read_text())["layers"]["hands23"]
    assert layer["options"]["min_iou"] == 1.0 and layer["shards"] != first["shards"]
    assert summary.counts["right_matched"] == 0 and not list((out / "labels").glob(".*"))
    assert handdata.open(out).validate().ok
    assert "config_name: hands23" in (out / "README.md").read_text()
    from handdata.converters import visor  # the card rewritten with the layer keeps the source's licence

    assert f"## Licence\n\n{visor.LICENSE}\n\n## Columns" in (out / "README.md").read_text()
    path = out / layer["shards"][0]["path"]
    path.write_bytes(path.read_bytes()[:-10] + b"0123456789")
    assert any("layer hands23" in p and "sha256" in p for p in handdata.open(out).validate().problems)


def test_an_ambiguous_image_name_is_an_error(tmp_path):
    out = _converted_visor(tmp_path, {"train": ["P01_01"], "val": ["P04_109"]})
    name = "P01_01_frame_0000000140.jpg"
    (tmp_path / "result.json").write_text(json.dumps({"images": [{"file_name": name, "predictions": []}]}))
    label_hands23(out, tmp_path / "result.json")  # one row has that base name: fine
    shutil.copy(out / "shards" / "P01_01-00000.parquet", tmp_path / "keep.parquet")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shards"].append(dict(manifest["shards"][0], path="shards/P01_01-copy.parquet"))
    shutil.copy(tmp_path / "keep.parquet", out / "shards" / "P01_01-copy.parquet")
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(HanddataError, match="fits 2 rows"):
        label_hands23(out, tmp_path / "result.json")


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_a_mask_of_another_size_than_its_image(tmp_path):
    out = _converted_visor(tmp_path, {"train": ["P01_01"]})
    detections = write_hands23_result(out, tmp_path / "det")
    first = sorted(detections.masks.glob("2_*.png"))[0]
    cv2.imwrite(str(first), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(HanddataError, match="mask is 10x10, its image is 1920x1080"):
        label_hands23(out, detections.result)
    summary = label_hands23(out, detections.result, on_error="skip")
    assert len(summary.entry["errors"]) == 1


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_wildhands_files_become_the_same_kind_of_layer(tmp_path):
    out = _converted_visor(tmp_path, {"train": ["P01_01", "P02_03"]})
    sample = write_wildhands_files(out, tmp_path / "wildhands")
    summary = label_wildhands(out, sample.grasp, sample.masks, modal=sample.modal)
    assert summary.counts["entries_matched"] == summary.counts["entries"] == len(handdata.open(out))
    assert summary.counts["modal_entries_matched"] == summary.counts["modal_entries"] == len(handdata.open(out))
    grasps = pickle.loads(sample.grasp.read_bytes())  # the file as written, read independently
    modal = pickle.loads(sample.modal.read_bytes())
    occluded = unlisted = 0
    checked = 0
    for row in handdata.open(out, layers=["wildhands"], decode=False):
        name = row["image"]["path"].rsplit("/", 1)[1]
        entry = grasps[name]
        for side in ("right", "left"):
            if entry[f"{side}_bbox"] is None:
                assert row[f"{side}_det_bbox"] is None and row[f"{side}_grasp"] is None
                assert row[f"{side}_unoccluded"] is None
                continue
            # 1 = unoccluded; a side the file does not list is occluded, as epic_seg_dataset.py:82-85 reads it
            assert row[f"{side}_unoccluded"] == (modal[name].get(side) == 1)
            occluded += modal[name].get(side) == 0
            unlisted += side not in modal[name]
            grasp = entry[f"{side}_grasp"]
            assert row[f"{side}_grasp"] == (None if grasp is None else DOC_GRASP_ORDER.index(grasp))
            np.testing.assert_allclose(row[f"{side}_det_bbox"], entry[f"{side}_bbox"], rtol=1e-6)
            assert row[f"{side}_match_iou"] == pytest.approx(1.0)
            expected = masks.decode(row[f"{side}_mask"]).astype(bool)
            if side == "left" and row["right_mask"] is not None:  # one channel: where both hands are, it says right
                expected &= ~masks.decode(row["right_mask"]).astype(bool)
            np.testing.assert_array_equal(masks.decode(row[f"{side}_det_mask"]).astype(bool), expected)
            checked += 1
    assert checked >= 10 and occluded and unlisted and handdata.open(out).validate().ok


def test_a_wildhands_pickle_that_would_run_code_is_refused(tmp_path, cli):
    out = _converted_visor(tmp_path, {"train": ["P01_01"]})
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    (tmp_path / "grasp.pkl").write_bytes(pickle.dumps({"P01_01_frame_0000000140.jpg": Evil()}))
    result = cli("label", "wildhands", out, "--grasp", tmp_path / "grasp.pkl")
    assert result.exit_code == 2 and "refused to unpickle posix.system" in result.stderr and not marker.exists()


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_the_cli_labels_and_info_shows_the_layer(tmp_path, cli):
    out = _converted_visor(tmp_path, {"train": ["P01_01"]})
    detections = write_hands23_result(out, tmp_path / "det")
    result = cli("label", "hands23", out, "--detections", detections.result, "--name", "h23")
    assert result.exit_code == 0 and "layer h23" in result.stdout
    info = cli("info", out)
    assert "layer h23 (hands23)" in info.stdout and "layers: h23" in info.stdout
    assert cli("label", "hands23", out, "--detections", detections.result, "--name", "Bad Name").exit_code == 2


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_a_layer_on_an_object_store_out_is_the_local_layer(tmp_path, object_store):
    """OUT as a pyarrow.fs URI (the `test://` stand-in for s3:// or gs://): the layer files and the manifest's
    record of them are the bytes a local OUT gets; no .partial object is left."""
    from handdata.dataset.manifest import read_manifest

    root = tmp_path / "visor"
    write_visor_sample(root, videos={"train": ["P01_01"]}, zipped=False)
    local, remote = tmp_path / "local", tmp_path / "bucket" / "out"
    convert("visor", root, local, workers=1)
    convert("visor", root, f"test://{remote}", workers=1)
    detections = write_hands23_result(local, tmp_path / "det")
    label_hands23(local, detections.result)
    summary = label_hands23(f"test://{remote}", detections.result)
    assert summary.dataset == f"test://{remote}"
    files = lambda out: {p.name: p.read_bytes() for p in (out / "labels" / "hands23").iterdir()}  # noqa: E731
    assert files(remote) == files(local) and len(files(local)) >= 1
    assert read_manifest(remote)["layers"] == read_manifest(local)["layers"]
    assert not list(remote.rglob("*.partial")) and handdata.open(remote).validate().ok


def test_a_card_rewritten_without_the_converter_keeps_only_a_licence_of_its_own(tmp_path):
    """write_card(license_note=None), as a label stage calls it, keeps the licence section of the card there; a
    card that is a symbolic link (out of the folder) is not read for its licence, and not written through."""
    from handdata.dataset.card import GENERIC_LICENSE, card_license, write_card
    from handdata.dataset.store import LocalStore

    out = _converted_visor(tmp_path, {"train": ["P01_01"]})
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "README.md").write_text((out / "README.md").read_text().replace("CC BY-NC 4.0", "TERMS-X"))
    write_card(out, manifest)
    assert "TERMS-X" in (out / "README.md").read_text()
    outside = tmp_path / "elsewhere.md"
    outside.write_text("## Licence\n\nSECRET\n\n## Columns\n")
    (out / "README.md").unlink()
    (out / "README.md").symlink_to(outside)
    assert card_license(LocalStore(out)) == GENERIC_LICENSE
    with pytest.raises(HanddataError, match="README.md: is a symbolic link"):
        write_card(out, manifest)
    assert outside.read_text() == "## Licence\n\nSECRET\n\n## Columns\n"
