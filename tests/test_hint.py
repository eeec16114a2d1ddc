"""HInt: the real Ego4D names parsed, rows equal to what the JSON files say (remapped by joint name), HaMeR's PCK
against an independent computation, overlap with VISOR and Ego4D by identity, and bad input named."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
import handdata.converters.ego4d
from handdata.converters import hint
from handdata.core.context import Context
from handdata.core.joints import MANO21_NAMES
from handdata.evaluation import evaluate
from handdata.evaluation.overlap import overlap
from handdata.converters import convert
from handdata.io.errors import HanddataError
from handdata.samples.ego4d import CLIP_START, write_ego4d_sample
from handdata.samples.hint import write_hint_sample
from handdata.samples.visor import write_visor_sample

# HInt's keypoint order, as its visualiser names it (ddshan/hint visualize_HInt/coco_wholebody_hand.py:24-95): wrist,
# then thumb, forefinger, middle, ring, pinky, each from its base to its tip
HINT_ORDER = ("wrist",) + tuple(f"{finger}{k}" for finger in ("thumb", "index", "middle", "ring", "pinky")
                                for k in (1, 2, 3, 4))
BY_NAME = [HINT_ORDER.index(name) for name in MANO21_NAMES]  # mano21 joint j is HInt keypoint BY_NAME[j]


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    """VISOR and Ego4D samples, HInt planted with frames of both, all converted."""
    tmp = tmp_path_factory.mktemp("hint")
    visor = write_visor_sample(tmp / "visor", zipped=False)
    ego4d = write_ego4d_sample(tmp / "ego4d")
    sample = write_hint_sample(tmp / "hint", visor=visor.root, ego4d=ego4d.root)
    convert("hint", sample.root, tmp / "out_hint", hint.Options(folders="all", ego4d_metadata=ego4d.root / "ego4d.json"),
            workers=1)
    convert("visor", visor.root, tmp / "out_visor", workers=1)
    convert("ego4d", ego4d.root, tmp / "out_ego4d", handdata.converters.ego4d.Options(scenarios=("Cooking",), every=1.0),
            workers=1)
    return tmp, sample, ego4d


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_every_real_ego4d_name_is_parsed(real_dir, tmp_path):
    """ddshan/hint prep_HInt/ego4d_frame_names.json: each name split as prep_ego4d.py:141 splits it."""
    names = json.loads((real_dir / "hint" / "ego4d_frame_names.json").read_text())
    for folder, listed in names.items():
        (tmp_path / folder).mkdir()
        for name in listed:
            (tmp_path / folder / name).touch()
            (tmp_path / folder / name).with_suffix(".json").touch()
    ctx = Context()
    for split in ("train", "val", "test"):
        units = hint.units(tmp_path, hint.Options(split=split, source="ego4d", folders="all"), ctx)
        for folder in hint.folder_names(split, "ego4d", "all"):
            images = [im for u in units if u.payload.folder == folder for im in u.payload.images]
            assert len(images) == len(names[folder]), folder  # 11652, 514, 2320, 1714, 6953
            for image in images:
                clip, action, clip_frame, type_a, type_b, side = image.stem.split("_")
                meta = dict(image.meta)
                assert (meta["clip_uid"], meta["action_id"], meta["clip_frame"], meta["frame_type"]) == (
                    clip, action, int(clip_frame), f"{type_a}_{type_b}")
                assert image.side == {"l": "left", "r": "right"}[side]
                assert image.source == "ego4d_clip" and image.sequence == clip  # no ego4d.json: the clip's identity
    assert not ctx.errors and ctx.observed["ego4d_clip_not_mapped"] == sum(map(len, names.values()))
    assert sum(map(len, names.values())) == 23153


@pytest.mark.parametrize("name", ["00ccfa33-b669-420a-ba8d-4767a1565f23_06520a38_3118_post_frame_r.jpg",
                                  "00ccfa33-b669-420a-ba8d-4767a1565f23_06520a38-4e3d-4b20-b450-b2e7dbe69ead_3118"
                                  "_post_frame_x.jpg",
                                  "00ccfa33-b669-420a-ba8d-4767a1565f23_06520a38-4e3d-4b20-b450-b2e7dbe69ead_3118"
                                  "_mid_frame_r.jpg"])
def test_a_malformed_name_is_refused_with_its_name(tmp_path, name):
    folder = tmp_path / "TEST_ego4d_img"
    folder.mkdir()
    (folder / name).touch()
    (folder / name).with_suffix(".json").touch()
    with pytest.raises(HanddataError) as caught:
        hint.units(tmp_path, hint.Options(source="ego4d"), Context())
    assert name in str(caught.value) and "not a HInt ego4d image name" in str(caught.value)


def test_rows_are_what_the_files_say(trees):
    tmp, sample, ego4d = trees
    table = handdata.open(tmp / "out_hint").to_table()
    assert table.num_rows == sum(k.startswith("TEST_") for k in sample.annotations)  # --split test, the default
    clips = {c["clip_uid"]: c for c in ego4d.clips}
    for i, row in enumerate(table.to_pylist()):
        meta = json.loads(row["meta"])
        want = sample.annotations[f"{meta['folder']}/{meta['image_name']}"]
        side, other = want["side"], "left" if want["side"] == "right" else "right"
        keypoints = np.array(want["keypoints"])
        assert row[f"{side}_valid"] and not row[f"{other}_valid"]
        np.testing.assert_allclose(np.array(row[f"{side}_joints_2d"]), keypoints[BY_NAME], atol=1e-4)
        assert row[f"{side}_joints_occluded"] == [bool(want["occlusion"][k]) for k in BY_NAME]
        np.testing.assert_allclose(row[f"{side}_bbox"], want["bbox"][0], atol=1e-3)
        stem = meta["image_name"][:-4]
        if meta["folder"].split("_")[1] == "epick":  # EK_<index>_<video>_frame_<n>_<side>
            parts = stem.split("_")
            assert (row["sequence"], row["frame"]) == (f"{parts[2]}_{parts[3]}", int(parts[5]))
        elif meta["folder"].split("_")[1] == "ego4d":  # the canonical video's frame: video_start_frame + clip frame
            clip = clips[stem.split("_")[0]]
            assert row["sequence"] == clip["video_uid"] and row["frame"] == CLIP_START + int(stem.split("_")[2])
        assert row["split"] == "test" and meta["folder"].startswith("TEST_")
    assert len(set(table.column("sample_id").to_pylist())) == table.num_rows  # a hand annotated twice: two rows


def test_overlap_finds_the_planted_frames_by_identity(trees, tmp_path):
    tmp, sample, _ = trees
    report = overlap([tmp / "out_visor", tmp / "out_ego4d"], [tmp / "out_hint"], out=tmp_path / "shared.parquet")
    by_pair = {(Path(p.train).name, Path(p.eval).name): p for p in report.pairs}
    shared = report.shared.to_pylist()
    visor_ids = {r["train_sample_id"] for r in shared if r["kind"] == "identity" and Path(r["train_dataset"]).name == "out_visor"}
    assert {s.split("/")[-1] for s in visor_ids} == {str(int(n[-14:-4])) for n in sample.shared_visor}
    ego_pairs = {(r["train_sample_id"], r["eval_sample_id"]) for r in shared
                 if r["kind"] == "identity" and Path(r["train_dataset"]).name == "out_ego4d"}
    assert {t for t, _ in ego_pairs} == {f"ego4d/{v}/0/{f}" for v, f in sample.shared_ego4d}
    assert len(ego_pairs) == len(sample.shared_ego4d) + 1  # the hand annotated twice is two HInt rows
    assert by_pair[("out_visor", "out_hint")].counts["identity"] == len(sample.shared_visor)
    # the Ego4D frames were re-encoded for HInt: found again by their pictures, the EPIC ones by their bytes
    assert by_pair[("out_ego4d", "out_hint")].counts["perceptual"] == len(ego_pairs)
    assert by_pair[("out_visor", "out_hint")].eval_rows_shared == len(sample.shared_visor)


def test_disjoint_samples_share_nothing(trees, tmp_path):
    tmp, _, _ = trees
    alone = write_hint_sample(tmp_path / "alone", seed=3)  # no VISOR, no Ego4D frames in it
    convert("hint", alone.root, tmp_path / "out", workers=1)
    report = overlap([tmp / "out_visor", tmp / "out_ego4d"], [tmp_path / "out"])
    assert not report.overlaps, [p.counts for p in report.pairs]


def _pck_by_hand(gt, pred, box, valid, thr):
    """HaMeR's rule, written from pose_utils.py:317-322 on OpenPose-ordered arrays: per keypoint over the hands,
    correct / valid (|| p - g || <= thr x the box's longer side), then the mean over keypoints that have any."""
    scale = np.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])
    correct = (np.linalg.norm(pred - gt, axis=-1) <= thr * scale[:, None]) & valid
    counts = valid.sum(0)
    per_kp = {k: correct[:, k].sum() / counts[k] for k in range(21) if counts[k]}
    return per_kp, float(np.mean(list(per_kp.values())))


def test_hamer_pck_against_an_independent_computation(trees, tmp_path):
    tmp, sample, _ = trees
    root = tmp_path / "hint"
    shutil.copytree(sample.root, root)
    for k, path in enumerate(sorted(root.glob("TEST_*_img/*.json"))):
        data = json.loads(path.read_text())
        data[0]["keypoints"][7] = [None, None]  # keypoint 7 (index3) annotated nowhere: reported missing
        data[0]["bbox"][0][2 + k % 2] += 30 * (k % 3)  # boxes wider or taller than their hand: the longer side counts
        path.write_text(json.dumps(data))
    convert("hint", root, tmp_path / "out", workers=1)
    table = handdata.open(tmp_path / "out").to_table()
    rng = np.random.default_rng(5)
    gt, pred, boxes, valid, occluded, folders, rows = [], [], [], [], [], [], {"sample_id": []}
    for row in table.to_pylist():
        side = "right" if row["right_valid"] else "left"
        g = np.array(row[f"{side}_joints_2d"], float)[np.argsort(BY_NAME)]  # back to OpenPose order, by name
        box = np.array(row[f"{side}_bbox"])
        p = g + rng.normal(0, 0.08, g.shape) * max(box[2] - box[0], box[3] - box[1])
        gt.append(g), boxes.append(box), valid.append(np.isfinite(g).all(1))
        occluded.append(np.array(row[f"{side}_joints_occluded"])[np.argsort(BY_NAME)])
        pred.append(p)
        rows["sample_id"].append(row["sample_id"])
        folders.append(json.loads(row["meta"])["folder"])
        for s in ("right", "left"):
            rows.setdefault(f"{s}_joints_2d", []).append(
                np.nan_to_num(p, nan=0.0)[BY_NAME].tolist() if s == side else None)
    pq.write_table(pa.table(rows), tmp_path / "pred.parquet")
    gt, pred, boxes, valid, occluded = map(np.array, (gt, pred, boxes, valid, occluded))
    aspect = (boxes[:, 2] - boxes[:, 0]) / (boxes[:, 3] - boxes[:, 1])
    assert aspect.min() < 0.8 < 1.2 < aspect.max()  # boxes of varied aspect: the longer side matters
    result = evaluate(tmp_path / "out", tmp_path / "pred.parquet", protocol="hamer", by="source")
    for subset, mask in (("ALL", valid), ("VIS", valid & ~occluded), ("OCC", valid & occluded)):
        got = result["metrics"][subset]
        assert got["keypoints_missing"] == [7]  # no valid instance: missing, not NaN in the mean
        for thr in (0.05, 0.1, 0.15):
            per_kp, mean = _pck_by_hand(gt, pred, boxes, mask, thr)
            assert got[f"kpAvg_pck_{thr}"] == pytest.approx(mean, abs=1e-12), (subset, thr)
            assert {k: got[f"kp{k}_pck_{thr}"] for k in per_kp} == pytest.approx(per_kp, abs=1e-12)
            assert f"kp7_pck_{thr}" not in got
    sources = np.array([folder.split("_")[1] for folder in folders])  # TEST_<source>_img
    assert set(result["by"]) == {"ego4d", "epick", "newdays"}
    for source, part in result["by"].items():
        keep = sources == source
        _, mean = _pck_by_hand(gt[keep], pred[keep], boxes[keep], valid[keep], 0.1)
        assert part["metrics"]["ALL"]["kpAvg_pck_0.1"] == pytest.approx(mean, abs=1e-12)


def _one(tmp_path, change) -> tuple[Path, Path]:
    root = tmp_path / "hint"
    sample = write_hint_sample(root, per_folder=2)
    name = next(k for k in sample.annotations if k.startswith("TEST_newdays_img/"))
    return root, change(root / name)


def _two_hands(jpg: Path) -> Path:
    path = jpg.with_suffix(".json")
    data = json.loads(path.read_text())
    path.write_text(json.dumps(data * 2))
    return path


def _short_keypoints(jpg: Path) -> Path:
    path = jpg.with_suffix(".json")
    data = json.loads(path.read_text())
    data[0]["keypoints"] = data[0]["keypoints"][:20]
    path.write_text(json.dumps(data))
    return path


def _not_a_list(jpg: Path) -> Path:
    path = jpg.with_suffix(".json")
    path.write_text(json.dumps(json.loads(path.read_text())[0]))
    return path


def _image_missing(jpg: Path) -> Path:
    jpg.unlink()
    return jpg


@pytest.mark.parametrize("change,says", [(_two_hands, "a list of one hand"), (_short_keypoints, "keypoints"),
                                         (_not_a_list, "a list of one hand"), (_image_missing, "missing")])
def test_bad_input_is_named_under_the_error_policy(tmp_path, cli, change, says):
    root, bad = _one(tmp_path, change)
    result = cli("convert", "hint", root, tmp_path / "a", "--source", "newdays", "--workers", "1")
    assert result.exit_code == 2 and str(bad) in result.output and says in result.output
    assert len(result.output.strip().splitlines()) == 1
    result = cli("convert", "hint", root, tmp_path / "b", "--source", "newdays", "--workers", "1", "--on-error", "skip")
    assert result.exit_code == 1 and str(bad) in result.output
    rows = handdata.open(tmp_path / "b").to_table(columns=["meta"]).column("meta").to_pylist()
    assert bad.stem not in "".join(rows) and len(rows) == 1  # the one good image of the folder is converted


@pytest.mark.parametrize("metadata", [[], {"clips": {}}, {"videos": [{"video_uid": "v"}]}, {"clips": [1, "x"]}])
def test_an_ego4d_metadata_of_another_shape_is_refused(tmp_path, metadata):
    """--ego4d-metadata names a file that is not ego4d.json ({"clips": [{clip_uid, video_uid, ...}]}): exit 2
    naming it, not a silent fall back to the clips' identities."""
    folder = tmp_path / "TEST_ego4d_img"
    folder.mkdir()
    stem = "00ccfa33-b669-420a-ba8d-4767a1565f23_06520a38-4e3d-4b20-b450-b2e7dbe69ead_3118_post_frame_r"
    (folder / f"{stem}.jpg").touch()
    (folder / f"{stem}.json").touch()
    (tmp_path / "meta.json").write_text(json.dumps(metadata))
    options = hint.Options(split="test", source="ego4d", folders="img", ego4d_metadata=tmp_path / "meta.json")
    with pytest.raises(HanddataError, match=r"meta.json: holds no clips\[\] of \{clip_uid, video_uid"):
        hint.units(tmp_path, options, Context())


def test_clips_missing_from_the_ego4d_metadata_given_are_named_as_such(tmp_path, caplog):
    folder = tmp_path / "TEST_ego4d_img"
    folder.mkdir()
    stem = "00ccfa33-b669-420a-ba8d-4767a1565f23_06520a38-4e3d-4b20-b450-b2e7dbe69ead_3118_post_frame_r"
    (folder / f"{stem}.jpg").touch()
    (folder / f"{stem}.json").touch()
    (tmp_path / "meta.json").write_text(json.dumps({"clips": [{"clip_uid": "another", "video_uid": "v",
                                                                "video_start_frame": 0, "video_end_frame": 10}]}))
    options = hint.Options(split="test", source="ego4d", folders="img", ego4d_metadata=tmp_path / "meta.json")
    units = hint.units(tmp_path, options, Context())
    assert units[0].payload.images[0].source == "ego4d_clip"
    assert "their clips are not in the ego4d.json given" in caplog.text and "give --ego4d-metadata" not in caplog.text
