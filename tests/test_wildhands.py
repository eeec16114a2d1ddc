"""The WildHands adapter against the official dataset classes (ap229997/hands@83032775).

tests/data/wildhands_official.json was recorded by running the official classes out of tree on the files of
`handdata demo` (its "how" says exactly how); here the adapter reads the same demo datasets and must give, per
official class, the same keys with the same types, dtypes and shapes, and per sample the same numbers: crop
boxes, KPE angles, 2D targets, intrinsics, validity, grasp classes, mask targets, loss switches, and the crops'
pixel means. Independent computations check the official-fidelity pixels (blur + upsample of the letterbox) and
the mask targets (the GT mask letterboxed), the fixes of the official bugs the adapter lists, and the
augmentation.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import handdata  # noqa: E402
from handdata.core import masks  # noqa: E402
from handdata.io.errors import HanddataError  # noqa: E402
from handdata.tools.export import export_names  # noqa: E402
from handdata.labels.wildhands import label_wildhands  # noqa: E402
from handdata.loaders.wildhands import WildHandsFrames, WildHandsTransform, official  # noqa: E402
from handdata.samples.wildhands import write_wildhands_files  # noqa: E402
from handdata.loaders.wildhands.classes import hand_source, official_class  # noqa: E402
from handdata.core.schema import given  # noqa: E402

OFFICIAL = json.loads((Path(__file__).parent / "data" / "wildhands_official.json").read_text())
FOLDER = {"arctic": "arctic_p2", "assemblyhands": "assemblyhands_val"}  # the demo folders the table was made from
SIDE_KEYS = {"r": ("r_bbox", "r_bbox_og", "r_center_angle", "r_corner_angle", "mano.j2d.norm.r", "joints_valid_r",
                   "right_valid", "r_img_mean"),
             "l": ("l_bbox", "l_bbox_og", "l_center_angle", "l_corner_angle", "mano.j2d.norm.l", "joints_valid_l",
                   "left_valid", "l_img_mean")}


@pytest.fixture(scope="module")
def demo(demo_dir, tmp_path_factory):
    """The demo's datasets; VISOR and Ego4D copied with WildHands' pseudo-label layer (the files the official
    classes read: grasp pkl, mask npz, and VISOR's modal labels), written by the same seeded sample writer."""
    root = tmp_path_factory.mktemp("wildhands")
    for name, seed, layer in (("visor", 0, None), ("ego4d", 1, "hands23")):
        shutil.copytree(demo_dir / name, root / name)
        files = write_wildhands_files(root / name, root / f"files_{name}", seed=seed, layer=layer)
        label_wildhands(root / name, files.grasp, files.masks, modal=files.modal if name == "visor" else None,
                        workers=1)
    return {name: (root / name if name in ("visor", "ego4d") else demo_dir / FOLDER.get(name, name))
            for name in ("arctic", "assemblyhands", "h2o", "egoexo4d", "epichands", "visor", "ego4d")}


def _frames(demo, key, **options):
    dataset, task = key.split("/")
    return WildHandsFrames(demo[dataset], task=task, layers=["wildhands"] if task != "pose" else (), **options)


def _samples_by_image(frames, dataset):
    """The official table names images by path (Ego4D: by the exported frame's name): sample index of each."""
    ds = frames.datasets[0]
    rows = ds.to_table(columns=["sample_id", "image"]).to_pylist()
    if dataset == "ego4d":
        names = export_names([r["sample_id"] for r in rows])
        keys = [names[r["sample_id"]] + ".jpg" for r in rows]
    else:
        keys = [r["image"]["path"] for r in rows]
    return {keys[int(row)]: i for i, row in enumerate(frames.index[:, 1])}


def describe(value):
    if isinstance(value, np.ndarray):
        return {"kind": "array", "dtype": str(value.dtype), "shape": list(value.shape)}
    if isinstance(value, np.generic):
        return {"kind": "scalar", "dtype": str(value.dtype)}
    return {"kind": type(value).__name__}


@pytest.fixture(scope="module", params=sorted(OFFICIAL["classes"]))
def compared(request, demo):
    key = request.param
    official = OFFICIAL["classes"][key]
    frames = _frames(demo, key)
    by_image = _samples_by_image(frames, key.split("/")[0])
    pairs = [(record, frames[by_image[record["image"]]]) for record in official["rows"]]
    return key, official, frames, pairs


def test_every_official_sample_is_a_sample(compared):
    key, official, frames, pairs = compared
    assert len(pairs) == official["samples"] == len(official["rows"])
    if key.split("/")[1] != "pose":
        assert len(frames) == official["samples"]  # the grasp and mask files list every image with a box


def test_keys_types_dtypes_and_shapes_are_the_official_classes(compared):
    key, official, _, pairs = compared
    for record, sample in pairs:
        for part, mine in zip(("inputs", "targets", "meta_info"), sample):
            theirs = official["keys"][part]
            assert set(mine) == set(theirs), (key, part, set(mine) ^ set(theirs))
            for name, value in mine.items():
                allowed = [theirs[name]] + [json.loads(t) for t in official["varying_types"].get(f"{part}.{name}", [])]
                if name[0] in "rl" and name[1:] in ("_bbox", "_bbox_og") and _hand_dropped_by_handdata(key, record,
                                                                                                     name[0]):
                    allowed.append({"kind": "array", "dtype": "int64", "shape": [4]})  # no box: [0, 0, 223, 223]
                assert describe(value) in allowed, (key, record["image"], part, name, describe(value), allowed)


def test_switches_and_the_dataset_name_are_the_official_constants(compared):
    key, _, _, pairs = compared
    for record, (_, _, meta) in pairs:
        for name in ("dataset", "is_j2d_loss", "is_j3d_loss", "is_beta_loss", "is_pose_loss", "is_cam_loss",
                     "is_grasp_loss", "is_mask_loss", "is_flipped"):
            assert meta[name] == record[name], (key, name)


def _hand_dropped_by_handdata(key: str, record: dict, s: str) -> bool:
    """H2O hands whose flag says absent: the official class still cuts a crop around whatever numbers the file holds
    there; handdata keeps no joints for them (converters/h2o.py). Both are invalid (no loss)."""
    return key == "h2o/pose" and record["right_valid" if s == "r" else "left_valid"] == 0


def test_numbers_are_the_official_classes(compared):
    key, _, _, pairs = compared
    compared_values = 0
    for record, (inputs, targets, meta) in pairs:
        flat = {**inputs, **targets, **meta}
        skip = {k for s in ("r", "l") if _hand_dropped_by_handdata(key, record, s) for k in SIDE_KEYS[s]}
        skip |= {"mano.j2d.norm.r", "mano.j2d.norm.l"} if key == "h2o/pose" and skip else set()
        for name, want in record.items():
            if name in skip or name in ("image", "dataset") or name.startswith(("is_", "render")):
                continue
            got = flat[name.removesuffix("_mean")]
            got = got.mean(axis=(1, 2)) if name.endswith("_mean") else got
            tolerance = 2e-3 if name.endswith("_mean") else 2e-4
            np.testing.assert_allclose(np.asarray(got, np.float64), np.asarray(want, np.float64), atol=tolerance,
                                       rtol=1e-4, err_msg=f"{key} {record['image']} {name}")
            compared_values += 1
        for s in ("r", "l"):
            if f"render.{s}" in record:
                mask = targets[f"render.{s}"][0]
                ys, xs = np.nonzero(mask > 0.5)
                box = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())] if len(xs) else None
                assert {"sum": float(mask.sum()), "box": box} == record[f"render.{s}"], (key, record["image"], s)
            # official bug 1: render_valid_r uses left_valid; equal where both sides have the same validity
            if f"render_valid_{s}" in record and record["right_valid"] == record["left_valid"]:
                assert targets[f"render_valid_{s}"] == record[f"render_valid_{s}"]
    assert compared_values > 10 * len(pairs)


def test_render_valid_is_each_sides_own_unoccluded_box(demo):
    """The fix of epic_seg_dataset.py:500-501 (render_valid_r from left_valid): each side's own box and label."""
    frames = _frames(demo, "visor/mask")
    layer = frames.datasets[0].select_columns([f"{s}_{c}" for s in ("right", "left") for c in ("det_bbox", "unoccluded",
                                                                                           "det_mask")])
    swapped = 0
    for i, (_, row) in enumerate(frames.index):
        _, targets, _ = frames[i]
        labels = layer[int(row)]
        for side, s in (("right", "r"), ("left", "l")):
            want = float(labels[f"{side}_det_bbox"] is not None and bool(labels[f"{side}_unoccluded"])
                         and labels[f"{side}_det_mask"] is not None)
            assert targets[f"render_valid_{s}"] == want
        swapped += (labels["right_det_bbox"] is None) != (labels["left_det_bbox"] is None)
    assert swapped  # the sample has frames where the official swap would give another answer


def _letterbox_independent(image_rgb: np.ndarray, blur: bool) -> np.ndarray:
    """The 224 px letterbox of a whole image, written from WildHands' description: scale 224 / max(w, h), the
    image centre at (112, 112), bicubic after a 5x5 sigma-8 blur (float RGB 0..255)."""
    h, w = image_rgb.shape[:2]
    s = 224 / max(w, h)
    matrix = np.array([[s, 0, 112 - s * w / 2], [0, s, 112 - s * h / 2]])
    source = cv2.GaussianBlur(image_rgb, (5, 5), 8.0) if blur else image_rgb
    return cv2.warpAffine(source, matrix, (224, 224), flags=cv2.INTER_CUBIC)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


def _denormalise(chw: np.ndarray) -> np.ndarray:
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    return (chw.transpose(1, 2, 0) * std + mean) * 255


def test_official_crops_are_the_blurred_letterbox_upsampled(demo):
    """The letterbox: the whole image after a 5x5 sigma-8 blur, bicubic to 224; a crop: the square of 1.5 x the
    longer side of the hand's box in 224 px (its corners int(x') + 1 there, x' = 224 (x - w/2) / max(w, h) + 112,
    normalised to [-1, 1] and back in float32), around the box's integer midpoint, bicubic from the letterbox."""
    frames = _frames(demo, "visor/grasp")
    ds = frames.datasets[0]
    checked = 0
    for i in range(len(frames)):
        inputs, _, _ = frames[i]
        row = ds.raw_row(int(frames.index[i, 1]), decode=True)
        letterbox = _letterbox_independent(row["image"].astype(np.float32), blur=True)
        assert _psnr(_denormalise(inputs["img"]), letterbox) > 35
        h, w = row["image"].shape[:2]
        for side_name, s in (("right", "r"), ("left", "l")):
            box = row[f"{side_name}_det_bbox"]
            if box is None:
                continue
            q = np.trunc(224 * (np.asarray(box, np.float64).reshape(2, 2) - [w / 2, h / 2]) / max(w, h) + 112) + 1
            normalised = (2 * q / 224 - 1).astype(np.float32)  # j2d_processing's float32 result, then back to px
            pix = (normalised + 1) / 2 * 224  # in float32, as the class does it (124 can come back as 123.99998)
            (x0, y0), (x1, y1) = pix.astype(int)
            mid_x, mid_y, side = (x0 + x1) // 2, (y0 + y1) // 2, 1.5 * max(x1 - x0, y1 - y0)
            scale = 224 / side
            matrix = np.array([[scale, 0, 112 - mid_x * scale], [0, scale, 112 - mid_y * scale]])
            crop = cv2.warpAffine(letterbox, matrix, (224, 224), flags=cv2.INTER_CUBIC)
            assert _psnr(_denormalise(inputs[f"{s}_img"]), np.clip(crop, 0, 255)) > 35
            checked += 1
    assert checked >= 8


def _rgb_processing(bgr: np.ndarray, rot: float = 0.0, pn=(1.0, 1.0, 1.0), centre=None) -> np.ndarray:
    """read_img and rgb_processing as WildHands writes them (common/data_utils.py): the whole image to RGB float32,
    the 5x5 sigma-8 blur over all of it, the bicubic warp by gen_trans_from_patch_cv's float32 matrix (the patch
    centre, its middle bottom and middle right -> 224 px), the colour gains, clipped, / 255."""
    h, w = bgr.shape[:2]
    cx, cy = centre if centre is not None else (w / 2, h / 2)
    side, a = int(max(w, h)), np.pi * rot / 180
    centre_pt = np.array([cx, cy], np.float32)
    down = np.array([-np.sin(a) * side / 2, np.cos(a) * side / 2], np.float32)
    right = np.array([np.cos(a) * side / 2, np.sin(a) * side / 2], np.float32)
    src = np.stack([centre_pt, centre_pt + down, centre_pt + right]).astype(np.float32)
    dst = np.array([[112, 112], [112, 224], [224, 112]], np.float32)
    matrix = cv2.getAffineTransform(src, dst).astype(np.float32)
    blurred = cv2.GaussianBlur(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32), (5, 5), 8.0)
    patch = cv2.warpAffine(blurred, matrix, (224, 224), flags=cv2.INTER_CUBIC)
    return (np.clip(patch * np.asarray(pn, np.float32), 0, 255) / 255.0).astype(np.float32)


def _normalised(image01: np.ndarray) -> np.ndarray:
    """torchvision's Normalize(ImageNet mean, std) of a (224, 224, 3) image, as (3, 224, 224) float32."""
    mean, std = np.array([0.485, 0.456, 0.406], np.float32), np.array([0.229, 0.224, 0.225], np.float32)
    return ((image01 - mean) / std).transpose(2, 0, 1)


def test_the_letterbox_blurs_only_the_rows_read_and_is_the_whole_blur_bit_for_bit():
    """letterbox_image converts and blurs only the bands of rows the unrotated warp reads (a 2800 px side: about a
    third of them), in a buffer each thread reuses: equal, to the last bit, to the blur of the whole image; a
    second image of the same size and then another size leave nothing of the first one behind."""
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, shape, dtype=np.uint8) for shape in ((900, 2800, 3), (900, 2800, 3), (2800, 501, 3),
                                                                        (400, 560, 3))]
    plain = (1.0, 1.0, 1.0)
    for bgr, rot, pn, centre in ((frames[0], 0.0, plain, None), (frames[1], 0.0, (1.3, 0.7, 1.1), None),
                                 (frames[2], 0.0, plain, (250, 1400)), (frames[3], 12.5, plain, None),
                                 (frames[0], 0.0, plain, None)):
        size = (bgr.shape[1], bgr.shape[0])
        got = official.letterbox_image(bgr, size, rot, pn, centre)
        assert got.dtype == np.float32 and got.shape == (224, 224, 3)
        np.testing.assert_array_equal(got, _rgb_processing(bgr, rot, pn, centre))


def test_official_images_handed_over_are_float32_and_the_official_values(demo):
    """The official fidelity's img, as the user gets it (the conversion to float32 now happens per band of rows
    read): float32 (3, 224, 224), C-contiguous, equal to the last bit to Normalize(rgb_processing(read_img))."""
    frames = _frames(demo, "epichands/pose")
    ds = frames.datasets[0]
    for i in range(2):
        inputs, _, _ = frames[i]
        bgr = cv2.imdecode(np.frombuffer(ds.image_bytes(ds[int(frames.index[i, 1])]["image"]), np.uint8),
                           cv2.IMREAD_COLOR)
        assert inputs["img"].dtype == np.float32 and inputs["img"].shape == (3, 224, 224)
        assert inputs["img"].flags.c_contiguous
        np.testing.assert_array_equal(inputs["img"], _normalised(_rgb_processing(bgr)))


def test_mask_targets_are_the_gt_mask_letterboxed(demo):
    frames = _frames(demo, "visor/mask", mask_source="gt")
    ds = frames.datasets[0]
    ious = []
    for i in range(len(frames)):
        _, targets, _ = frames[i]
        row = ds[int(frames.index[i, 1])]
        for side, s in (("right", "r"), ("left", "l")):
            box, rle = row[f"{side}_det_bbox"], row[f"{side}_mask"]
            if box is None or rle is None:
                continue
            full = masks.decode(rle).astype(np.uint8)
            h, w = full.shape
            kept = np.zeros_like(full)
            x0, y0, x1, y1 = np.clip(np.asarray(box, int), 0, [w, h, w, h])
            kept[y0:y1, x0:x1] = full[y0:y1, x0:x1]
            scale = 224 / max(w, h)
            expected = np.zeros((224, 224), np.uint8)
            small = cv2.resize(kept, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_NEAREST)
            top = (224 - small.shape[0]) // 2
            expected[top : top + small.shape[0], : small.shape[1]] = small
            got = targets[f"render.{s}"][0] > 0.5
            union = (got | (expected > 0)).sum()
            if union:
                ious.append((got & (expected > 0)).sum() / union)
    assert len(ious) >= 8 and min(ious) > 0.95, ious


def test_sharp_fidelity_keeps_the_keys_and_continuous_coordinates(demo):
    official, sharp = _frames(demo, "arctic/pose"), _frames(demo, "arctic/pose", fidelity="sharp")
    a, b = official[0], sharp[0]
    for part_a, part_b in zip(a, b):
        assert {k: describe(v) for k, v in part_a.items()} == {k: describe(v) for k, v in part_b.items()}
    row = sharp.datasets[0][0]
    w, h = row["image_width"], row["image_height"]
    side = max(w, h)
    uv = (row["right_joints_2d"] - [w / 2 - side / 2, h / 2 - side / 2]) * 224 / side
    np.testing.assert_allclose(b[1]["mano.j2d.norm.r"], 2 * uv / 224 - 1, atol=1e-5)  # not int(x) + 1
    quantised = (np.trunc(uv) + 1) * 2 / 224 - 1
    np.testing.assert_allclose(a[1]["mano.j2d.norm.r"], quantised, atol=1e-6)


def test_augmentation_is_seeded_and_rotates_2d_and_3d_together(demo):
    frames = _frames(demo, "arctic/pose", augment=True, seed=3)
    first = frames[1]
    again = frames[1]
    np.testing.assert_array_equal(first[0]["img"], again[0]["img"])
    frames.set_epoch(1)
    assert not np.array_equal(frames[1][0]["img"], first[0]["img"])
    rotated = 0
    for i in range(len(frames)):
        inputs, targets, meta = frames[i]
        if meta["rot_angle"] == 0 or not targets["right_valid"]:
            continue
        k = meta["intrinsics"]
        j3d = targets["mano.j3d.full.r"]
        projected = j3d[:, :2] / j3d[:, 2:] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]
        uv = (targets["mano.j2d.norm.r"] + 1) * 112
        assert np.abs(projected - uv).max() < 2.5  # int(x) + 1 and the principal point's offset from 112
        rotated += 1
    assert rotated


def test_a_flip_mirrors_the_inputs_and_swaps_the_hands(demo):
    options = dict(augment=True, rot_factor=0.0, noise_factor=0.0)  # the same draws (box jitter), but the flip
    plain = _frames(demo, "arctic/pose", flip_prob=0.0, **options)[2]
    flipped = _frames(demo, "arctic/pose", flip_prob=1.0, **options)[2]
    inputs, targets, meta = flipped
    assert meta["is_flipped"] == 1
    np.testing.assert_allclose(inputs["img"], plain[0]["img"][:, :, ::-1], atol=1e-5)
    np.testing.assert_allclose(inputs["r_img"], plain[0]["l_img"][:, :, ::-1], atol=1e-5)
    x0, y0, x1, y1 = plain[0]["l_bbox"]
    assert inputs["r_bbox"].tolist() == [223 - x1, y0, 223 - x0, y1]
    np.testing.assert_allclose(targets["mano.j2d.norm.r"], plain[1]["mano.j2d.norm.r"])  # targets stay unflipped


def test_dense_kpe_is_the_official_layout(demo):
    """`pos_enc="dense"`: the classes compute the center and corner angles only `if 'center' in args.pos_enc` /
    `'corner'` (assembly_dataset.py:474-494): the keys are the official table's without them, with the dense ones."""
    inputs, targets, meta = _frames(demo, "arctic/pose", pos_enc="dense")[0]
    official = OFFICIAL["classes"]["arctic/pose"]["keys"]
    angles = {f"{s}_{k}_angle" for s in "rl" for k in ("center", "corner")}
    assert set(inputs) == set(official["inputs"]) - angles | {f"{s}_dense_{k}" for s in "rl" for k in ("angle", "mask")}
    assert set(targets) == set(official["targets"]) - {f"{k}.{s}" for s in "rl" for k in ("center", "corner")}
    assert set(meta) == set(official["meta_info"])
    x0, y0, x1, y1 = (int(v) for v in inputs["r_bbox"])
    k = meta["intrinsics"]
    assert inputs["r_dense_angle"][0, 3, 5] == pytest.approx(np.arctan2(x0 + 3 - k[0, 2], k[0, 0]), abs=1e-6)
    assert inputs["r_dense_angle"][1, 3, 5] == pytest.approx(np.arctan2(y0 + 5 - k[1, 2], k[1, 1]), abs=1e-6)
    assert inputs["r_dense_mask"].sum() == (x1 - x0 + 1) * (y1 - y0 + 1)


def test_batches_collate_and_the_stream_gives_the_same_samples(demo):
    from handdata.loaders.torch import FrameStream, StreamLoader

    frames = _frames(demo, "assemblyhands/pose")
    batch = torch.utils.data.default_collate([frames[i] for i in range(4)])
    assert batch[0]["r_img"].shape == (4, 3, 224, 224) and batch[2]["is_j3d_loss"].tolist() == [1, 1, 1, 1]
    stream = FrameStream(demo["visor"], items="frames", layers=["wildhands"], batch_size=2, shuffle=False,
                         transform=WildHandsTransform(task="grasp"))
    inputs, targets, meta = next(iter(StreamLoader(stream)))
    assert meta["dataset"] == ["epic_grasp"] * 2 and meta["is_grasp_loss"].tolist() == [1, 1]


def test_what_no_official_class_reads_is_refused(demo, tmp_path):
    with pytest.raises(ValueError, match="no official WildHands dataset class reads visor for task 'pose'"):
        WildHandsFrames(demo["visor"], task="pose")
    with pytest.raises(HanddataError, match="no dataset has a label layer 'wildhand'"):
        WildHandsFrames(demo["visor"], task="grasp", layers=["wildhand"])
    bare = tmp_path / "visor"
    shutil.copytree(demo["visor"], bare)
    files = write_wildhands_files(bare, tmp_path / "files")
    label_wildhands(bare, files.grasp, files.masks, workers=1)  # no --modal
    with pytest.raises(HanddataError, match="unoccluded hands only.*--modal"):
        WildHandsFrames(bare, task="mask", layers=["wildhands"])
    assert len(WildHandsFrames(bare, task="mask", layers=["wildhands"], unoccluded_filter=False))


def test_assemblyhands_frames_without_joints_are_no_samples(demo):
    """The converter keeps AssemblyHands images whose frame has no 3D (or no extrinsics) with their boxes and no
    joints; the official class reads every frame's joint_3d and extrinsics at load and raises without them
    (assembly_dataset.py:219-231), so they are no samples; a joint is valid only where the row places it."""
    frames = _frames(demo, "assemblyhands/pose")
    ds = frames.datasets[0]
    table = ds.to_table(columns=["right_joints_3d", "left_joints_3d", "right_joints_valid", "left_joints_valid"])
    with_3d = np.flatnonzero(given(table.column("right_joints_3d")) | given(table.column("left_joints_3d"))).tolist()
    skipped = ds.manifest["counts"]["skipped"]
    assert table.num_rows - len(with_3d) == skipped["joints_no_joint_3d"] + skipped["joints_no_extrinsics"] == 5
    assert frames.index[:, 1].tolist() == with_3d
    for i, row in enumerate(with_3d):
        _, targets, _ = frames[i]
        for side, s in (("right", "r"), ("left", "l")):
            flags = np.array(table.column(f"{side}_joints_valid")[row].as_py(), np.float32)
            assert (targets[f"joints_valid_{s}"] >= flags).all()  # valid where the row says so (and its hand absent)
    row = next(i for i in range(table.num_rows) if i not in with_3d)  # a frame without joints, as a plain row
    spec = official_class("assemblyhands", "pose")
    hand = hand_source(spec, ds[row], "right", {}, "predicted")
    assert json.loads(ds[row]["meta"])["joint_valid"] == [1] * 42 and hand.joints_valid.sum() == 0
