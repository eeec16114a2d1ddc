"""`handdata export hamer`: webdataset tars HaMeR's and WiLoR's own readers take unchanged.

HaMeR (geopavlakos/hamer@3a01849f4148352e9260b69bf28b65d1671a4905) and WiLoR
(rolpotamias/WiLoR@819369a764905a26a4e80aae04bbfa9c7e4f6512) were run out of tree on the export of the demo
datasets (`handdata demo`: ARCTIC p2, AssemblyHands, H2O, HOT3D's first 4 rows, Ego-Exo4D, HInt, EpicHands,
DexYCB, HO-3D; handdata at the merge of rel-compat, f407493): HaMeR's
`ImageDataset.load_tars_as_webdataset` (train=False and train=True, resampled with epoch_size, 2 DataLoader workers),
its `get_example` (BBOX_SHAPE unset as in its training configs, and [192, 256] as in its released model config),
WiLoR's `get_example` (wilor/datasets/utils.py) under WiLoR's model_config.yaml, and HaMeR's Keypoint2DLoss,
Keypoint3DLoss and ParameterLoss (hamer/models/losses.py). Stand-ins: MANO_RIGHT/LEFT.pkl (licensed) by files
holding a made-up hands_mean (and a chumpy object, as the real ones do); the MANO layer itself was not run (no
model forward: the losses took GT + noise). What they gave is recorded below; these tests check the export
against it and against independent computations, without HaMeR.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import pickletools
import re
import sys
import tarfile
import types
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from handdata.core import fisheye
from handdata.core.joints import MANO21_NAMES, MANO21_TO_OPENPOSE21, OPENPOSE21_NAMES
from handdata.io import safepickle
from handdata.io.errors import HanddataError
from handdata.tools.hamer import export_hamer
from handdata.tools.hamer import export as export_module
from handdata.tools.hamer import tars as tars_module

# hamer/models/mano_wrapper.py:20: HaMeR's joints are MANO's 16 and the tips (thumb, index, middle, ring, pinky:
# handdata's mano21), reordered by this into OpenPose's order
HAMER_MANO_TO_OPENPOSE = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
# what HaMeR's reader unpickled from data.pyd (hand dict) and what process_webdataset_tar_item then yielded
# (image_dataset.py:417-434), with the low1 filters: key -> [shape, dtype]
HAMER_PYD_LAYOUT = {
    "keypoints_2d": [[21, 3], "float32"], "keypoints_3d": [[21, 4], "float32"], "center": [[2], "float32"],
    "scale": [[2], "float32"], "hand_pose": [[48], "float32"], "betas": [[10], "float32"], "right": [[], "float32"],
    "has_hand_pose": [[], "float32"], "has_betas": [[], "float32"], "extra_info": {"sample_id": "str", "side": "str"}}
HAMER_ITEM_LAYOUT = {
    "img": [[3, 256, 256], "float32"], "mask": [[256, 256], "float32"], "keypoints_2d": [[21, 3], "float32"],
    "keypoints_3d": [[21, 4], "float32"], "orig_keypoints_2d": [[21, 3], "float32"], "box_center": [[2], "float32"],
    "box_size": "float32", "img_size": [[2], "float64"],
    "mano_params": {"global_orient": [[3], "float32"], "hand_pose": [[45], "float32"], "betas": [[10], "float32"]},
    "has_mano_params": {"global_orient": [[], "float64"], "hand_pose": [[], "float64"], "betas": [[], "float64"]},
    "mano_params_is_axis_angle": {"global_orient": "bool", "hand_pose": "bool", "betas": "bool"},
    "_scale": [[2], "float32"], "_trans": [[2, 3], "float64"], "imgname": "str", "__key__": "str"}
# items HaMeR's reader yielded per export (every exported hand but those filter_numkp dropped), its largest
# differences from the rows (2D: crop pixels over crops of 32 px and more, and in the image's pixels over all;
# 3D: metres; the MANO pose: radians, with the stand-in mean), the same under WiLoR's reader and under
# BBOX_SHAPE [192, 256]
HAMER_ITEMS = {"ARCTIC-TRAIN": 24, "ASSEMBLYHANDS-TRAIN": 53, "H2O-VAL": 15, "EGOEXO4D-VAL": 8, "HINT-TEST": 12,
               "EPICHANDS": 24, "DEXYCB-VAL": 41, "HO3D-EVALUATION": 10, "HOT3D-TRAIN": 8}
HAMER_EXPORTED = {"ASSEMBLYHANDS-TRAIN": 63}
HAMER_MAX_2D_CROP_PX, HAMER_MAX_3D_M, HAMER_MAX_POSE_RAD = 8.5e-5, 6.2e-8, 3.0e-8
HAMER_MAX_2D_IMAGE_PX = 1.5e-4  # over every hand, EpicHands' 5.7 px crop included (float32 at x ~ 1500: 1.2e-4 steps)
# HaMeR's L1 losses on 4 training batches (augmented) of GT + N(0, 4 px) in 2D and N(0, 1 cm) in 3D: the mean
# per labelled coordinate against sigma sqrt(2/pi) (2D) and sigma sqrt(2) sqrt(2/pi) (3D, root-centred)
HAMER_LOSS_2D_PX, HAMER_EXPECTED_2D_PX = 3.055, 3.1915
HAMER_LOSS_3D_M, HAMER_EXPECTED_3D_M = 0.011054, 0.011284
# visor: no 2D keypoints, every hand dropped by filter_numkp; HaMeR's resampled reader then never yields
DEMO = ("arctic_p2", "assemblyhands", "h2o", "egoexo4d", "hint", "epichands", "dexycb", "ho3d")
HOT3D_ROWS = 4


def _stand_in_mano(folder: Path, seed: int = 7) -> dict:
    """MANO_RIGHT/LEFT.pkl stand-ins: a made-up hands_mean (the left one mirrored, as MANO's is) and, as the real
    files have, a chumpy object the exporter must read past without chumpy."""
    folder.mkdir(parents=True, exist_ok=True)
    chumpy, ch = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch.Ch = Ch
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules.update({"chumpy": chumpy, "chumpy.ch": ch})
    try:
        right = np.random.default_rng(seed).normal(0, 0.2, 45)
        means = {"right": right, "left": (right.reshape(15, 3) * [1, -1, -1]).reshape(45)}
        for side, name in (("right", "MANO_RIGHT.pkl"), ("left", "MANO_LEFT.pkl")):
            model = {"hands_mean": means[side], "shapedirs": Ch(np.zeros((778, 3, 10))), "bs_type": "lrotmin"}
            (folder / name).write_bytes(pickle.dumps(model, protocol=2))
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    return means


@pytest.fixture(scope="module")
def exported(demo_dir, tmp_path_factory):
    """The demo's datasets exported (HOT3D's first rows only), with stand-in MANO files; (out, means)."""
    tmp = tmp_path_factory.mktemp("hamer")
    means = _stand_in_mano(tmp / "mano")
    out = tmp / "export"
    export_hamer([demo_dir / n for n in DEMO], out, shard_size=5, mano_dir=tmp / "mano", mix="wilor")
    export_hamer([demo_dir / "hot3d"], out, limit=HOT3D_ROWS, shard_size=5, mano_dir=tmp / "mano")
    return out, means


def _samples(folder: Path):
    """(key, {extension: bytes}) of every sample in a folder's shards, in order, read with tarfile."""
    for shard in sorted(folder.glob("*.tar")):
        with tarfile.open(shard) as tar:
            sample, key = {}, None
            for member in tar:
                k, ext = member.name.split(".", 1)
                if key is not None and k != key:
                    yield key, sample
                    sample = {}
                key = k
                sample[ext] = tar.extractfile(member).read()
            if key is not None:
                yield key, sample


def _rows(dataset: Path) -> dict:
    manifest = json.loads((dataset / "manifest.json").read_text())
    return {r["sample_id"]: r for s in manifest["shards"] for r in pq.read_table(dataset / s["path"]).to_pylist()}


def _exports(out: Path):
    for folder in sorted(p for p in out.iterdir() if p.is_dir()):
        record = json.loads((folder / "export.json").read_text())
        yield folder, record, _rows(Path(record["dataset"]))


def _layout(value):
    if isinstance(value, dict):
        return {k: _layout(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return [list(value.shape), str(value.dtype)]
    return type(value).__name__


def _truth(row: dict, side: str):
    """The row's hand as the schema gives it: 2D, 2D validity (joints_2d_valid, else joints_valid), 3D, 3D validity."""
    j2 = np.array(row[f"{side}_joints_2d"], np.float64)
    valid = np.array(row[f"{side}_joints_valid"], bool)
    own = row.get(f"{side}_joints_2d_valid")
    v2 = (np.array(own, bool) if own is not None else valid) & np.isfinite(j2).all(1)
    j3 = None if row[f"{side}_joints_3d"] is None else np.array(row[f"{side}_joints_3d"], np.float64)
    v3 = valid & np.isfinite(j3).all(1) if j3 is not None else np.zeros(21, bool)
    return j2, v2, j3, v3


def test_openpose_order_is_hamers():
    by_name = [MANO21_NAMES.index(name) for name in OPENPOSE21_NAMES]
    assert by_name == HAMER_MANO_TO_OPENPOSE == MANO21_TO_OPENPOSE21.tolist()


def test_every_data_pyd_has_hamers_layout_and_no_nan(exported):
    out, _ = exported
    for folder, record, _ in _exports(out):
        n = 0
        for key, sample in _samples(folder):
            assert "." not in key and set(sample) in ({"jpg", "data.pyd"}, {"png", "data.pyd"})
            blob = sample["data.pyd"]
            names = {arg for op, arg, _ in pickletools.genops(blob) if op.name in ("GLOBAL", "STACK_GLOBAL",
                                                                                   "SHORT_BINUNICODE", "BINUNICODE")}
            assert not {v for v in names if isinstance(v, str) and v.startswith("numpy.")}  # no numpy._core
            hands = safepickle.load(io.BytesIO(blob), key)  # data only, loads under numpy 1.x and 2.x
            for hand in hands:
                layout = _layout(hand)
                extra = layout.pop("extra_info")
                assert layout == {k: v for k, v in HAMER_PYD_LAYOUT.items() if k != "extra_info"}
                assert {k: extra[k] for k in ("sample_id", "side")} == HAMER_PYD_LAYOUT["extra_info"]
                for value in hand.values():
                    if isinstance(value, np.ndarray):
                        assert np.isfinite(value).all()
                n += 1
        assert n == sum(record["hands"].values())


def test_the_items_hamers_reader_gave_follow_from_each_data_pyd(exported):
    """HAMER_ITEM_LAYOUT (what HaMeR's get_example yielded on this export, recorded above) from the export's hands by
    the rules of HaMeR's reader, written out (image_dataset.py:417-434, utils.py get_example): the keypoints as they
    are (orig_keypoints_2d the uncropped copy), box_center and _scale from center and scale, box_size their larger
    side x 200, MANO's global orientation the pose's first 3 values and hand_pose the other 45, betas as they are,
    each has_* a float64 scalar, the crop an IMAGE_SIZE of 256 (img 3 x 256 x 256, mask 256 x 256)."""
    out, _ = exported
    item = HAMER_ITEM_LAYOUT
    assert item["img"][0] == [3, 256, 256] and item["mask"][0] == [256, 256]
    assert set(item["mano_params"]) == set(item["has_mano_params"]) == set(item["mano_params_is_axis_angle"])
    assert all(v == [[], "float64"] for v in item["has_mano_params"].values())
    seen = 0
    for folder, _, _ in _exports(out):
        for _, sample in _samples(folder):
            for hand in pickle.loads(sample["data.pyd"]):
                pose = np.asarray(hand["hand_pose"])
                derived = {"keypoints_2d": hand["keypoints_2d"], "orig_keypoints_2d": hand["keypoints_2d"],
                           "keypoints_3d": hand["keypoints_3d"], "box_center": hand["center"], "_scale": hand["scale"],
                           "mano_params": {"global_orient": pose[:3], "hand_pose": pose[3:], "betas": hand["betas"]}}
                assert _layout(derived) == {k: item[k] for k in derived}
                assert type((hand["scale"] * 200).max()).__name__ == item["box_size"]
                seen += 1
    assert seen > sum(HAMER_ITEMS.values())  # every exported hand (filter_numkp's drops among them)


def test_keypoints_are_the_rows_in_hamers_convention(exported):
    """2D in the stored image's pixels, confidence 1 where labelled, 0 (and x = y = 0) elsewhere; 3D in metres, camera
    frame; OpenPose order; center and scale 2.0 x the valid joints' box / 200; left hands as they are (HaMeR
    flips them)."""
    out, _ = exported
    checked = boxed = 0
    for folder, record, rows in _exports(out):
        for key, sample in _samples(folder):
            for hand in pickle.loads(sample["data.pyd"]):
                info = hand["extra_info"]
                if "virtual_K" in info:
                    continue  # fisheye views: test_fisheye_views_are_pinhole_views_of_the_rows
                row = rows[info["sample_id"]]
                j2, v2, j3, v3 = _truth(row, info["side"])
                order = HAMER_MANO_TO_OPENPOSE
                want = np.zeros((21, 3), np.float32)
                want[:, :2] = np.where(v2[order, None], j2[order], 0)
                want[:, 2] = v2[order]
                np.testing.assert_array_equal(hand["keypoints_2d"], want)
                want3 = np.zeros((21, 4), np.float32)
                if j3 is not None:
                    want3[:, :3] = np.where(v3[order, None], j3[order], 0)
                    want3[:, 3] = v3[order]
                np.testing.assert_array_equal(hand["keypoints_3d"], want3)
                assert hand["right"] == (info["side"] == "right")
                if v2.sum() >= 2 and np.ptp(j2[v2], 0).max() > 0:
                    lo, hi = j2[v2].min(0), j2[v2].max(0)
                else:  # fewer than 2 labelled joints: the row's box (HaMeR's filter_numkp drops the hand)
                    lo, hi = np.array(row[f"{info['side']}_bbox"][:2]), np.array(row[f"{info['side']}_bbox"][2:])
                    boxed += 1
                np.testing.assert_allclose(hand["center"], (lo + hi) / 2, rtol=1e-7, atol=1e-5)
                np.testing.assert_allclose(hand["scale"], 2.0 * (hi - lo) / 200, rtol=1e-6, atol=1e-7)
                checked += 1
    assert checked > 100 and 0 < boxed < 15


def _hamer_crop(kp2d: np.ndarray, center, scale, width: int, right: bool, bbox_shape=None) -> np.ndarray:
    """HaMeR's test-time crop of the 2D keypoints, written out (image_dataset.py:375, utils.py get_example with
    do_augment False): box side max(scale * 200) (first expanded to BBOX_SHAPE's aspect); a left hand is flipped,
    x -> W - 1 - x and its centre with it; then u = (x - cx) * 256 / side + 128, returned / 256 - 0.5."""
    w, h = np.asarray(scale, np.float64) * 200
    if bbox_shape is not None:
        wt, ht = bbox_shape
        w, h = (w, max(w * ht / wt, h)) if h / w < ht / wt else (max(h * wt / ht, w), h)
    side = max(w, h)
    xy = kp2d[:, :2].astype(np.float64).copy()
    cx, cy = np.asarray(center, np.float64)
    if not right:
        xy[:, 0], cx = width - 1 - xy[:, 0], width - 1 - cx
    return np.stack([(xy[:, 0] - cx) / side, (xy[:, 1] - cy) / side], 1), side


def test_hamers_crop_of_the_export_is_the_rows_through_that_crop(exported):
    """What HaMeR's reader gave (recorded above): the rows' 2D through its crop within 8.5e-5 crop px; here the same
    crop written out, on the export's center/scale and on the rows' own 2D; and the hands its filter_numkp keeps."""
    out, _ = exported
    assert HAMER_MAX_2D_CROP_PX < 1e-3 and HAMER_MAX_2D_IMAGE_PX < 1e-3 and HAMER_MAX_3D_M < 1e-6
    for folder, record, rows in _exports(out):
        kept = 0
        for key, sample in _samples(folder):
            for hand in pickle.loads(sample["data.pyd"]):
                info = hand["extra_info"]
                kept += int((hand["keypoints_2d"][:, 2] > 0).sum() > 4)  # filter_numkp (low1: FILTER_NUM_KP 4)
                if "virtual_K" in info:
                    continue
                row = rows[info["sample_id"]]
                j2, v2, _, _ = _truth(row, info["side"])
                for shape in (None, (192, 256)):
                    got, side = _hamer_crop(hand["keypoints_2d"], hand["center"], hand["scale"], row["image_width"],
                                            info["side"] == "right", shape)
                    rows_2d = np.concatenate([j2[HAMER_MANO_TO_OPENPOSE], np.ones((21, 1))], 1)
                    want, _ = _hamer_crop(rows_2d, hand["center"], hand["scale"], row["image_width"],
                                          info["side"] == "right", shape)
                    labelled = v2[HAMER_MANO_TO_OPENPOSE]
                    if not labelled.any():
                        continue
                    assert np.abs(got[labelled] - want[labelled]).max() * 256 < 1e-3 * max(1.0, 32 / side)
        assert kept == HAMER_ITEMS[record["key"]]
        if record["key"] in HAMER_EXPORTED:
            assert sum(record["hands"].values()) == HAMER_EXPORTED[record["key"]]
        assert kept == sum(record["hands"].values()) - record["filters"]["filter_numkp"]


def test_hamers_keypoint_losses_on_noise_are_the_noise(exported):
    """HaMeR's L1 losses (losses.py:31, 62-66) written out, on GT + noise of the export's hands after HaMeR's
    crop: finite, and per labelled coordinate the noise's mean size, as they were under HaMeR (recorded above)."""
    out, _ = exported
    rng = np.random.default_rng(0)
    sum2 = n2 = sum3 = n3 = 0.0
    for folder, _, _ in _exports(out):
        for _, sample in _samples(folder):
            for hand in pickle.loads(sample["data.pyd"]):
                crop, _ = _hamer_crop(hand["keypoints_2d"], hand["center"], hand["scale"], 10**4, True)
                conf = hand["keypoints_2d"][:, 2:]
                noise = rng.normal(0, 4.0 / 256, (21, 2))
                sum2 += float((conf * np.abs(crop + noise - crop)).sum())
                n2 += 2 * conf.sum()
                gt3, conf3 = hand["keypoints_3d"][:, :3].astype(np.float64), hand["keypoints_3d"][:, 3:]
                pred3 = gt3 + rng.normal(0, 0.01, (21, 3))
                rel = (pred3 - pred3[:1]) - (gt3 - gt3[:1])
                sum3 += float((conf3 * np.abs(rel)).sum())
                n3 += 3 * conf3[1:].sum()
    mean2, mean3 = sum2 / n2 * 256, sum3 / n3
    assert np.isfinite(mean2) and np.isfinite(mean3)
    for got, expected in ((mean2, HAMER_EXPECTED_2D_PX), (HAMER_LOSS_2D_PX, HAMER_EXPECTED_2D_PX),
                          (mean3, HAMER_EXPECTED_3D_M), (HAMER_LOSS_3D_M, HAMER_EXPECTED_3D_M)):
        assert abs(got / expected - 1) < 0.1
    np.testing.assert_allclose(HAMER_EXPECTED_2D_PX, 4.0 * np.sqrt(2 / np.pi), rtol=1e-4)


def test_every_valid_hand_is_written_or_counted_and_images_pass_through(exported):
    out, _ = exported
    for folder, record, rows in _exports(out):
        limit = HOT3D_ROWS if record["key"] == "HOT3D-TRAIN" else None
        ordered = list(rows.values())[:limit]
        valid = {(r["sample_id"], s) for r in ordered for s in ("right", "left") if r[f"{s}_valid"]}
        written = []
        for key, sample in _samples(folder):
            hands = pickle.loads(sample["data.pyd"])
            for hand in hands:
                written.append((hand["extra_info"]["sample_id"], hand["extra_info"]["side"]))
            row = rows[hands[0]["extra_info"]["sample_id"]]
            image = sample.get("jpg", sample.get("png"))
            if row["camera_model"] == "pinhole":
                assert image == row["image"]["bytes"]  # verbatim
        assert len(written) == len(set(written)) and set(written) <= valid
        assert len(valid) == len(written) + sum(record["dropped"].values()) == record["valid_hands"]


def test_a_reference_dataset_exports_the_source_files_bytes(case_output, tmp_path):
    """An --images reference dataset (no image bytes in its shards): each sample's image is the source file's."""
    dataset, root = case_output("arctic_p2_full_reference")
    export_hamer([dataset], tmp_path, limit=6)
    rows = _rows(dataset)
    samples = list(_samples(next(p for p in tmp_path.iterdir() if p.is_dir())))
    assert len(samples) == 6
    for _, sample in samples:
        row = rows[pickle.loads(sample["data.pyd"])[0]["extra_info"]["sample_id"]]
        assert row["image"]["bytes"] is None
        assert sample["jpg"] == (root / row["image"]["path"]).read_bytes()


def test_fisheye_views_are_pinhole_views_of_the_rows(exported):
    """HOT3D: the view's 2D is its K times its 3D (< 0.05 px), its 3D the row's rotated by R^T, and its pixels the
    fisheye image's at the rays of the view (bilinear samples of the decoded fisheye image, up to JPEG q95)."""
    out, _ = exported
    folder = out / "hot3d-train"
    rows = _rows(Path(json.loads((folder / "export.json").read_text())["dataset"]))
    views = 0
    rng = np.random.default_rng(1)
    for key, sample in _samples(folder):
        (hand,) = pickle.loads(sample["data.pyd"])
        info = hand["extra_info"]
        k, r = info["virtual_K"].astype(np.float64), info["virtual_R"].astype(np.float64)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
        row = rows[info["sample_id"]]
        j2, v2, j3, v3 = _truth(row, info["side"])
        local = np.einsum("ba,jb->ja", r, j3)  # R^T X
        uv = np.stack([k[0, 0] * local[:, 0] / local[:, 2] + k[0, 2], k[1, 1] * local[:, 1] / local[:, 2] + k[1, 2]], 1)
        order = HAMER_MANO_TO_OPENPOSE
        labelled = hand["keypoints_2d"][:, 2] > 0
        assert labelled.sum() >= 5
        assert np.abs(hand["keypoints_2d"][labelled, :2] - uv[order][labelled]).max() < 0.05
        np.testing.assert_allclose(hand["keypoints_3d"][v3[order], :3], local[order][v3[order]], atol=1e-6)
        view = cv2.imdecode(np.frombuffer(sample["jpg"], np.uint8), cv2.IMREAD_COLOR).astype(np.float64)
        assert view.shape == (info["view_size"], info["view_size"], 3)
        source = cv2.imdecode(np.frombuffer(row["image"]["bytes"], np.uint8), cv2.IMREAD_COLOR).astype(np.float64)
        pixels = rng.integers(0, info["view_size"], (300, 2))
        rays = np.stack([(pixels[:, 0] - k[0, 2]) / k[0, 0], (pixels[:, 1] - k[1, 2]) / k[1, 1], np.ones(300)], 1)
        at = fisheye.project(np.einsum("ab,nb->na", r, rays), row["camera_params"])
        inside = (at >= 1).all(1) & (at[:, 0] < source.shape[1] - 2) & (at[:, 1] < source.shape[0] - 2)
        x0, y0 = np.floor(at[inside]).astype(int).T
        fx, fy = (at[inside] - np.floor(at[inside])).T
        bilinear = (source[y0, x0] * ((1 - fx) * (1 - fy))[:, None] + source[y0, x0 + 1] * (fx * (1 - fy))[:, None]
                    + source[y0 + 1, x0] * ((1 - fx) * fy)[:, None] + source[y0 + 1, x0 + 1] * (fx * fy)[:, None])
        got = view[pixels[inside, 1], pixels[inside, 0]]
        assert inside.sum() > 150 and np.abs(got - bilinear).mean() < 3.0
        views += 1
    assert views == json.loads((folder / "export.json").read_text())["hands"]["right"] + \
        json.loads((folder / "export.json").read_text())["hands"]["left"] > 0


def test_mano_dir_writes_the_full_articulation(exported, demo_dir, tmp_path):
    """hand_pose = the row's global orientation and articulation + the side's mean pose (HaMeR's MANOLayer adds none);
    without --mano-dir: zeros, has_hand_pose = has_betas = 0."""
    out, means = exported
    rows = _rows(demo_dir / "arctic_p2")
    with_pose = 0
    for _, sample in _samples(out / "arctic-train"):
        for hand in pickle.loads(sample["data.pyd"]):
            row, side = rows[hand["extra_info"]["sample_id"]], hand["extra_info"]["side"]
            pose = np.array(row[f"{side}_mano_pose"], np.float64)
            assert hand["has_hand_pose"] == 1 and hand["has_betas"] == 1
            np.testing.assert_allclose(hand["hand_pose"][:3], pose[:3], atol=1e-6)
            np.testing.assert_allclose(hand["hand_pose"][3:], pose[3:] + means[side], atol=1e-6)
            np.testing.assert_array_equal(hand["betas"], np.array(row[f"{side}_mano_shape"], np.float32))
            with_pose += 1
    assert with_pose == HAMER_ITEMS["ARCTIC-TRAIN"]
    plain = export_hamer([demo_dir / "arctic_p2"], tmp_path / "plain")
    for _, sample in _samples(tmp_path / "plain" / "arctic-train"):
        for hand in pickle.loads(sample["data.pyd"]):
            assert hand["has_hand_pose"] == 0 and hand["has_betas"] == 0
            assert not hand["hand_pose"].any() and not hand["betas"].any()
    assert plain.exports[0].filters["filter_no_poses"] == HAMER_ITEMS["ARCTIC-TRAIN"]


def _yaml(text: str) -> dict:
    """The YAML subset the export writes (mappings by indentation, scalars, double-quoted strings, '- ' lists)."""
    root: dict = {}
    stack = [(-1, root)]
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        indent = len(line) - len(line.lstrip())
        while stack[-1][0] >= indent:
            stack.pop()
        key, _, value = line.strip().partition(":")
        parent = stack[-1][1]
        if key.startswith("- "):
            parent.setdefault("-", []).append(line.strip()[2:])
            continue
        value = value.strip()
        if value:
            parent[key] = json.loads(value) if value[0] in '"0123456789' else value
        else:
            parent[key] = {}
            stack.append((indent, parent[key]))
    return root


def _braces(pattern: str) -> list[str]:
    m = re.fullmatch(r"(.*)\{(\d+)\.\.(\d+)\}(.*)", pattern)
    if not m:
        return [pattern]
    width = len(m.group(2))
    return [f"{m.group(1)}{i:0{width}d}{m.group(4)}" for i in range(int(m.group(2)), int(m.group(3)) + 1)]


def test_configs_name_every_shard_and_hand(exported):
    out, _ = exported
    entries = _yaml((out / "datasets_tar.yaml").read_text())
    assert set(entries) == set(HAMER_ITEMS)
    for key, entry in entries.items():
        folder = out / key.lower()
        record = json.loads((folder / "export.json").read_text())
        assert entry["TYPE"] == "ImageDataset" and entry["epoch_size"] == sum(record["hands"].values())
        assert sorted(_braces(entry["URLS"])) == sorted(str(p.resolve()) for p in folder.glob("*.tar"))
    mix = _yaml((out / "mix_wilor.yaml").read_text())
    train = {k: v["WEIGHT"] for k, v in mix["DATASETS"]["TRAIN"].items()}
    # WiLoR's own weights (pretrained_models/model_config.yaml), its ARCTIC-TRAIN kept; the others at 0.05
    assert train["ARCTIC-TRAIN"] == 0.1 and train["FREIHAND-TRAIN"] == 0.2 and train["REINTER-TRAIN"] == 0.1
    assert train["EPICHANDS"] == 0.05 and mix["DATASETS"]["MOCAP"] == "FREIHAND-MOCAP"
    assert mix["defaults"]["-"] == ["/data_filtering: low1"]


def test_shards_are_deterministic_resume_and_rerun_changes_nothing(demo_dir, tmp_path, monkeypatch):
    dataset = demo_dir / "assemblyhands"
    export_hamer([dataset], tmp_path / "a", shard_size=4)
    shards = {p.name: p.read_bytes() for p in (tmp_path / "a" / "assemblyhands-train").glob("*.tar")}
    assert len(shards) == 8
    for name, data in shards.items():
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            assert all(m.mtime == 0 and m.uid == 0 and m.mode == 0o644 for m in tar)
    stamp = {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")}
    again = export_hamer([dataset], tmp_path / "a", shard_size=4)
    assert again.exports[0].status == "unchanged"
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")} == stamp

    # one image per memory-mapped window, every buffer written by itself, and writes cut short at 700 bytes
    real_writev = os.writev
    monkeypatch.setattr(export_module._Images, "WINDOW_BYTES", 1)
    monkeypatch.setattr(tars_module, "_GATHER_BYTES", 1)
    monkeypatch.setattr(tars_module.os, "writev", lambda fd, buffers: real_writev(fd, [bytes(buffers[0])[:700]]))
    export_hamer([dataset], tmp_path / "c", shard_size=4)
    monkeypatch.setattr(tars_module.os, "writev", real_writev)
    assert {p.name: p.read_bytes() for p in (tmp_path / "c" / "assemblyhands-train").glob("*.tar")} == shards

    real_close, closed = tars_module.ShardWriter.close, []

    def dies_on_the_fourth(self):
        if len(closed) == 3:
            raise KeyboardInterrupt
        closed.append(self.path.name)
        return real_close(self)

    monkeypatch.setattr(tars_module.ShardWriter, "close", dies_on_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        export_hamer([dataset], tmp_path / "b", shard_size=4)
    folder = tmp_path / "b" / "assemblyhands-train"
    assert sorted(p.name for p in folder.glob("*.tar")) == closed and not list(folder.glob(".*partial"))
    monkeypatch.setattr(tars_module.ShardWriter, "close", real_close)
    resumed = export_hamer([dataset], tmp_path / "b", shard_size=4)
    assert resumed.exports[0].status == "resumed"
    assert {p.name: p.read_bytes() for p in folder.glob("*.tar")} == shards
    first = json.loads((tmp_path / "a" / "assemblyhands-train" / "export.json").read_text())
    second = json.loads((folder / "export.json").read_text())
    assert {k: v for k, v in first.items() if k != "dataset"} == {k: v for k, v in second.items() if k != "dataset"}


def test_a_full_disk_is_one_line_and_leaves_no_partial_shard(demo_dir, tmp_path, cli, monkeypatch):
    import errno

    def full(fd, buffers):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tars_module.os, "writev", full)
    result = cli("export", "hamer", demo_dir / "h2o", "--out", tmp_path / "o")
    assert result.exit_code == 2 and "No space left on device" in result.output
    assert len(result.output.strip().splitlines()) == 1 and "000000.tar" in result.output
    assert not list((tmp_path / "o").rglob("*.tar")) and not list((tmp_path / "o").rglob(".*partial"))


def test_bad_inputs_get_one_line(demo_dir, tmp_path, cli):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    result = cli("export", "hamer", demo_dir / "h2o", "--out", tmp_path / "taken")
    assert result.exit_code == 2 and "notes.txt" in result.output and (tmp_path / "taken" / "notes.txt").exists()
    result = cli("export", "hamer", demo_dir / "visor", "--out", tmp_path / "v")
    assert result.exit_code == 2 and "filter_numkp" in result.output and len(result.output.strip().splitlines()) == 1
    (tmp_path / "mano").mkdir()
    (tmp_path / "mano" / "MANO_RIGHT.pkl").write_bytes(pickle.dumps({"hands_mean": np.zeros(45)}))
    with pytest.raises(HanddataError, match="MANO_LEFT.pkl"):
        export_hamer([demo_dir / "h2o"], tmp_path / "m", mano_dir=tmp_path / "mano")
    result = cli("export", "hamer", demo_dir / "h2o", "--out", tmp_path / "ok", "--shard-size", "3")
    assert result.exit_code == 0, result.output
    assert "H2O-VAL: 15 hands (right 7, left 8) of 15 valid, in 8 samples of 8 images, 3 shards" in result.output


def test_opaque_pickles_call_nothing(tmp_path):
    """MANO files are read with unknown globals as inert stand-ins: a global that would run code is never called."""
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            import os

            return os.system, (f"touch {marker}",)

    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"hands_mean": np.zeros(45), "x": Evil()}))
    value = safepickle.load_path(path, opaque=True)
    assert isinstance(value["x"], safepickle.Opaque) and not marker.exists()
    assert value["hands_mean"].shape == (45,)
    with pytest.raises(HanddataError, match="refused"):
        safepickle.load_path(path)


def test_tar_headers_and_data_pyd_templates_are_the_plain_ones(exported):
    """The fast paths write what the plain ones would: tar headers byte for byte tarfile's, and data.pyd templates
    that load to the values a plain pickle of the same hands holds."""
    from handdata.tools.hamer import pyd
    from handdata.tools.hamer.tars import _header, tarfile_header

    for name, size in (("a.jpg", 0), ("hot3d__P0001__214-1__1201-1__3__right.jpg", 123456), ("x" * 99, 10**9),
                       ("y" * 150 + ".data.pyd", 5)):
        assert _header(name, size) == tarfile_header(name, size)
    out, _ = exported
    for folder, _, _ in _exports(out):
        for _, sample in list(_samples(folder))[:3]:
            hands = pickle.loads(sample["data.pyd"])
            hands[0]["extra_info"]["sample_id"] += "/é"  # another length, not ASCII
            fast, plain = pickle.loads(pyd.dumps(hands)), pickle.loads(pyd.pickle_hands(hands))
            assert _layout(fast) == _layout(plain)
            for a, b in zip(fast, plain):
                assert a["extra_info"]["sample_id"] == b["extra_info"]["sample_id"]
                for key, value in a.items():
                    if isinstance(value, np.ndarray):
                        np.testing.assert_array_equal(value, b[key])
